"""The push estimator's settings: physical noise, model parameters and test thresholds (``EstimatorConfig``).

Its own module so that the filter (``site_filter``), the detector and the bank (``estimator``) all read it without
importing one another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mjbalance.errors import MjBalanceError

END_TEST_LAGS = (1, 2, 3)
"""Default ``EstimatorConfig.end_test_lags``: a burst's push may have stopped 1, 2 or 3 control periods ago. The jump
test needs about 3-4 periods after an impulse's end to see it, and meanwhile the filter explains the missing push by
its velocities; a push that *ends* has a known size afterwards (zero), so that hypothesis' likelihood ratio grows
much faster (``SiteFilter.end_test``)."""

JUMP_REPLAY_LAGS = (6, 9, 12, 15, 18, 21, 24, 30, 36)
"""Default ``EstimatorConfig.jump_replay_lags`` (control periods): when the jump test fires, the push changed some
periods ago, so the filter goes back that many periods, raises the force variance there and filters the stored
measurements again, keeping the lag whose measurements are most likely (a generalized likelihood ratio over the
change time). Raising the variances *now* instead (``()``) leaves the velocities already wrong by the time the force
is re-learnt, and the estimate swings for longer."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuning of the push estimator (units in the names).

    Attributes:
        noise_deg: encoder angle noise (standard deviation) the filter assumes, degrees, >= 0.
        force_walk_n_per_sqrt_s: random-walk intensity of the push force: its standard deviation grows by this
            much in one second without measurements. Large enough to follow a 0.1 s impulse, small enough to
            average out the encoder noise.
        initial_force_std_n: prior standard deviation of the push force at the start (the push is unknown).
        angle_process_std_rad: model error per control period on the angles (the filter's pinned model against a
            real foot).
        velocity_process_std_rad_s: model error per control period on the velocities.
        sites: the push sites of the bank; None: every site of the model (ignored for one_link).
        site_memory_s: forgetting time of the summed innovation log-likelihood that picks the site.
        one_link_assumed_site: the site one_link's moment is divided by to report a size.
        jump_window: control periods over which the jump test sums the force corrections K_F y (a sudden change:
            onset, end, or a step; module docstring).
        jump_probability: the two-sided normal tail probability below which the jump test declares a jump.
        jump_force_std_n: on a jump, the force variance is raised to at least this standard deviation, so the filter
            re-learns the push within a few periods instead of creeping at the random-walk rate.
        jump_velocity_std_rad_s: on a jump, the velocity variances are raised to at least this, since a push that
            changed some periods ago has already changed the velocities the filter believes.
        onset_force_n: dead band floor: below this estimated |force| there is no push.
        onset_sigma: dead band in standard deviations of the force estimate.
        impulse_max_s: a burst that ends within this time is an impulse; longer is a constant push.
        refractory_s: after an impulse ends, the filter corrects its velocities with a short swing of the force
            estimate the other way; onsets of the opposite sign within this time are taken as that transient.
        jump_replay_lags: on a jump, re-filter from this many periods back, the lag chosen by likelihood
            (``JUMP_REPLAY_LAGS``); empty: raise the variances at the jump instead.
        replay_velocity_std_rad_s: with replay, the velocity variances at the chosen lag are raised to at least
            this (the change may have come a few periods before the lag).
        end_test_lags: during a burst, the **end test** (``SiteFilter.end_test``) asks whether the push stopped this
            many periods ago: the filter as it was then, its force set to zero (standard deviation
            ``end_force_std_n``), filtered again over the stored measurements; empty: no end test.
        end_test_probability: the end test takes the push as ended when that replay's measurements are more likely
            than the filter's own by a likelihood ratio of at least 1 / this.
        end_test_after_s: the end test runs only once the burst has lasted this long (its first periods are the
            onset, which a push ending cannot explain).
        end_force_std_n: the force's standard deviation the end test restarts from (the push ended: near zero).
        push_prior_probability: the belief's prior probability that a force acts at a given period, against none
            (``control.belief``; with ``initial_force_std_n`` as the force's prior scale it sets how many standard
            deviations from zero an estimated force must be to be believed). 0.03: a force known to 1 N is believed
            beyond 3.9 standard deviations, the two-sided tail of the jump test's ``jump_probability`` (1e-4), so
            encoder noise at rest is not taken for a push.
    """

    noise_deg: float = 0.1
    force_walk_n_per_sqrt_s: float = 0.5
    initial_force_std_n: float = 60.0
    angle_process_std_rad: float = 1e-5
    velocity_process_std_rad_s: float = 5e-4
    sites: tuple[str, ...] | None = None
    site_memory_s: float = 0.5
    one_link_assumed_site: str = "head"
    jump_window: int = 6
    jump_probability: float = 1e-4
    jump_force_std_n: float = 60.0
    jump_velocity_std_rad_s: float = 0.1
    onset_force_n: float = 4.0
    onset_sigma: float = 0.0
    impulse_max_s: float = 0.3
    refractory_s: float = 0.2
    jump_replay_lags: tuple[int, ...] = JUMP_REPLAY_LAGS
    replay_velocity_std_rad_s: float = 0.01
    end_test_lags: tuple[int, ...] = END_TEST_LAGS
    end_test_probability: float = 1e-4
    end_test_after_s: float = 0.03
    end_force_std_n: float = 4.0
    push_prior_probability: float = 0.03

    def __post_init__(self) -> None:
        for name in (
            "noise_deg",
            "force_walk_n_per_sqrt_s",
            "initial_force_std_n",
            "angle_process_std_rad",
            "velocity_process_std_rad_s",
            "onset_force_n",
            "onset_sigma",
            "refractory_s",
            "jump_force_std_n",
            "jump_velocity_std_rad_s",
            "replay_velocity_std_rad_s",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise MjBalanceError(f"estimator {name} must be a finite number >= 0, got {value!r}")
        for name in ("site_memory_s", "impulse_max_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise MjBalanceError(f"estimator {name} must be a finite number > 0, got {value!r}")
        if self.jump_window < 1 or not 0 < self.jump_probability < 1:
            raise MjBalanceError("estimator jump_window must be >= 1 and jump_probability in (0, 1)")
        if not all(isinstance(lag, int) and lag >= 1 for lag in self.jump_replay_lags):
            raise MjBalanceError(
                "estimator jump_replay_lags must be whole numbers of periods >= 1 (or empty), "
                f"got {self.jump_replay_lags!r}"
            )
        if not all(isinstance(lag, int) and lag >= 1 for lag in self.end_test_lags):
            raise MjBalanceError(
                f"estimator end_test_lags must be whole numbers of periods >= 1 (or empty), got {self.end_test_lags!r}"
            )
        if not 0 < self.end_test_probability < 1:
            raise MjBalanceError(f"estimator end_test_probability must be in (0, 1), got {self.end_test_probability!r}")
        for name in ("end_test_after_s", "end_force_std_n"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise MjBalanceError(f"estimator {name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.push_prior_probability < 1:
            raise MjBalanceError(
                f"estimator push_prior_probability must be in (0, 1), got {self.push_prior_probability!r}"
            )
        if self.sites is not None and not self.sites:
            raise MjBalanceError("estimator sites must name at least one site (or be None for all)")

    @property
    def noise_rad(self) -> float:
        return math.radians(self.noise_deg)


def default_config() -> EstimatorConfig:
    return EstimatorConfig()
