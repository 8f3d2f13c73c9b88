"""Gains fitted to a recovery: the linear feedback closest to a trajectory's torques, and how far it stays.

A start for ``synthesis.exact`` (the bound's certified recovery, ``analysis.bounds``, fitted with the entry's desired
state), and a measure of how far the paper's family is from an optimal recovery: the residual of the recovery's
torques on its own state error (0 when one gain matrix reproduces every torque).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push


def smooth_clip(u: Any, limit: Any, sharpness: int) -> Any:
    """u / (1 + (u / limit)^m)^(1/m): the identity for small u, +-limit for large (CasADi symbols or numbers)."""
    v2 = (u / limit) * (u / limit)
    return u / (1 + v2 ** (sharpness // 2)) ** (1.0 / sharpness)


@dataclass(frozen=True)
class TrajectoryFit:
    """The linear feedback closest to a recovery: tau ~ clip(-K (x - x_d)) by least squares.

    Attributes:
        gains: K (n, 2n) of the smooth-saturated fit (a start for the NLP).
        linear_gains: K of the plain least squares tau ~ -K (x - x_d), without saturation.
        residual: |tau - clip(-K e)|_F / |tau|_F of ``gains`` (0: a linear feedback reproduces every torque).
        linear_residual: the same for ``linear_gains`` and no clip.
        joint_residual: (n,) the first residual per joint.
    """

    gains: np.ndarray
    linear_gains: np.ndarray
    residual: float
    linear_residual: float
    joint_residual: np.ndarray

    def record(self) -> dict[str, Any]:
        return {"residual": self.residual, "linear_residual": self.linear_residual,
                "joint_residual": self.joint_residual.tolist()}  # fmt: skip


def fit_trajectory_gains(states: np.ndarray, torques: np.ndarray, desired_state: np.ndarray,
                         torque_limit_nm: np.ndarray, sharpness: int = 16) -> TrajectoryFit:  # fmt: skip
    """The gains whose saturated feedback -K (x_k - x_d) comes closest to ``torques`` (N, n) along ``states``
    (N or N+1, 2n): plain least squares, then the smooth-saturated least squares from it (SciPy)."""
    tau = np.asarray(torques, float)
    e = np.asarray(states, float)[: len(tau)] - np.asarray(desired_state, float)
    n = tau.shape[1]
    lim = np.asarray(torque_limit_nm, float)
    k_lin = -np.linalg.lstsq(e, tau, rcond=None)[0].T
    norm = max(float(np.linalg.norm(tau)), 1e-12)
    scale = np.maximum(np.abs(k_lin), 1e-3 * np.abs(k_lin).max() + 1e-9)

    def resid(zv: np.ndarray) -> np.ndarray:
        k = zv.reshape(n, 2 * n) * scale
        return ((smooth_clip(-e @ k.T, lim, sharpness) - tau) / lim).ravel()

    sol = scipy.optimize.least_squares(resid, (k_lin / scale).ravel(), method="trf", max_nfev=200)
    k_fit = sol.x.reshape(n, 2 * n) * scale
    fitted = np.clip(-e @ k_fit.T, -lim, lim)
    return TrajectoryFit(
        gains=k_fit,
        linear_gains=k_lin,
        residual=float(np.linalg.norm(fitted - tau) / norm),
        linear_residual=float(np.linalg.norm(-e @ k_lin.T - tau) / norm),
        joint_residual=np.linalg.norm(fitted - tau, axis=0) / np.maximum(np.linalg.norm(tau, axis=0), 1e-12),
    )


def bound_trajectory(bm: BalanceModel, kind: str, site: str, direction: int) -> Any | None:
    """The shipped certificate (``analysis.bounds``) of this row, or None where ``data/bounds`` has none."""
    from mjbalance.analysis.bounds.certificate import load_certificate
    from mjbalance.analysis.bounds.rows import BOUNDS_DIR, RowKey

    path = BOUNDS_DIR / f"{RowKey(bm.name, bm.foot_variant, kind, site, direction).name}.npz"
    return load_certificate(path) if path.exists() else None


def bound_fit(bm: BalanceModel, push: Push, desired_state: np.ndarray) -> TrajectoryFit | None:
    """``fit_trajectory_gains`` on the certified recovery of ``push``'s row, with the entry's desired state."""
    cert = bound_trajectory(bm, push.kind, push.location, push.direction)
    if cert is None:
        return None
    return fit_trajectory_gains(cert.states, cert.torques, desired_state, bm.torque_limit_nm)
