"""Loading the MJCF humanoids: foot geometry, the pinned variant, and named indices.

Every variant is built from the one XML file per model with ``mujoco.MjSpec``: the foot's sole is resized there,
and the pinned variant deletes the three planar root joints so that the foot is welded to the world (the paper's
idealization), without a copied file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.errors import MjBalanceError


@dataclass(frozen=True)
class FootGeometry:
    """The sole's extent along x, measured from the point under the ankle.

    Attributes:
        toe_m: how far the sole reaches ahead of the ankle (+x), metres.
        heel_m: how far the sole reaches behind the ankle (-x), metres.
        ankle_height_m: the ankle's height above the floor, metres.
        mass_kg: the foot's mass.
        friction: sliding friction coefficient of the sole on the floor.
    """

    toe_m: float = 0.12
    heel_m: float = 0.12
    ankle_height_m: float = 0.08
    mass_kg: float = 1.0
    friction: float = 1.0

    @property
    def length_m(self) -> float:
        """Sole length, heel to toe."""
        return self.toe_m + self.heel_m

    def validate(self) -> None:
        """Raise ``MjBalanceError`` for a foot that cannot be built."""
        for field in ("toe_m", "heel_m", "ankle_height_m", "mass_kg", "friction"):
            value = getattr(self, field)
            if not math.isfinite(value) or value <= 0:
                raise MjBalanceError(
                    f"foot {field} must be a finite positive number, got {value!r}"
                    + (
                        " (the ankle must lie above the sole: heel > 0 and toe > 0)"
                        if field in ("toe_m", "heel_m")
                        else ""
                    )
                )


FOOT_PRESETS: dict[str, FootGeometry] = {
    # The default: 0.24 m sole with the ankle above its middle (the paper puts the CoP at the foot centre).
    "default": FootGeometry(),
    # A human-proportioned foot: heel about 0.05 m behind the ankle, toe about 0.20 m ahead.
    "human": FootGeometry(toe_m=0.20, heel_m=0.05),
}


def foot_geometry(
    preset: str = "default", foot_length: float | None = None, heel_length: float | None = None
) -> FootGeometry:
    """A foot from a preset, optionally with another sole length and/or heel (ankle-to-heel) length.

    With only ``foot_length`` the ankle stays above the sole's middle; with ``heel_length`` the toe keeps the
    preset's reach unless ``foot_length`` is given too.
    """
    if preset not in FOOT_PRESETS:
        raise MjBalanceError(f"unknown foot preset {preset!r}; valid: {', '.join(FOOT_PRESETS)}")
    foot = FOOT_PRESETS[preset]
    for name, value in (("foot_length", foot_length), ("heel_length", heel_length)):
        if value is not None and (not math.isfinite(value) or value <= 0):
            raise MjBalanceError(f"{name} must be a finite positive number of metres, got {value!r}")
    if foot_length is not None and heel_length is None:
        foot = dataclasses.replace(foot, toe_m=foot_length / 2, heel_m=foot_length / 2)
    elif heel_length is not None:
        length = foot.length_m if foot_length is None else foot_length
        toe = foot.toe_m if foot_length is None else length - heel_length
        if toe <= 0:
            raise MjBalanceError(
                f"a {length} m foot cannot put the ankle {heel_length} m ahead of the heel: "
                "the heel length must be shorter than the foot"
            )
        foot = dataclasses.replace(foot, toe_m=toe, heel_m=heel_length)
    foot.validate()
    return foot


def _check_name(kind: str, name: str, valid: tuple[str, ...] | list[str]) -> None:
    if name not in valid:
        raise MjBalanceError(f"unknown {kind} {name!r}; valid: {', '.join(valid)}")


_FINGERPRINT_OPTIONS = (
    "timestep", "gravity", "integrator", "cone", "jacobian", "solver", "iterations", "tolerance", "ls_iterations",
    "ls_tolerance", "noslip_iterations", "noslip_tolerance", "impratio", "density", "viscosity", "wind", "o_margin",
    "o_solref", "o_solimp", "o_friction", "disableflags", "enableflags", "disableactuator",
)  # fmt: skip
"""The ``mjOption`` fields in the fingerprint: the step, the integrator and the constraint solver."""


def model_fingerprint(m: mujoco.MjModel, foot_variant: str) -> str:
    """A short hash of everything in ``m`` that shapes its dynamics: masses, inertias and geometry, joints and their
    ranges, damping, armature and friction loss, contact parameters, actuators (gear, gain, bias, ranges), the
    keyframes, and the physics options (``_FINGERPRINT_OPTIONS``); rounded to 12 digits."""
    h = hashlib.sha256()
    for arr in (
        m.body_mass, m.body_ipos, m.body_inertia, m.body_pos, m.jnt_type, m.jnt_range, m.jnt_axis,
        m.geom_size, m.geom_pos, m.geom_friction, m.actuator_ctrlrange, m.site_pos,
        np.array([m.opt.timestep, m.opt.gravity[2], m.nq, m.nv, m.nu]),
        m.body_quat, m.body_parentid, m.jnt_pos, m.jnt_stiffness, m.qpos0, m.dof_damping, m.dof_armature,
        m.dof_frictionloss, m.geom_type, m.geom_quat, m.geom_condim, m.geom_solref, m.geom_solimp, m.geom_margin,
        m.actuator_trntype, m.actuator_trnid, m.actuator_gear, m.actuator_dyntype, m.actuator_gaintype,
        m.actuator_biastype, m.actuator_gainprm, m.actuator_biasprm, m.actuator_forcerange, m.key_qpos, m.key_qvel,
        *(np.atleast_1d(getattr(m.opt, name)) for name in _FINGERPRINT_OPTIONS),
    ):  # fmt: skip
        h.update(np.ascontiguousarray(arr, dtype=np.float64).round(12).tobytes())
    h.update(foot_variant.encode())
    return h.hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class BalanceModel:
    """A compiled humanoid with the names and indices the rest of mjbalance needs.

    Attributes:
        name: one of ``constants.MODEL_NAMES``.
        foot_variant: ``contact`` (the foot stands on the floor) or ``pinned`` (welded to the world).
        foot: the sole's geometry (the pinned variant keeps it for drawing only).
        model: the compiled ``MjModel``; treat it as read-only.
        joint_names: the actuated sagittal joints, base to tip (ankle, knee, hip, shoulder).
    """

    name: str
    foot_variant: str
    foot: FootGeometry
    model: mujoco.MjModel
    joint_names: tuple[str, ...]

    # --- sizes and indices -------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        """Number of actuated joints n; the state x = (q, qdot) has 2n entries."""
        return len(self.joint_names)

    @cached_property
    def qpos_adr(self) -> np.ndarray:
        """qpos address of each actuated joint."""
        return np.array([self.model.joint(j).qposadr[0] for j in self.joint_names])

    @cached_property
    def dof_adr(self) -> np.ndarray:
        """qvel address of each actuated joint."""
        return np.array([self.model.joint(j).dofadr[0] for j in self.joint_names])

    @cached_property
    def actuator_ids(self) -> np.ndarray:
        """Actuator id of each joint (actuators are named after their joints)."""
        return np.array([self.model.actuator(j).id for j in self.joint_names])

    @cached_property
    def joint_range_rad(self) -> np.ndarray:
        """(n, 2) state constraints from the paper; MuJoCo does not enforce them (``limited="false"``)."""
        return np.array([self.model.joint(j).range for j in self.joint_names])

    @cached_property
    def torque_limit_nm(self) -> np.ndarray:
        """(n,) symmetric torque bound of each joint, from the actuators' ``ctrlrange``."""
        return np.array([self.model.actuator(j).ctrlrange[1] for j in self.joint_names])

    @cached_property
    def root_qpos_adr(self) -> np.ndarray | None:
        """qpos addresses of (root_x, root_z, root_pitch) for the contact foot, None when pinned."""
        if self.foot_variant != "contact":
            return None
        return np.array([self.model.joint(j).qposadr[0] for j in C.ROOT_JOINTS])

    @cached_property
    def root_dof_adr(self) -> np.ndarray | None:
        """qvel addresses of (root_x, root_z, root_pitch) for the contact foot, None when pinned."""
        if self.foot_variant != "contact":
            return None
        return np.array([self.model.joint(j).dofadr[0] for j in C.ROOT_JOINTS])

    @cached_property
    def site_names(self) -> tuple[str, ...]:
        """Push points of this model (head, chest, hip, and knee where the model has one)."""
        names = [self.model.site(i).name for i in range(self.model.nsite)]
        return tuple(n for n in ("head", "chest", "hip", "knee") if n in names)

    def site_id(self, site: str) -> int:
        """Id of a push site; raises with the valid names for an unknown one."""
        _check_name(f"site for {self.name}", site, self.site_names)
        return int(self.model.site(site).id)

    def site_body_id(self, site: str) -> int:
        """Id of the body that carries a push site."""
        return int(self.model.site_bodyid[self.site_id(site)])

    def push_point(self, location: str) -> tuple[int, np.ndarray]:
        """The body and body-frame point of a push location: a site name, or ``BODY+HEIGHT``.

        ``BODY+HEIGHT`` is the point HEIGHT metres up the body's own z axis from its joint (its frame origin).
        """
        if "+" in location:
            body, _, height = location.partition("+")
            bodies = [self.model.body(i).name for i in range(self.model.nbody)]
            movable = [b for b in bodies if b and b not in ("world", C.FOOT_BODY)]
            _check_name(f"body for {self.name}", body, movable)
            try:
                z = float(height)
            except ValueError:
                raise MjBalanceError(f"push height {height!r} in {location!r} is not a number of metres") from None
            if not math.isfinite(z):
                raise MjBalanceError(f"push height in {location!r} must be finite")
            return int(self.model.body(body).id), np.array([0.0, 0.0, z])
        sid = self.site_id(location)
        return int(self.model.site_bodyid[sid]), self.model.site_pos[sid].copy()

    @cached_property
    def sole_geom_id(self) -> int:
        return int(self.model.geom(C.SOLE_GEOM).id)

    @cached_property
    def foot_body_id(self) -> int:
        return int(self.model.body(C.FOOT_BODY).id)

    @cached_property
    def upper_body_id(self) -> int:
        """The first body above the ankle (the root of everything the ankle carries)."""
        return int(self.model.jnt_bodyid[self.model.joint(self.joint_names[0]).id])

    def sensor_slice(self, sensor: str) -> slice:
        """The ``sensordata`` slice of a named sensor."""
        s = self.model.sensor(sensor)
        return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

    # --- heights and masses -------------------------------------------------------------------------------------
    @cached_property
    def _stand_data(self) -> mujoco.MjData:
        data = mujoco.MjData(self.model)
        mujoco.mj_resetDataKeyframe(self.model, data, self.model.key(C.STAND_KEY).id)
        mujoco.mj_forward(self.model, data)
        return data

    @cached_property
    def ankle_pos(self) -> np.ndarray:
        """World position of the ankle joint in the stand pose."""
        return self._stand_data.xanchor[self.model.joint(self.joint_names[0]).id].copy()

    def site_height_m(self, site: str) -> float:
        """Height of a push site above the ankle in the stand pose (the lever arm h of a horizontal push)."""
        return float(self._stand_data.site_xpos[self.site_id(site)][2] - self.ankle_pos[2])

    @cached_property
    def body_mass_kg(self) -> float:
        """Mass above the ankle (what the paper calls the robot's weight); the foot is not included."""
        return float(self.model.body_subtreemass[self.upper_body_id])

    @cached_property
    def total_mass_kg(self) -> float:
        """Mass of everything that moves or stands on the floor, the foot included."""
        return float(self.model.body_subtreemass[self.foot_body_id])

    @cached_property
    def com_height_m(self) -> float:
        """Height above the ankle of the CoM of the body above the ankle, in the stand pose."""
        return float(self._stand_data.subtree_com[self.upper_body_id][2] - self.ankle_pos[2])

    def stand_qpos(self) -> np.ndarray:
        """Full qpos of the stand keyframe."""
        return self.model.key(C.STAND_KEY).qpos.copy()

    @cached_property
    def fingerprint(self) -> str:
        """A short hash of everything in the compiled model that shapes its dynamics (``model_fingerprint``).

        Tables store it, so gains optimized for another body, foot or physics option are refused.
        """
        return model_fingerprint(self.model, self.foot_variant)

    def describe(self) -> dict:
        """A JSON-ready summary (what ``mjbalance models`` prints)."""
        return {
            "name": self.name,
            "foot": self.foot_variant,
            "joints": list(self.joint_names),
            "joint_range_rad": self.joint_range_rad.tolist(),
            "torque_limit_nm": self.torque_limit_nm.tolist(),
            "sites": {s: round(self.site_height_m(s), 6) for s in self.site_names},
            "body_mass_kg": round(self.body_mass_kg, 6),
            "total_mass_kg": round(self.total_mass_kg, 6),
            "com_height_m": round(self.com_height_m, 6),
            "foot_toe_m": self.foot.toe_m,
            "foot_heel_m": self.foot.heel_m,
            "timestep_s": self.model.opt.timestep,
            "fingerprint": self.fingerprint,
        }


