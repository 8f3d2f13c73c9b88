"""Contact read-outs of the real foot, per control step: where the ground pushes and whether the foot stays put.

Everything here is read from a ``SimResult`` recorded with ``record=True`` (the foot's planar pose, the torques and
the ``foot_floor`` contact sensor), or from MuJoCo's own contact list when a case is replayed with a plain ``MjData``
(``replay_contacts``). The centre of pressure is ``floor_contacts``'s, from the contact list: the one CoP function,
which the dm_control tasks and the renderer use too.

Conventions (the foot's planar root joints; see ``models``): the foot body's origin is the ankle, at
``(root_x, 0, ankle_height + root_z)``; its pitch turns about -y, so a positive pitch lifts the toe. Positions along
the sole are measured in the foot's frame from the point under the ankle, positive toward the toe; the sole spans
``[-heel_m, toe_m]``.

- ``cop_x_m``: the CoP along the sole (NaN without contact);
- ``cop_margin_m``: distance from the CoP to the nearer sole edge (negative outside the sole);
- ``normal_force_n`` / ``tangential_force_n``: the ground force on the sole, along world z and x;
- ``friction_use``: ``|F_t| / (mu F_n)`` (1 = on the friction cone);
- ``pitch_rad``: the foot's pitch;
- ``slip_m``: horizontal displacement, accumulated while in contact, of the sole's material point under the CoP (a
  foot that rolls about an edge does not slip; one that slides does);
- ``penetration_m``: the deepest sole-floor contact (MuJoCo's contact distance);
- ``n_contacts``: active sole-floor contacts (4 when flat: a box on a plane; 2 on an edge; 0 in the air).

The contact quantities come from MuJoCo's contact list, by replaying each recorded case on a plain ``MjData``
(``replay_contacts``); the pose from the recording.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import PushLike, horizontal_push_wrench
from mjbalance.core.sim import SimResult, push_schedule
from mjbalance.errors import MjBalanceError

CONTACT_FOUND_MIN = 0.5
"""The sensor's ``found`` is the number of active contacts (a float); at least one means the sole touches."""


@dataclass(frozen=True)
class ContactTrace:
    """Per-case, per-sample contact read-outs, each ``(n_cases, n_steps + 1)`` (the simulator's state samples).

    Samples after a case failed (it stops stepping) repeat its last state; ``valid`` marks the samples up to and
    including the failure.
    """

    time_s: np.ndarray
    valid: np.ndarray
    in_contact: np.ndarray
    cop_x_m: np.ndarray
    cop_margin_m: np.ndarray
    normal_force_n: np.ndarray
    tangential_force_n: np.ndarray
    friction_use: np.ndarray
    pitch_rad: np.ndarray
    slip_m: np.ndarray
    penetration_m: np.ndarray
    n_contacts: np.ndarray
    ankle_torque_nm: np.ndarray

    @property
    def n_cases(self) -> int:
        return self.valid.shape[0]


def friction_coefficient(bm: BalanceModel) -> float:
    """The sliding friction of the sole on the floor (MuJoCo takes the larger of the two geoms')."""
    m = bm.model
    floor = m.geom(C.FLOOR_GEOM).id
    return float(max(m.geom_friction[bm.sole_geom_id, 0], m.geom_friction[floor, 0]))


def sole_point_world(bm: BalanceModel, foot_pose: np.ndarray, u_m: np.ndarray | float) -> np.ndarray:
    """World (x, z) of the sole's bottom point ``u_m`` along the sole (from under the ankle), per foot pose.

    Args:
        foot_pose: (..., 3) root x, root z, pitch.
        u_m: position along the sole, broadcast against ``foot_pose[..., 0]``.
    Returns:
        (..., 2) world x and z.
    """
    x, z, p = foot_pose[..., 0], foot_pose[..., 1], foot_pose[..., 2]
    h = bm.foot.ankle_height_m
    c, s = np.cos(p), np.sin(p)
    u = np.asarray(u_m, dtype=float)
    # rotation about -y by p: foot x axis = (c, s), foot z axis = (-s, c) in world (x, z)
    wx = x + c * u + s * h
    wz = h + z + s * u - c * h
    return np.stack([wx, wz], axis=-1)


def _valid_mask(result: SimResult) -> np.ndarray:
    n_samples = len(result.time_s)
    valid = np.ones((result.n_cases, n_samples), dtype=bool)
    for i in range(result.n_cases):
        if result.failed[i]:
            valid[i, result.time_s > result.fail_time_s[i] + 1e-9] = False
    return valid


