"""Why three_link cannot simply copy two_link's recovery (Table 1's impulse row is not monotone from two to three
links): with the knee held straight three_link's body is two_link's, but holding it takes more knee torque than
linear feedback can give within the knee's 0.01 rad margin to its stop at a gain that is stable at the control
period. Both halves are computed here, independently of the optimizer."""

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.control.table import load_table
from mjbalance.core.lqr import linearize, weighted_lqr_gains
from mjbalance.core.pushes import Push
from mjbalance.core.recovery import table_gains_for
from mjbalance.core.sim import LinearFeedback, SimConfig, simulate
from mjbalance.synthesis.optimize import STIFF_ANGLE_WEIGHT, stiff_lqr_gains

UNSTABLE_KNEE_GAIN_NM_PER_RAD = 3000.0
"""A knee angle gain this large, the stiff-knee LQR's other gains kept, is unstable at the control period."""


def test_a_knee_angle_gain_of_3000_nm_per_rad_is_unstable_at_the_control_period(model_cache):
    """The stiff-knee LQR (a DARE solution) stops near 1.5e3 N.m/rad however large the knee's weight; raising its
    knee angle gain to 3e3 N.m/rad gives a closed-loop spectral radius above 1 for every knee damping scanned."""
    bm = model_cache("three_link", "pinned")
    a, b = linearize(bm)
    k = stiff_lqr_gains(bm, ("knee",))
    kn, n = bm.joint_names.index("knee"), bm.n_joints
    assert np.abs(np.linalg.eigvals(a - b @ k)).max() < 1.0
    w = np.ones(2 * n)
    w[kn] = 1e3 * STIFF_ANGLE_WEIGHT
    k_stiffer = weighted_lqr_gains(bm, w, C.TORQUE_COST_WEIGHT * np.ones(n))
    assert k[kn, kn] < k_stiffer[kn, kn] < 2000.0  # a 1000x larger weight: the gain barely moves
    radii = []
    for damping_scale in np.geomspace(0.05, 50.0, 60):
        kk = k.copy()
        kk[kn, kn] = UNSTABLE_KNEE_GAIN_NM_PER_RAD
        kk[kn, n + kn] = k[kn, n + kn] * damping_scale
        radii.append(np.abs(np.linalg.eigvals(a - b @ kk)).max())
    assert min(radii) > 1.0


def test_holding_the_knee_locked_through_two_links_recovery_needs_more_than_the_margin_gives(model_cache):
    """Along two_link's recovery from its table's largest head impulse, the knee torque that would keep three_link's
    knee straight (``mj_inverse`` on three_link, knee at 0, the push force included) exceeds 0.01 rad x 3e3 N.m/rad,
    the most a stable knee gain gives before the knee passes its stop. It stays within the knee's 245 N.m limit:
    the torque exists; linear feedback on the knee's own angle cannot produce it in time."""
    b2, b3 = model_cache("two_link", "pinned"), model_cache("three_link", "pinned")
    table = load_table("two_link")
    size = table.frontier("pinned", "impulse", "head", 1)["largest_balanced"]
    gains, x_d = table_gains_for(b2, table, "impulse", "head", 1)(size)
    res = simulate(b2, LinearFeedback(gains, x_d), [Push("impulse", size, 1, "head")],
                   config=SimConfig(horizon_s=3.0, nthread=1, record=True))  # fmt: skip
    assert res.balanced[0]
    m, d = b3.model, mujoco.MjData(b3.model)
    body, point = b3.push_point("head")
    q2, qd2, force = res.q[0], res.qd[0], res.push_force_n[0]
    kn = b3.joint_names.index("knee")
    knee_torque = []
    for i in range(len(q2) - 1):
        d.qpos[:], d.qvel[:], d.qacc[:] = 0.0, 0.0, 0.0
        d.qpos[b3.qpos_adr] = [q2[i, 0], 0.0, q2[i, 1]]
        d.qvel[b3.dof_adr] = [qd2[i, 0], 0.0, qd2[i, 1]]
        acc = (qd2[i + 1] - qd2[i]) / C.CONTROL_PERIOD_S
        d.qacc[b3.dof_adr] = [acc[0], 0.0, acc[1]]
        mujoco.mj_inverse(m, d)
        push_generalized = np.zeros(m.nv)
        at = d.xpos[body] + d.xmat[body].reshape(3, 3) @ point
        mujoco.mj_applyFT(m, d, np.array([force[i], 0.0, 0.0]), np.zeros(3), at, body, push_generalized)
        knee_torque.append((d.qfrc_inverse - push_generalized)[b3.dof_adr[kn]])
    knee_torque = np.array(knee_torque)
    margin_rad = 0.0 - b3.joint_range_rad[kn, 0]
    assert np.isclose(margin_rad, 0.01)
    assert knee_torque.max() > 2 * margin_rad * UNSTABLE_KNEE_GAIN_NM_PER_RAD
    assert np.abs(knee_torque).max() < b3.torque_limit_nm[kn]