_ACTUATED = ("ankle", "knee", "hip", "shoulder")


def model_spec(name: str) -> mujoco.MjSpec:
    """The MjSpec of a model's XML file, as shipped."""
    _check_name("model", name, C.MODEL_NAMES)
    return mujoco.MjSpec.from_file(str(C.MJCF_DIR / f"{name}.xml"))


def build_spec(name: str, foot_variant: str = "contact", foot: FootGeometry | None = None) -> mujoco.MjSpec:
    """The spec of a model variant: the sole resized to ``foot``, and for ``pinned`` the root joints deleted."""
    _check_name("foot variant", foot_variant, (*C.FOOT_VARIANTS, "free"))
    foot = foot or FOOT_PRESETS["default"]
    foot.validate()
    spec = model_spec(name)
    sole = spec.geom(C.SOLE_GEOM)
    half_height = foot.ankle_height_m / 2
    sole.size = [foot.length_m / 2, sole.size[1], half_height]
    sole.pos = [(foot.toe_m - foot.heel_m) / 2, 0.0, -half_height]
    sole.friction = [foot.friction, sole.friction[1], sole.friction[2]]
    body = spec.body(C.FOOT_BODY)
    body.pos = [0.0, 0.0, foot.ankle_height_m]
    body.mass = foot.mass_kg
    body.ipos = sole.pos
    lx, lz = foot.length_m, foot.ankle_height_m
    ly = 2 * sole.size[1]
    m = foot.mass_kg
    body.inertia = [m * (ly**2 + lz**2) / 12, m * (lx**2 + lz**2) / 12, m * (lx**2 + ly**2) / 12]
    if foot_variant in ("pinned", "free"):
        for joint in C.ROOT_JOINTS:
            spec.delete(spec.joint(joint))
        key = spec.key(C.STAND_KEY)
        key.qpos = np.asarray(key.qpos)[len(C.ROOT_JOINTS) :]
    if foot_variant == "free":  # a physics check: free-floating, no gravity, nothing to touch
        body.add_freejoint(name="free")
        key.qpos = np.concatenate([body.pos, [1.0, 0.0, 0.0, 0.0], key.qpos])
        spec.option.gravity = [0.0, 0.0, 0.0]
        for g in spec.geoms:
            g.contype, g.conaffinity = 0, 0
    return spec