def contact_trace(bm: BalanceModel, result: SimResult, pushes: Sequence[PushLike | None]) -> ContactTrace:
    """The read-outs of every case of a recorded result of a contact-foot model.

    The pose comes from the recording; the contact forces, CoP, contact count and penetration from MuJoCo's
    contact list, by replaying each case (``replay_contacts``, bit-exact with the batch, about 10 ms per 3 s case).
    The ``foot_floor`` sensor's ``pos`` is not used as the CoP: it is the contact points' mean weighted by the
    full force norm, which differs from the CoP by millimetres once the corners carry unequal friction.
    """
    if bm.foot_variant == "pinned":
        raise MjBalanceError("contact read-outs need the contact foot; this model is pinned to the world")
    if result.foot_pose is None or result.tau is None:
        raise MjBalanceError("contact read-outs need a result simulated with SimConfig(record=True)")
    if len(pushes) != result.n_cases:
        raise MjBalanceError(f"{len(pushes)} pushes for a result of {result.n_cases} cases")
    replays = [replay_contacts(bm, result, pushes, i) for i in range(result.n_cases)]
    pose = result.foot_pose
    x, z, p = pose[..., 0], pose[..., 1], pose[..., 2]
    h = bm.foot.ankle_height_m
    c, s = np.cos(p), np.sin(p)
    n_contacts = np.stack([r.n_contacts for r in replays])
    in_contact = n_contacts > 0
    cop_w = np.stack([r.cop_world_m for r in replays])
    force = np.stack([r.force_n for r in replays])
    # CoP along the sole: project (cop - ankle) on the foot's x axis
    cop_x = (cop_w[..., 0] - x) * c + (cop_w[..., 1] - (h + z)) * s
    toe, heel = bm.foot.toe_m, bm.foot.heel_m
    margin = np.minimum(toe - cop_x, cop_x + heel)
    fx, fz = force[..., 0], force[..., 1]
    mu = friction_coefficient(bm)
    with np.errstate(invalid="ignore", divide="ignore"):
        use = np.where(fz > 0, np.abs(fx) / (mu * fz), 0.0)
    # slip: the material point under the CoP at sample k, from k to k+1, while in contact at both
    u = np.nan_to_num(cop_x)
    here = sole_point_world(bm, pose[:, :-1], u[:, :-1])[..., 0]
    there = sole_point_world(bm, pose[:, 1:], u[:, :-1])[..., 0]
    both = in_contact[:, :-1] & in_contact[:, 1:]
    step = np.where(both, there - here, 0.0)
    slip = np.concatenate([np.zeros((pose.shape[0], 1)), np.cumsum(step, axis=1)], axis=1)
    tau = np.concatenate([result.tau[..., 0], result.tau[:, -1:, 0]], axis=1)
    return ContactTrace(
        time_s=result.time_s,
        valid=_valid_mask(result),
        in_contact=in_contact,
        cop_x_m=cop_x,
        cop_margin_m=margin,
        normal_force_n=fz,
        tangential_force_n=fx,
        friction_use=use,
        pitch_rad=p,
        slip_m=slip,
        penetration_m=np.stack([r.penetration_m for r in replays]),
        n_contacts=n_contacts,
        ankle_torque_nm=tau,
    )


def sole_corner_penetration_m(bm: BalanceModel, foot_pose: np.ndarray) -> np.ndarray:
    """Depth of the lower sole corner below the floor (>= 0), from the pose alone (a box on a plane)."""
    corners_z = np.stack(
        [
            sole_point_world(bm, foot_pose, bm.foot.toe_m)[..., 1],
            sole_point_world(bm, foot_pose, -bm.foot.heel_m)[..., 1],
        ],
        axis=-1,
    )
    return np.maximum(0.0, -corners_z.min(axis=-1))


@dataclass(frozen=True)
class ReplayedContacts:
    """One case replayed on a plain ``MjData``: MuJoCo's own contact list at every state sample.

    Like the simulator's sensor read-out, sample k holds the contacts of the last physics substep before it
    (MuJoCo computes contacts before integrating), 2 ms earlier than the pose.

    Attributes:
        n_contacts: (n_steps + 1,) sole-floor contacts in ``data.contact`` with a positive normal force.
        penetration_m: (n_steps + 1,) deepest penetration among them (minus the smallest contact distance), >= 0.
        cop_world_m: (n_steps + 1, 2) world (x, z) of the CoP: the contact points weighted by normal force
            (NaN without contact); the net ground moment about it has no y part.
        force_n: (n_steps + 1, 2) world (x, z) ground force on the sole (sum of ``mj_contactForce``).
        qpos: (n_steps + 1, nq) the replayed full state, to compare with the recorded one.
    """

    n_contacts: np.ndarray
    penetration_m: np.ndarray
    cop_world_m: np.ndarray
    force_n: np.ndarray
    qpos: np.ndarray


