"""Burst entries: gains for the first instants of a push whose kind is not known yet.

When a push begins, the online estimator (``mjbalance.control.estimator``) sees a force F but cannot yet tell a 0.1 s
impulse
(F x 0.1 s) from a constant push of F: the end of an impulse is seen 0.06-0.12 s after it (three_link, 1-5 N.s,
0.1 degree encoders), and a push is declared constant only after ``EstimatorConfig.impulse_max_s`` (0.33 s). The
table's entries are each optimized for one kind, and neither serves the other through that delay (measured, the
``online`` module docstring: the constant entry's lean kills 2-3 N.s impulses on three_link; upright impulse gains
lose 30-50 N constant pushes). A **burst entry** for force F is one gain set K_b and a lean fraction a, optimized
over both outcomes (our addition; the paper's Fig. 2 does not say what is applied before the push is known):

- **Cases.** For each force f in ``force_fractions`` x F (the estimate overshoots the force by 10-25% early, and the
  entry at or above the estimate is used): the impulse f x 0.1 s with the switch to its table entry at each of
  ``impulse_switch_s``, and the constant push f with the switch to its table entry at ``constant_switch_s``; every
  case from upright at rest, on the true state (the estimator's noise is not modelled here).
- **Controller.** Until the switch, tau = -K_b (x - x_b) with x_b = (1 - a) x_r(K_b, 0) + a x_r(K_b, F), x_r the rest
  target (``equilibrium.rest_desired_state``: the closed loop rests ``margin_rad`` inside every range, upright or
  leaning into F). After it, the table entry of the true push with its rest target, as the online controller does
  once it knows the kind.
- **Cost and optimizer** as ``mjbalance.synthesis.optimize``: the paper's cost over ``horizon_s`` plus the fall penalty
per
  failed case, SLSQP on the scaled gains (``optimize.gain_scale``) and a in [0, 1], the forward-difference gradient
  as one batched simulation of every perturbed set x every case. Starts: the previous burst entry, and the impulse
  and constant entries' gains with a = 0, 0.5, 1; the cheapest is used.
- **Check.** Every case again over ``verify_horizon_s`` with the max-push rule (``maxpush.verify_config``);
  ``all_balanced`` is that. The online controller uses only balanced entries.
- **Chain.** F = ``step_n``, 2 ``step_n``, ... each continued from the previous optimum, until ``max_fails`` sizes in a
  row fail or F passes the table's constant frontier.

Entries live in the push table's ``bursts`` section (``PushTable.put_burst``), keyed by foot, site and direction.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.optimize

from mjbalance import constants as C
from mjbalance.core.equilibrium import rest_desired_state
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.core.sim import SimConfig, simulate
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.synthesis.optimize import gain_scale, penalized_case_costs


@dataclass(frozen=True)
class BurstConfig:
    """Cases, optimizer and chain settings of the burst entries (module docstring)."""

    impulse_switch_s: tuple[float, ...] = (0.13, 0.17, 0.22)
    constant_switch_s: float = 0.33
    force_fractions: tuple[float, ...] = (0.75, 1.0)
    horizon_s: float = 3.0
    verify_horizon_s: float = 6.0
    maxiter: int = 30
    fd_step: float = 1e-3
    ftol: float = 1e-8
    bound: float = 6.0
    fall_penalty: float = 1.0
    margin_rad: float = C.REST_MARGIN_RAD
    step_n: float = 5.0
    max_fails: int = 2
    continuation: bool = False
    state_noise_rad: float = 1e-3
    state_noise_rad_s: float = 0.05
    noise_draws: int = 2
    noise_seed: int = 0
    nthread: int = 1

    def __post_init__(self) -> None:
        if not self.impulse_switch_s or min(self.impulse_switch_s) < C.IMPULSE_DURATION_S:
            raise MjBalanceError(f"burst impulse_switch_s must be times >= {C.IMPULSE_DURATION_S} s")
        if self.constant_switch_s <= 0 or not self.force_fractions or min(self.force_fractions) <= 0:
            raise MjBalanceError("burst constant_switch_s and force_fractions must be > 0")
        if self.state_noise_rad < 0 or self.state_noise_rad_s < 0 or self.noise_draws < 0:
            raise MjBalanceError("burst state noise and noise_draws must be >= 0")
        if self.step_n <= 0 or self.max_fails < 1 or self.maxiter < 1:
            raise MjBalanceError("burst step_n must be > 0, max_fails and maxiter >= 1")

    def describe(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class BurstCases:
    """The cases of one burst entry: pushes, switch times and the table entries taken over after the switch."""

    force_n: float
    direction: int
    site: str
    pushes: tuple[Push, ...]
    switch_s: np.ndarray
    post_gains: np.ndarray
    post_desired: np.ndarray
    state_noise: np.ndarray
    """(cases, control steps, 2n): added to the state the burst gains see (zero for the first copy of the cases:
    the true state; the estimator's error, as white noise, for the others)."""


def burst_cases(bm: BalanceModel, table, force_n: float, direction: int, site: str, config: BurstConfig) -> BurstCases:
    """The cases for a burst of ``force_n`` (raises ``TableError`` when the table has no entry for one of them)."""
    pushes, switch, gains, desired = [], [], [], []
    for frac in config.force_fractions:
        f = frac * force_n
        imp = table.lookup(bm, "impulse", f * C.IMPULSE_DURATION_S, direction, site=site)
        con = table.lookup(bm, "constant", f, direction, site=site)
        x_imp = _rest(bm, imp.gains, 0.0, site, config, imp.desired_state)
        x_con = _rest(bm, con.gains, direction * f, site, config, con.desired_state)
        for t in config.impulse_switch_s:
            pushes.append(Push("impulse", f * C.IMPULSE_DURATION_S, direction, site))
            switch.append(t)
            gains.append(imp.gains)
            desired.append(x_imp)
        pushes.append(Push("constant", f, direction, site))
        switch.append(config.constant_switch_s)
        gains.append(con.gains)
        desired.append(x_con)
    copies = 1 + config.noise_draws  # the true state, then ``noise_draws`` noisy estimates of it
    rng = np.random.default_rng(config.noise_seed)
    n, steps = bm.n_joints, round(config.horizon_s / C.CONTROL_PERIOD_S) + 1
    noise = np.zeros((copies * len(pushes), steps, 2 * n))
    shape = (config.noise_draws * len(pushes), steps, n)
    noise[len(pushes) :, :, :n] = rng.normal(0.0, config.state_noise_rad, shape)
    noise[len(pushes) :, :, n:] = rng.normal(0.0, config.state_noise_rad_s, shape)
    gains_a, desired_a = np.array(gains), np.array(desired)
    return BurstCases(force_n, direction, site, tuple(pushes) * copies, np.tile(switch, copies),
                      np.tile(gains_a, (copies, 1, 1)), np.tile(desired_a, (copies, 1)), noise)  # fmt: skip


def _rest(bm, gains, force_n, site, config, fallback) -> np.ndarray:
    target = rest_desired_state(bm, gains, force_n, site, config.margin_rad)
    return np.asarray(fallback, float) if target is None else target


def burst_desired_state(
    bm: BalanceModel, gains: np.ndarray, lean_fraction: float, force_n: float, site: str, margin_rad: float
) -> np.ndarray:
    """x_b = (1 - a) x_r(K_b, 0) + a x_r(K_b, F) (module docstring); a rest target that does not exist counts as
    upright."""
    n = bm.n_joints
    x0 = rest_desired_state(bm, gains, 0.0, site, margin_rad)
    x1 = rest_desired_state(bm, gains, force_n, site, margin_rad)
    x0 = np.zeros(2 * n) if x0 is None else x0
    x1 = np.zeros(2 * n) if x1 is None else x1
    return (1.0 - lean_fraction) * x0 + lean_fraction * x1


class BurstSwitch:
    """Batched controller: per case, tau = -K_b (x - x_b) before its switch time, the post entry's after it."""

    def __init__(self, burst_gains, burst_desired, switch_s, post_gains, post_desired, state_noise=None) -> None:
        self.kb, self.xb = np.asarray(burst_gains, float), np.asarray(burst_desired, float)
        self.switch_s = np.asarray(switch_s, float)
        self.kp, self.xp = np.asarray(post_gains, float), np.asarray(post_desired, float)
        self.noise = None if state_noise is None else np.asarray(state_noise, float)

    def reset(self, n_cases: int) -> None:
        if len(self.kb) != n_cases:
            raise MjBalanceError(f"BurstSwitch holds {len(self.kb)} cases, the simulation has {n_cases}")

    def torques(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        x = np.concatenate([q, qd], axis=1)
        before = (time_s < self.switch_s - 1e-9)[:, None]
        x_b = x
        if self.noise is not None:  # the burst gains act on a noisy estimate; after the switch, as the table's
            x_b = x + self.noise[:, min(round(time_s / C.CONTROL_PERIOD_S), self.noise.shape[1] - 1)]
        tau_b = -np.einsum("cij,cj->ci", self.kb, x_b - self.xb)
        tau_p = -np.einsum("cij,cj->ci", self.kp, x - self.xp)
        return np.where(before, tau_b, tau_p)


@dataclass
class _Run:
    bm: BalanceModel
    cases: BurstCases
    config: BurstConfig
    scale: np.ndarray
    sets: int = 0
    batches: int = 0

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, float]:
        n = self.bm.n_joints
        return z[:-1].reshape(n, 2 * n) * self.scale, float(z[-1])

    def controller(self, zs: np.ndarray) -> BurstSwitch:
        c = self.cases
        kb, xb = [], []
        for z in zs:
            k, a = self.unpack(z)
            x = burst_desired_state(self.bm, k, a, c.direction * c.force_n, c.site, self.config.margin_rad)
            kb += [k] * len(c.pushes)
            xb += [x] * len(c.pushes)
        m = len(zs)
        return BurstSwitch(kb, xb, np.tile(c.switch_s, m), np.tile(c.post_gains, (m, 1, 1)),
                           np.tile(c.post_desired, (m, 1)), np.tile(c.state_noise, (m, 1, 1)))  # fmt: skip

    def cost(self, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cost per set, failed (sets, cases)) over ``horizon_s`` (``optimize.penalized_case_costs``)."""
        self.sets += len(zs)
        self.batches += 1
        cfg = self.config
        ctl = self.controller(zs)
        res = simulate(self.bm, ctl, list(self.cases.pushes) * len(zs), cost_reference=ctl.xp,
                       config=SimConfig(horizon_s=cfg.horizon_s, nthread=cfg.nthread, record=True,
                                        stop_on_failure=True))  # fmt: skip
        per_case = penalized_case_costs(self.bm, res, cfg.horizon_s, cfg.fall_penalty)
        c = len(self.cases.pushes)
        return per_case.reshape(len(zs), c).sum(axis=1), res.failed.reshape(len(zs), c)

    def verify(self, z: np.ndarray) -> tuple[bool, list[str], float | None]:
        """(every true-state case balanced, their failures, the fraction of noisy cases balanced)."""
        from mjbalance.core.recovery import verify_config

        self.sets += 1
        self.batches += 1
        ctl = self.controller(z[None])
        res = simulate(self.bm, ctl, list(self.cases.pushes),
                       config=verify_config(self.config.verify_horizon_s, self.config.nthread))  # fmt: skip
        true_state = len(self.cases.pushes) // (1 + self.config.noise_draws)  # the first copy: no noise
        ok = res.balanced[:true_state]
        return (
            bool(ok.all()),
            [r for r in res.fail_reason[:true_state] if r],
            float(res.balanced[true_state:].mean()) if len(res.balanced) > true_state else None,
        )


def optimize_burst(
    bm: BalanceModel,
    table,
    force_n: float,
    direction: int,
    site: str,
    config: BurstConfig = BurstConfig(),
    previous: dict | None = None,
) -> dict:
    """Optimize the burst entry for ``force_n`` (module docstring); the JSON-ready record."""
    t0 = time.perf_counter()
    cases = burst_cases(bm, table, force_n, direction, site, config)
    scale = gain_scale(bm)
    run = _Run(bm, cases, config, scale)
    bound = config.bound
    starts: dict[str, np.ndarray] = {}
    if previous is not None:
        starts["previous"] = _z(np.asarray(previous["gains"], float), previous["lean_fraction"], scale, bound)
    for name, k in (("impulse", cases.post_gains[0]), ("constant", cases.post_gains[-1])):
        for a in (0.0, 0.5, 1.0):
            starts[f"{name}/a={a:g}"] = _z(k, a, scale, bound)
    names = list(starts)
    c0, _ = run.cost(np.stack([starts[k] for k in names]))
    i0 = int(np.argmin(c0))
    z0, ref = starts[names[i0]], max(float(c0[i0]), 1e-9)
    best = {"f": float(c0[i0]), "z": z0.copy()}
    evals = {"n": 0}

    def note(z: np.ndarray, f: float) -> None:
        if f < best["f"]:
            best["f"], best["z"] = f, z.copy()

    def fun(z: np.ndarray) -> float:
        evals["n"] += 1
        f = float(run.cost(z[None])[0][0])
        note(z, f)
        return f / ref

    def jac(z: np.ndarray) -> np.ndarray:
        evals["n"] += 1
        h = config.fd_step
        zs = np.repeat(z[None], len(z) + 1, axis=0)
        zs[1:] += h * np.eye(len(z))
        c, _ = run.cost(zs)
        for zi, ci in zip(zs, c, strict=True):
            note(zi, float(ci))
        return (c[1:] - c[0]) / h / ref

    res = scipy.optimize.minimize(fun, z0, jac=jac, method="SLSQP",
                                  bounds=[(-bound, bound)] * (len(z0) - 1) + [(0.0, 1.0)],
                                  options={"maxiter": config.maxiter, "ftol": config.ftol})  # fmt: skip
    gains, lean = run.unpack(best["z"])
    balanced, reasons, noisy_rate = run.verify(best["z"])
    return {
        "size": round(float(force_n), 4),
        "unit": "N",
        "gains": np.round(gains, 8).tolist(),
        "lean_fraction": round(lean, 8),
        "desired_state": np.round(
            burst_desired_state(bm, gains, lean, direction * force_n, site, config.margin_rad), 10
        ).tolist(),
        "cost": best["f"],
        "start_cost": float(c0[i0]),
        "started_from": names[i0],
        "iterations": int(getattr(res, "nit", 0)),
        "evaluations": evals["n"],
        "gain_sets_simulated": run.sets,
        "batches": run.batches,
        "wall_time_s": round(time.perf_counter() - t0, 3),
        "status": str(res.message),
        "all_balanced": balanced,
        "fail_reasons": sorted(set(reasons)),
        "noisy_balanced_fraction": noisy_rate,
    }


def _z(gains: np.ndarray, lean: float, scale: np.ndarray, bound: float) -> np.ndarray:
    return np.concatenate([np.clip((gains / scale).ravel(), -bound, bound), [float(lean)]])


def burst_chain(
    bm: BalanceModel,
    table_path: str | Path,
    direction: int,
    site: str = "head",
    config: BurstConfig = BurstConfig(),
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Optimize a chain of burst entries (module docstring) into the table file, saving it after every entry (a
    rerun reads back the sizes already there and goes on). Returns the chain's summary."""
    from mjbalance.control.table import load_table

    table = load_table(bm.name, table_path)
    foot = table.check_model(bm)  # the model's foot key; raises for a table of another body or foot
    frontier = table.frontier(foot, "constant", site, direction)["largest_balanced"]
    if not frontier:
        raise TableError(f"table has no balanced constant entries at {site} (direction {direction:+d}, {foot})")
    done = {round(e["size"], 4): e for e in table.burst_entries(foot, site, direction, balanced_only=False)}
    previous, fails, force, stop = None, 0, config.step_n, None
    while True:
        if force > frontier + 1e-9:
            stop = f"the constant frontier {frontier:g} N"
            break
        rec = done.get(round(force, 4))
        if rec is None:
            try:
                rec = optimize_burst(bm, table, force, direction, site, config, previous)
            except TableError as e:
                stop = f"no table entry for a case: {e}"
                break
            table.put_burst(foot, site, direction, rec, config.describe())
            table.save(table_path)
        if progress is not None:
            progress(rec)
        if rec["all_balanced"]:
            previous, fails = (rec if config.continuation else None), 0
        else:
            fails += 1
            if fails >= config.max_fails:
                stop = f"{fails} sizes in a row not balanced"
                break
        force = round(force + config.step_n, 4)
    table.finish_bursts(foot, site, direction, stop)
    table.save(table_path)
    ok = table.burst_entries(foot, site, direction)
    return {"model": bm.name, "foot": foot, "site": site, "direction": direction,
            "largest_balanced_n": ok[-1]["size"] if ok else None, "entries": len(ok), "stop_reason": stop}  # fmt: skip