def add_push_actuator(spec: mujoco.MjSpec, bm: BalanceModel, location: str, name: str, ref_name: str) -> None:
    """Add a push to ``spec`` as an actuator: a world-x force (ctrl, N) at the push point of ``location`` that moves
    with its body (a site transmission ``name`` on a site ``name`` there, with the world site ``ref_name`` as its
    reference frame). MuJoCo's derivatives (``mjd_transitionFD``) then see the push's moment arm change with the
    posture, which a fixed ``xfrc_applied`` would not."""
    ref = spec.worldbody.add_site()
    ref.name = ref_name
    body_id, point = bm.push_point(location)
    target = spec.body(bm.model.body(body_id).name).add_site()
    target.name = name
    target.pos = point
    act = spec.add_actuator()
    act.name = name
    act.trntype = mujoco.mjtTrn.mjTRN_SITE
    act.target = name
    act.refsite = ref_name
    act.gear = [1, 0, 0, 0, 0, 0]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


SETTLE_TIME_S = 1.0
"""Time the upright robot stands on its foot at load to find the sole's resting penetration (soft contact)."""


def _settle_stand_key(model: mujoco.MjModel) -> None:
    """Write the resting height of the foot into the stand keyframe, so simulations start without a drop.

    Starting at zero penetration, the contact force takes a few milliseconds to build up, and in that time an ankle
    torque spins the light foot freely. Upright with zero torque is an equilibrium, so the settle moves only root_z.
    """
    key = model.key(C.STAND_KEY).id
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, key)
    for _ in range(round(SETTLE_TIME_S / model.opt.timestep)):
        mujoco.mj_step(model, data)
    z_adr = model.joint(C.ROOT_JOINTS[1]).qposadr[0]
    model.key_qpos[key, z_adr] = data.qpos[z_adr]