def replay_contacts(
    bm: BalanceModel, result: SimResult, pushes: Sequence[PushLike | None], case: int, past_failure: bool = False
) -> ReplayedContacts:
    """Replay one recorded case (its torques and its push) on a plain ``MjData`` and read ``data.contact``.

    The replay applies the recorded torques with the simulator's zero-order hold and its push schedule, so the
    state follows the batch's bit for bit; it stops where the case failed (later samples repeat the last one), or
    with ``past_failure`` goes on to the end (for a result whose failed cases kept stepping,
    ``SimResult.stopped_on_failure`` False). The read-outs are ``floor_contacts``'s.
    """
    if result.tau is None or result.q is None or result.qd is None:
        raise MjBalanceError("replay needs a result simulated with SimConfig(record=True)")
    m = bm.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(C.STAND_KEY).id)
    d.qpos[bm.qpos_adr] = result.q[case, 0]
    d.qvel[bm.dof_adr] = result.qd[case, 0]
    mujoco.mj_forward(m, d)
    n_steps = result.tau.shape[1]
    substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
    force, body, point = push_schedule(bm, [pushes[case]], n_steps)
    count = np.zeros(n_steps + 1, dtype=int)
    pen = np.zeros(n_steps + 1)
    cop = np.full((n_steps + 1, 2), np.nan)
    grf = np.zeros((n_steps + 1, 2))
    qpos = np.zeros((n_steps + 1, m.nq))
    last = n_steps
    if result.failed[case] and not past_failure:
        last = min(n_steps, round(result.fail_time_s[case] / C.CONTROL_PERIOD_S))
    for k in range(n_steps + 1):
        qpos[k] = d.qpos
        floor = floor_contacts(m, d)
        count[k], pen[k] = floor.n_contacts, floor.penetration_m
        cop[k], grf[k] = floor.cop_world_m[[0, 2]], floor.force_n[[0, 2]]
        if k >= last:
            qpos[k + 1 :] = d.qpos
            count[k + 1 :], pen[k + 1 :], cop[k + 1 :], grf[k + 1 :] = count[k], pen[k], cop[k], grf[k]
            break
        d.ctrl[bm.actuator_ids] = result.tau[case, k]
        d.xfrc_applied[:] = 0.0
        f = force[0, k]
        if f:
            b = body[0, k]
            world_pt = d.xpos[b] + d.xmat[b].reshape(3, 3) @ point[0, k]
            d.xfrc_applied[b] = horizontal_push_wrench(f, world_pt, d.xipos[b])
        mujoco.mj_step(m, d, nstep=substeps)
    return ReplayedContacts(n_contacts=count, penetration_m=pen, cop_world_m=cop, force_n=grf, qpos=qpos)


@dataclass(frozen=True)
class FloorContacts:
    """The sole-floor contacts of one ``MjData`` (after ``mj_forward`` or a step).

    Attributes:
        n_contacts: contacts between the sole and the floor with a positive normal force.
        penetration_m: the deepest of them (minus the smallest contact distance), >= 0.
        cop_world_m: (3,) the centre of pressure: their points weighted by normal force (NaN without contact).
            Contacts lie in the floor plane, so the normal forces have no moment about it and the friction forces
            none about its pitch axis.
        force_n: (3,) world ground force on the sole, N (the sum of ``mj_contactForce``).
    """

    n_contacts: int
    penetration_m: float
    cop_world_m: np.ndarray
    force_n: np.ndarray


def floor_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> FloorContacts:
    """The centre of pressure and ground force of the sole from MuJoCo's contact list (``data.contact``).

    This is the package's one CoP: the ``foot_floor`` sensor's ``pos`` weights the contact points by the full force
    norm and is millimetres off it (see ``sensor_cop_x_m``). The sole and the floor are the geoms named
    ``constants.SOLE_GEOM`` and ``constants.FLOOR_GEOM`` (no contacts for a model without them)."""
    m = model
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, C.FLOOR_GEOM)
    sole = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, C.SOLE_GEOM)
    f6 = np.zeros(6)
    count, fn_sum, deepest = 0, 0.0, 0.0
    weighted = np.zeros(3)
    grf = np.zeros(3)
    for i in range(data.ncon):
        con = data.contact[i]
        if {int(con.geom[0]), int(con.geom[1])} != {floor, sole}:
            continue
        mujoco.mj_contactForce(m, data, i, f6)
        if f6[0] <= 0:
            continue
        world = con.frame.reshape(3, 3).T @ f6[:3]
        if int(con.geom[0]) == sole:  # mj_contactForce gives the force on geom2
            world = -world
        count += 1
        deepest = max(deepest, -float(con.dist))
        fn_sum += f6[0]
        weighted += f6[0] * con.pos
        grf += world
    cop = weighted / fn_sum if fn_sum > 0 else np.full(3, np.nan)
    return FloorContacts(n_contacts=count, penetration_m=deepest, cop_world_m=cop, force_n=grf)


