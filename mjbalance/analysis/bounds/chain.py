"""The planar chain of a compiled humanoid as CasADi expressions, for trajectory optimization with exact derivatives.

Every number comes from the compiled ``MjModel`` (``body_pos``, ``body_ipos``, ``body_mass``, the y inertia of
``body_inertia`` turned by ``body_iquat``, ``site_pos``, joint ranges, actuator ``ctrlrange``), so the chain is the
same body MuJoCo simulates. All hinges turn about -y: a point (x, z) of a link at absolute angle Q (the sum of the
joint angles below it and its own) lies at (x cos Q - z sin Q, x sin Q + z cos Q) from its joint.

Dynamics: M(q) qdd + h(q, qd) = tau + J_c^T F + J_w^T tau_y, where the push is what ``core.sim`` applies through
``xfrc_applied``: a world-x force F at the CoM of the push body and a moment tau_y = r_z F about +y, with r the
site's offset from that CoM. The simulator sets ``xfrc_applied`` once per control period from MuJoCo's positions
of the last substep's start (``mj_step`` leaves ``xpos``/``xipos`` at the state before its integration), so r is
evaluated at the "stale" posture q_stale: the state at the start of substep 5 of the period before (the initial
state for the first period). The step is MuJoCo's ``implicitfast`` for zero damping and plain motors, which is
semi-implicit Euler: qd += h qdd; q += h qd, five 2 ms substeps per 0.01 s period with the torque held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, TypeAlias, overload

import casadi as ca
import mujoco
import numpy as np

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.errors import MjBalanceError

_AXIS = np.array([0.0, -1.0, 0.0])

Scalar: TypeAlias = ca.SX | float
"""A chain quantity that is a plain number until a symbol enters it (e.g. a running sum from 0.0)."""
Number: TypeAlias = ca.DM | np.ndarray | float
"""A numeric argument of the chain's functions (their result is then a DM)."""
Value: TypeAlias = ca.SX | Number
"""What the chain's functions take: CasADi symbols or numbers (a symbol makes the result SX)."""


def _rot(q_abs: Scalar, x: float, z: float) -> tuple[Scalar, Scalar]:
    """A body-frame point (x, z) of a link at absolute angle q_abs, in world axes (m)."""
    c, s = ca.cos(q_abs), ca.sin(q_abs)
    return x * c - z * s, x * s + z * c