def load_model(
    name: str,
    foot: str = "contact",
    foot_length: float | None = None,
    heel_length: float | None = None,
    foot_preset: str = "default",
) -> BalanceModel:
    """Compile one of the four humanoids.

    Args:
        name: ``one_link``, ``two_link``, ``three_link`` or ``four_link``.
        foot: ``contact`` (a real foot on the floor), ``pinned`` (the paper's welded ankle), ``human``
            (shorthand for the contact foot with the ``human`` preset), or ``free`` (a physics check only:
            free-floating, without gravity or contacts, for momentum tests).
        foot_length: sole length in metres (ankle above its middle unless ``heel_length`` is given).
        heel_length: distance from the ankle back to the heel, metres.
        foot_preset: ``default`` (0.24 m sole, ankle centred) or ``human``.
    """
    _check_name("model", name, C.MODEL_NAMES)
    if foot == "human":
        foot, foot_preset = "contact", "human"
    _check_name("foot", foot, (*C.FOOT_VARIANTS, "human", "free"))
    geometry = foot_geometry(foot_preset, foot_length, heel_length)
    model = build_spec(name, foot, geometry).compile()
    if foot == "contact":
        _settle_stand_key(model)
    joints = tuple(j for j in _ACTUATED if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) >= 0)
    return BalanceModel(name=name, foot_variant=foot, foot=geometry, model=model, joint_names=joints)