COP_PENALTY_MARGIN_M = 0.01
"""CoP margin below which the foot-aware penalty starts (the checks' ``COP_MARGIN_MIN_M`` plus 5 mm of reserve)."""
COP_PENALTY_WEIGHT = 1.0e3
"""Penalty per metre squared of margin shortfall per control step: 1 cm short for 0.1 s costs 1e3 * 1e-4 * 10 = 1,
comparable with the paper's per-case costs of order 1, so the optimizer trades it against them."""


def sensor_cop_x_m(bm: BalanceModel, result: SimResult) -> np.ndarray:
    """(n_cases, n_steps + 1) CoP along the sole from the recorded ``foot_floor`` sensor alone (NaN off the floor).

    Approximate: the sensor's ``pos`` weights the contact points by the full force norm, millimetres off the CoP
    when the corners carry unequal friction (up to 18 mm measured on two_link under random torques); the sensor's
    torque about that point would correct it (x_cop = pos_x - torque_y / F_z, within 0.8 mm), but the simulator
    does not record it. Prefer ``balance_cop_x_m`` or ``contact_trace``.
    """
    if result.foot_pose is None or result.cop is None or result.contact_found is None:
        raise MjBalanceError("contact read-outs need a result simulated with SimConfig(record=True)")
    pose = result.foot_pose
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx = result.cop[..., 0] - pose[..., 0]
    dz = result.cop[..., 2] - (bm.foot.ankle_height_m + pose[..., 1])
    return np.where(result.contact_found >= CONTACT_FOUND_MIN, dx * c + dz * s, np.nan)


def balance_cop_x_m(bm: BalanceModel, result: SimResult) -> np.ndarray:
    """(n_cases, n_steps + 1) CoP along the sole from the foot's moment balance about the ankle (NaN off the floor).

    For the light foot (its own inertia neglected) the ground's moment about the ankle balances the ankle torque and
    the foot's weight: x_cop = (tau + m_foot g x_foot - F_x h_ankle) / F_z, with F = the recorded ground force on the
    sole and tau the torque held over the period before the sample. Independent of the contact list; agrees with the
    replayed CoP to about 0.3 mm (tested), without a replay.
    """
    if result.ground_force_n is None or result.tau is None or result.contact_found is None:
        raise MjBalanceError("contact read-outs need a result simulated with SimConfig(record=True)")
    fx, fz = result.ground_force_n[..., 0], result.ground_force_n[..., 2]
    tau = np.concatenate([result.tau[:, :1, 0], result.tau[:, :, 0]], axis=1)
    x_foot = (bm.foot.toe_m - bm.foot.heel_m) / 2
    g = -float(bm.model.opt.gravity[2])
    with np.errstate(invalid="ignore", divide="ignore"):
        cop = (tau + bm.foot.mass_kg * g * x_foot - fx * bm.foot.ankle_height_m) / fz
    return np.where((result.contact_found >= CONTACT_FOUND_MIN) & (fz > 0), cop, np.nan)


def cop_penalty(bm: BalanceModel, result: SimResult) -> np.ndarray:
    """Per-case penalty on the CoP coming near or leaving the sole (the foot-aware optimizer's ``extra_penalty``).

    Sum over the samples up to the end or the failure of ``COP_PENALTY_WEIGHT * max(0, COP_PENALTY_MARGIN_M -
    margin)^2``, a sample without contact (the foot in the air) counting as margin ``-heel_m`` (fully off).
    Uses the foot's moment balance (``balance_cop_x_m``), so it needs ``record=True`` but no replay; zeros for a
    pinned model.
    """
    if bm.foot_variant == "pinned":
        return np.zeros(result.n_cases)
    cop_x = balance_cop_x_m(bm, result)
    margin = np.minimum(bm.foot.toe_m - cop_x, cop_x + bm.foot.heel_m)
    margin = np.where(np.isnan(margin), -bm.foot.heel_m, margin)
    short = np.clip(COP_PENALTY_MARGIN_M - margin, 0.0, None)
    return COP_PENALTY_WEIGHT * np.sum(np.where(_valid_mask(result), short**2, 0.0), axis=1)