def _inertia_yy(inertia: np.ndarray, iquat: np.ndarray) -> float:
    """The y-y entry of a body's inertia (kg m^2) in its body frame, from its principal inertia and frame."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, iquat)
    r = mat.reshape(3, 3)
    return float((r @ np.diag(inertia) @ r.T)[1, 1])


def check_model(bm: BalanceModel) -> None:
    """Raise ``MjBalanceError`` unless the model is what the chain's step reproduces exactly: ``implicitfast``,
    no damping, armature, friction loss, stiffness or joint limits, plain unit-gear motors without force limits."""
    m = bm.model
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        name = mujoco.mjtIntegrator(m.opt.integrator).name
        raise MjBalanceError(f"the chain's step reproduces only integrator implicitfast; {bm.name} uses {name}")
    for field in ("dof_damping", "dof_armature", "dof_frictionloss", "jnt_stiffness"):
        if np.any(getattr(m, field) != 0):
            raise MjBalanceError(f"the chain assumes zero {field.split('_')[1]}; {bm.name} has {getattr(m, field)}")
    if np.any(m.jnt_limited[[m.joint(j).id for j in bm.joint_names]]):
        raise MjBalanceError(f"the chain assumes unenforced joint ranges (limited=false); {bm.name} limits a joint")
    if np.any(m.body_gravcomp != 0) or m.opt.density != 0 or m.opt.viscosity != 0 or np.any(m.opt.wind != 0):
        raise MjBalanceError(f"the chain has no gravity compensation or fluid forces; {bm.name} has some")
    for a in bm.actuator_ids:
        plain = (
            m.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
            and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
            and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            and m.actuator_gainprm[a, 0] == 1.0
            and m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
            and m.actuator_gear[a, 0] == 1.0
            and not m.actuator_forcelimited[a]
        )
        if not plain:
            raise MjBalanceError(f"actuator {m.actuator(a).name} of {bm.name} is not a plain unit-gear joint motor")
    lo, hi = m.actuator_ctrlrange[bm.actuator_ids].T
    if not np.allclose(lo, -hi):
        raise MjBalanceError(f"the chain assumes symmetric torque limits; {bm.name} has {m.actuator_ctrlrange}")
    substeps = C.CONTROL_PERIOD_S / m.opt.timestep
    if abs(substeps - round(substeps)) > 1e-9:
        raise MjBalanceError(f"the time step {m.opt.timestep} s of {bm.name} does not divide the control period")


@dataclass(frozen=True, eq=False)
class PlanarChain:
    """The sagittal chain above the ankle, from a compiled model (pinned or contact foot: the foot is the base).

    Attributes:
        bm: the model it was built from.
        n: number of joints.
        mass_kg, inertia_yy: per link (base to tip).
        link_pos, link_ipos: (n, 2) joint position in the parent link's frame and CoM in the link's own frame, (x, z) m.
        gravity_m_s2: g > 0 (from the model).
        timestep_s, substeps: physics step and substeps per control period.
        torque_limit_nm, joint_range_rad: (n,) and (n, 2).
        foot_mass_kg, foot_com: the base (foot) mass and its CoM relative to the ankle (x, z), for the ground wrench.
    """

    bm: BalanceModel
    n: int
    mass_kg: np.ndarray
    inertia_yy: np.ndarray
    link_pos: np.ndarray
    link_ipos: np.ndarray
    gravity_m_s2: float
    timestep_s: float
    substeps: int
    torque_limit_nm: np.ndarray
    joint_range_rad: np.ndarray
    foot_mass_kg: float
    foot_com: np.ndarray
    link_body_ids: tuple[int, ...]

    # --- symbolic kinematics --------------------------------------------------------------------------------------
    def _frames(self, q: ca.SX) -> tuple[list[tuple[Scalar, Scalar]], list[tuple[Scalar, Scalar]], list[Scalar]]:
        """Joint origins, CoMs (x, z) and absolute angles of every link at q, relative to the ankle."""
        origins: list[tuple[Scalar, Scalar]] = []
        coms: list[tuple[Scalar, Scalar]] = []
        angles: list[Scalar] = []
        ox: Scalar = 0.0
        oz: Scalar = 0.0
        qa: Scalar = 0.0
        for i in range(self.n):
            if i > 0:
                dx, dz = _rot(qa, *self.link_pos[i])
                ox, oz = ox + dx, oz + dz
            qa = qa + q[i]
            cx, cz = _rot(qa, *self.link_ipos[i])
            origins.append((ox, oz))
            coms.append((ox + cx, oz + cz))
            angles.append(qa)
        return origins, coms, angles

    def site_link(self, site: str) -> tuple[int, np.ndarray]:
        """The link index carrying a push site and the site's offset from that link's CoM (x, z), body frame (m)."""
        m = self.bm.model
        if site not in self.bm.site_names:
            raise MjBalanceError(f"unknown site {site!r} for {self.bm.name}; valid: {', '.join(self.bm.site_names)}")
        sid = m.site(site).id
        body = int(m.site_bodyid[sid])
        if body not in self.link_body_ids:
            raise MjBalanceError(f"site {site!r} of {self.bm.name} is not on a link above the ankle")
        i = self.link_body_ids.index(body)
        return i, m.site_pos[sid][[0, 2]] - self.link_ipos[i]

    @cached_property
    def _sym(self) -> dict[str, Any]:
        """Symbols and the mass matrix, bias and Jacobians (SX; "jc", "jw", "coms", "angles" are per-link lists).

        M and h are built in absolute link angles th = T q (T: lower-triangular ones), where a planar chain's mass
        matrix is M_jk = alpha_jk cos(th_k - th_j) + beta_jk sin(th_k - th_j) (+ I_j on the diagonal) with constant
        alpha, beta from the link geometry, and gravity's potential is sum_j g (A_jx sin th_j + A_jz cos th_j):
        a few operations per entry, so the NLP's exact derivatives stay cheap. Then M = T' M_abs T, h = T' h_abs.
        """
        n = self.n
        q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
        _, coms, angles = self._frames(q)
        g = self.gravity_m_s2
        jc, jw = [], []
        for i in range(n):
            jc.append(ca.jacobian(ca.vertcat(*coms[i]), q))
            jw.append(ca.jacobian(angles[i], q))  # rotation rate about -y; about +y it is -w
        # a[i][j]: the vector (body frame of link j) that link j adds to the CoM of link i
        a = np.zeros((n, n, 2))
        for i in range(n):
            for j in range(i):
                a[i, j] = self.link_pos[j + 1]
            a[i, i] = self.link_ipos[i]
        m = self.mass_kg
        alpha = np.einsum("i,ijx,ikx->jk", m, a, a)
        beta = np.einsum("i,ij,ik->jk", m, a[:, :, 1], a[:, :, 0]) - np.einsum("i,ij,ik->jk", m, a[:, :, 0], a[:, :, 1])
        big_a = np.einsum("i,ijx->jx", m, a)
        th, om = ca.SX.sym("th", n), ca.SX.sym("om", n)
        m_abs = ca.SX.zeros(n, n)
        for j in range(n):
            for k in range(n):
                d = th[k] - th[j]
                m_abs[j, k] = alpha[j, k] * ca.cos(d) + beta[j, k] * ca.sin(d) + (self.inertia_yy[j] if j == k else 0.0)
        pot = sum(g * (big_a[j, 0] * ca.sin(th[j]) + big_a[j, 1] * ca.cos(th[j])) for j in range(n))
        kin = 0.5 * om.T @ m_abs @ om
        h_abs = ca.jacobian(m_abs @ om, th) @ om - ca.gradient(kin, th) + ca.gradient(pot, th)
        t = np.tril(np.ones((n, n)))
        absolute = ca.Function("abs", [th, om], [m_abs, h_abs])
        m_th, h_th = absolute(t @ q, t @ qd)
        mass = t.T @ m_th @ t
        bias = t.T @ h_th
        return {"q": q, "qd": qd, "M": mass, "h": bias, "jc": jc, "jw": jw, "coms": coms, "angles": angles}

    def push_generalized(self, q: Value, site: str, force: Value, q_stale: Value) -> ca.SX | ca.DM:
        """Generalized force (n,) of a world-x force ``force`` (N) at ``site`` as ``core.sim`` applies it: at the push
        body's CoM, plus the moment r_z F about +y with r (site minus CoM) taken at the posture ``q_stale``."""
        return self._push_function(site)(q, force, q_stale)

    def _push_function(self, site: str) -> ca.Function:
        key = "push:" + site
        if key not in self._cache:
            i, (px, pz) = self.site_link(site)
            s = self._sym
            q, force, q_stale = s["q"], ca.SX.sym("f"), ca.SX.sym("qs", self.n)
            _, _, stale_angles = self._frames(q_stale)
            _, r_z = _rot(stale_angles[i], px, pz)
            qf = s["jc"][i][0, :].T * force - s["jw"][i].T * (r_z * force)
            self._cache[key] = ca.Function("push_qfrc", [q, force, q_stale], [qf])
        return self._cache[key]

    @cached_property
    def _cache(self) -> dict[str, ca.Function]:
        return {}

    @cached_property
    def bias_function(self) -> ca.Function:
        """(q, qd) -> h (N m): Coriolis, centrifugal and gravity terms of M qdd + h = tau."""
        s = self._sym
        return ca.Function("bias", [s["q"], s["qd"]], [s["h"]])

    @cached_property
    def qacc_function(self) -> ca.Function:
        """(q, qd, tau, qfrc_push) -> qdd (rad/s^2), with the push as a generalized force (``push_generalized``)."""
        s = self._sym
        tau, qf = ca.SX.sym("tau", self.n), ca.SX.sym("qf", self.n)
        qdd = ca.solve(s["M"], tau + qf - s["h"])
        return ca.Function("qacc", [s["q"], s["qd"], tau, qf], [qdd])

    def qacc(self, q: Value, qd: Value, tau: Value, site: str, force: Value, q_stale: Value) -> ca.SX | ca.DM:
        """qdd of the chain under torques and a push (as symbols or numbers)."""
        return self.qacc_function(q, qd, tau, self.push_generalized(q, site, force, q_stale))

    def period_function(self, site: str) -> ca.Function:
        """One control period, forward: (x, tau, force, q_stale) -> (x_next, q_sub, q_stale_next, qdd_sub).

        The torque and the push force are held; the push moment uses q_stale; q_sub (n, substeps) holds q after each
        substep (its last column is x_next's q); q_stale_next is q at the start of the last substep; qdd_sub
        (n, substeps) the acceleration of every substep.
        """
        n, hstep = self.n, self.timestep_s
        x, tau = ca.SX.sym("x", 2 * n), ca.SX.sym("tau", n)
        force, q_stale = ca.SX.sym("f"), ca.SX.sym("qs", n)
        q, qd = x[:n], x[n:]
        qs, qdds, stale_next = [], [], q
        for _ in range(self.substeps):
            qdd = self.qacc(q, qd, tau, site, force, q_stale)
            qdds.append(qdd)
            stale_next = q
            qd = qd + hstep * qdd
            q = q + hstep * qd
            qs.append(q)
        return ca.Function(
            "period",
            [x, tau, force, q_stale],
            [ca.vertcat(q, qd), ca.horzcat(*qs), stale_next, ca.horzcat(*qdds)],
            ["x", "tau", "f", "q_stale"],
            ["x_next", "q_sub", "q_stale_next", "qdd_sub"],
        )

    def period_residual_function(self, site: str, wrench: bool = False) -> ca.Function:
        """One control period in implicit form, for the NLP: the substep accelerations are inputs and the equations
        of motion residuals: (x, tau, qdd_sub, force, q_stale) -> (x_next, q_sub, q_stale_next, residual[, wrench]).

        residual (n, substeps) = M qdd + h - tau - push (N m) at each substep's start state; where it is zero the
        outputs equal ``period_function``'s. Inverse dynamics keeps every expression small (no symbolic solve), so
        the NLP's exact Hessian is cheap. With ``wrench`` also the ground wrench (3, substeps) of every substep.
        """
        n, hstep, k = self.n, self.timestep_s, self.substeps
        x, tau, acc = ca.SX.sym("x", 2 * n), ca.SX.sym("tau", n), ca.SX.sym("a", n, k)
        force, q_stale = ca.SX.sym("f"), ca.SX.sym("qs", n)
        s = self._sym
        eom = ca.Function("eom", [s["q"], s["qd"], ca.SX.sym("dummy", 0)], [s["M"], s["h"]])
        q, qd = x[:n], x[n:]
        qs, res, wrenches, stale_next = [], [], [], q
        for j in range(k):
            mass, bias = eom(q, qd, ca.SX.zeros(0))
            res.append(mass @ acc[:, j] + bias - tau - self.push_generalized(q, site, force, q_stale))
            if wrench:
                wrenches.append(self.ground_wrench(q, qd, acc[:, j], site, force, q_stale))
            stale_next = q
            qd = qd + hstep * acc[:, j]
            q = q + hstep * qd
            qs.append(q)
        outs = [ca.vertcat(q, qd), ca.horzcat(*qs), stale_next, ca.horzcat(*res)]
        names = ["x_next", "q_sub", "q_stale_next", "residual"]
        if wrench:
            outs.append(ca.horzcat(*wrenches))
            names.append("wrench_sub")
        return ca.Function("period_id", [x, tau, acc, force, q_stale], outs, ["x", "tau", "qdd", "f", "q_stale"], names)

    @overload
    def hold_torques(self, q: ca.SX, site: str, force: Value) -> ca.SX: ...
    @overload
    def hold_torques(self, q: Number, site: str, force: Number) -> ca.DM: ...
    def hold_torques(self, q: Value, site: str, force: Value) -> ca.SX | ca.DM:
        """Torques (N m) that hold posture q at rest under a constant push ``force`` at ``site`` (moment at q)."""
        return self.bias_function(q, np.zeros(self.n)) - self.push_generalized(q, site, force, q)

    @overload
    def ground_wrench(self, q: ca.SX, qd: Value, qdd: Value, site: str, force: Value, q_stale: Value) -> ca.SX: ...
    @overload
    def ground_wrench(self, q: Number, qd: Number, qdd: Number, site: str, force: Number, q_stale: Number) -> ca.DM: ...
    def ground_wrench(self, q: Value, qd: Value, qdd: Value, site: str, force: Value, q_stale: Value) -> ca.SX | ca.DM:
        """The ground's wrench on the base (foot held still): (F_x, F_z, M_y about the ankle) in N and N m.

        Newton-Euler of the whole body: F_ground = sum m_i a_i - M g - F_push and M_ground = dL_ankle/dt minus the
        moments of gravity and push about the ankle (M_y = r_z F_x - r_x F_z, y as in MuJoCo's world).
        """
        return self._wrench_function(site)(q, qd, qdd, force, q_stale)

    def _wrench_function(self, site: str) -> ca.Function:
        key = "wrench:" + site
        if key in self._cache:
            return self._cache[key]
        s = self._sym
        q, qd = s["q"], s["qd"]
        qdd, force, q_stale = ca.SX.sym("qdd", self.n), ca.SX.sym("f"), ca.SX.sym("qs", self.n)
        coms = s["coms"]
        g = self.gravity_m_s2
        i_push, (px, pz) = self.site_link(site)
        _, _, stale_angles = self._frames(q_stale)
        _, r_z = _rot(stale_angles[i_push], px, pz)
        fx: Scalar = 0.0
        fz: Scalar = 0.0
        my: Scalar = 0.0
        for i in range(self.n):
            j = s["jc"][i]
            a = j @ qdd + ca.jacobian(j @ qd, q) @ qd
            mi = self.mass_kg[i]
            fx += mi * a[0]
            fz += mi * a[1] + mi * g
            # rate of angular momentum about the ankle (+y): r_z (m a_x) - r_x (m a_z) + I w_dot, w about +y = -qa_dot
            my += coms[i][1] * mi * a[0] - coms[i][0] * mi * a[1] - self.inertia_yy[i] * ca.sum1(qdd[: i + 1])
            my -= coms[i][0] * mi * g  # gravity's moment about the ankle: r_z * 0 - r_x * (-m g)
        fz += self.foot_mass_kg * g
        my -= self.foot_com[0] * self.foot_mass_kg * g
        fx -= force
        my -= coms[i_push][1] * force + r_z * force  # the push's moment (force at the CoM + pure moment)
        fn = ca.Function("ground_wrench", [q, qd, qdd, force, q_stale], [ca.vertcat(fx, fz, my)])
        self._cache[key] = fn
        return fn


def build_chain(bm: BalanceModel) -> PlanarChain:
    """The planar chain of ``bm`` (pinned or contact foot); raises ``MjBalanceError`` for a model it cannot
    reproduce exactly (``check_model``) or one that is not a serial chain of -y hinges from the foot."""
    check_model(bm)
    m = bm.model
    bodies: list[int] = []
    for name in bm.joint_names:
        jid = m.joint(name).id
        if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE or not np.allclose(m.jnt_axis[jid], _AXIS):
            raise MjBalanceError(f"joint {name} of {bm.name} is not a hinge about 0 -1 0")
        if np.any(m.jnt_pos[jid] != 0):
            raise MjBalanceError(f"joint {name} of {bm.name} is not at its body's origin")
        body = int(m.jnt_bodyid[jid])
        if bodies and m.body_parentid[body] != bodies[-1]:
            raise MjBalanceError(f"joint {name} of {bm.name} does not continue a serial chain")
        if not np.allclose(m.body_quat[body], [1, 0, 0, 0]):
            raise MjBalanceError(f"body {m.body(body).name} of {bm.name} is rotated in its parent; not supported")
        if np.any(np.abs(m.body_pos[body][1]) > 0) or np.any(np.abs(m.body_ipos[body][1]) > 1e-12):
            raise MjBalanceError(f"body {m.body(body).name} of {bm.name} is off the sagittal plane")
        bodies.append(body)
    # every body with mass must be a link or the base (the foot)
    foot = int(m.body_parentid[bodies[0]])
    others = [b for b in range(1, m.nbody) if b not in bodies and b != foot and m.body_mass[b] > 0]
    if others:
        raise MjBalanceError(f"{bm.name} has massive bodies outside the chain: {[m.body(b).name for b in others]}")
    ankle = m.body_pos[bodies[0]][[0, 2]]
    substeps = round(C.CONTROL_PERIOD_S / m.opt.timestep)
    g = -float(m.opt.gravity[2])
    if not (math.isfinite(g) and g > 0) or np.any(m.opt.gravity[:2] != 0):
        raise MjBalanceError(f"the chain needs gravity along -z; {bm.name} has {m.opt.gravity}")
    return PlanarChain(
        bm=bm,
        n=len(bodies),
        mass_kg=np.array([m.body_mass[b] for b in bodies]),
        inertia_yy=np.array([_inertia_yy(m.body_inertia[b], m.body_iquat[b]) for b in bodies]),
        link_pos=np.array([m.body_pos[b][[0, 2]] for b in bodies]),
        link_ipos=np.array([m.body_ipos[b][[0, 2]] for b in bodies]),
        gravity_m_s2=g,
        timestep_s=float(m.opt.timestep),
        substeps=substeps,
        torque_limit_nm=bm.torque_limit_nm.copy(),
        joint_range_rad=bm.joint_range_rad.copy(),
        foot_mass_kg=float(m.body_mass[foot]),
        foot_com=m.body_ipos[foot][[0, 2]] - ankle,
        link_body_ids=tuple(bodies),
    )
