"""The pieces of ``synthesis.exact_nlp``: one closed-loop period, the rest and stability rows, and the Hessian of the
NLP's Lagrangian assembled from per-period blocks.

CasADi's own Hessian of the NLP colours the whole problem: the gains enter every period, so each of a few dozen
colours is a forward-over-reverse sweep through all periods. Each period's Lagrangian depends on that period's
variables alone (its state, accelerations and push posture, the gains and the size; the next state enters its
constraints linearly), so the Hessian is the sum of one dense block per period: ``lagrangian_hessian`` maps the
symbolic Hessian of one period over all of them and adds the blocks into the global pattern (one sparse product).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from mjbalance import constants as C
from mjbalance.core.models import BalanceModel
from mjbalance.synthesis.fit import smooth_clip

_CHAINS: dict[tuple[str, str, str], Any] = {}


def tril_count(m: int) -> int:
    return m * (m + 1) // 2


def tril_matrix(v: ca.SX, m: int) -> ca.SX:
    """A lower-triangular (m, m) matrix from its entries row by row."""
    r = ca.SX.zeros(m, m)
    i = 0
    for a in range(m):
        for b in range(a + 1):
            r[a, b] = v[i]
            i += 1
    return r


def chain_of(bm: BalanceModel) -> Any:
    """The planar chain of ``bm`` (``analysis.bounds.chain``: the one generated copy of its dynamics), cached."""
    from mjbalance.analysis.bounds.chain import build_chain

    key = (bm.name, bm.foot_variant, bm.fingerprint)
    if key not in _CHAINS:
        _CHAINS[key] = build_chain(bm)
    return _CHAINS[key]


def linearization(chain: Any, site: str) -> ca.Function:
    """(x, tau, force) -> (A, B) of one period with the push moment at the current posture (as at rest)."""
    n = chain.n
    x, tau, f = ca.SX.sym("x", 2 * n), ca.SX.sym("tau", n), ca.SX.sym("f")
    x_next = chain.period_function(site)(x, tau, f, x[:n])[0]
    return ca.Function("lin", [x, tau, f], [ca.jacobian(x_next, x), ca.jacobian(x_next, tau)])


def closed_period(chain: Any, site: str, scale: np.ndarray, sharpness: int) -> ca.Function:
    """One closed-loop period in implicit form: (x, z, x_d, qdd_sub, force, q_stale) -> (x_next, q_stale_next,
    residual / tau_max, stage cost), the torque -K (x - x_d) smoothly saturated and held over the substeps."""
    n, k = chain.n, chain.substeps
    x, z, xd = ca.SX.sym("x", 2 * n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("xd", 2 * n)
    acc, f, q_stale = ca.SX.sym("a", n, k), ca.SX.sym("f"), ca.SX.sym("qs", n)
    tau_max = ca.DM(chain.torque_limit_nm)
    e = x - xd
    tau = smooth_clip(-(ca.DM(scale) * z) @ e, tau_max, sharpness)
    x_next, _, stale_next, res = chain.period_residual_function(site)(x, tau, acc, f, q_stale)
    stage = C.CONTROL_PERIOD_S * (ca.sumsqr(e) + C.TORQUE_COST_WEIGHT * ca.sumsqr(tau))
    res = ca.DM(np.diag(1 / chain.torque_limit_nm)) @ res
    return ca.Function("closed_period", [x, z, xd, acc, f, q_stale], [x_next, stale_next, res, stage])


def rest_function(chain: Any, site: str, scale: np.ndarray, stable: bool, radius: float,
                  trace_max: float) -> ca.Function:  # fmt: skip
    """(q*, z, x_d, f_end, r) -> (equilibrium rows, Lyapunov rows, trace row): the gains hold the chain at rest at
    q*, and (``stable``) A_cl' R R' A_cl - radius^2 R R' + I = 0 there, trace(R R') / ``trace_max``."""
    n, m = chain.n, 2 * chain.n
    qs, z, xd, f_end = ca.SX.sym("qs", n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("xd", 2 * n), ca.SX.sym("f_end")
    rv = ca.SX.sym("r", tril_count(m) if stable else 0)
    K = ca.DM(scale) * z
    hold = chain.hold_torques(qs, site, f_end)
    outs = [(hold + K[:, :n] @ (qs - xd[:n])) / ca.DM(chain.torque_limit_nm)]
    if stable:
        a_lin, b_lin = linearization(chain, site)(ca.vertcat(qs, ca.DM.zeros(n)), hold, f_end)
        a_cl = a_lin - b_lin @ K
        R = tril_matrix(rv, m)
        P = R @ R.T
        lyap = a_cl.T @ P @ a_cl - radius**2 * P + ca.DM.eye(m)
        outs += [ca.vertcat(*[lyap[a, b] for a in range(m) for b in range(a, m)]), ca.sumsqr(rv) / trace_max]
    return ca.Function("rest", [qs, z, xd, f_end, rv], outs)


def _block_hessian(lagrangian: ca.SX, v: ca.SX, inputs: list[ca.SX]) -> tuple[ca.Function, np.ndarray, np.ndarray]:
    """The upper triangle of d2 lagrangian / dv2 as a function of ``inputs`` returning its nonzeros, and their
    (row, col) in v."""
    h = ca.triu(ca.hessian(lagrangian, v)[0])
    sp = h.sparsity()
    rows, cols = np.array(sp.row()), np.array(sp.get_col())
    vals = h.nz[:] if h.nnz() else ca.SX(0, 1)
    return ca.Function("block_hessian", inputs, [vals]), rows, cols


def lagrangian_hessian(chain: Any, site: str, scale: np.ndarray, sharpness: int, n_cases: int, n_periods: int,
                       index: dict[str, int], n_w: int, g_offsets: dict[str, int], rest: ca.Function,
                       stable: bool) -> ca.Function:  # fmt: skip
    """The NLP's ``hess_lag`` (x, p, lam_f, lam_g) -> the upper triangle of sigma d2(w_cost cost - w_size s) +
    lam_g' d2 g, from per-period blocks (module docstring). ``index``: where each variable group starts in w
    (``z``, ``X``, ``QS``, ``A``, ``qs``, ``s``, ``r``); ``g_offsets``: where each row group starts in g (``stale``,
    ``eom``, ``equilibrium``, ``stability``, ``lyapunov_trace``); p is (F, x_d, f_end, w_cost, w_size)."""
    n, N, k = chain.n, n_periods, chain.substeps
    M = n_cases * N
    nz_ = n * 2 * n
    # --- one period -----------------------------------------------------------------------------------------------
    x, z, s = ca.SX.sym("x", 2 * n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("s")
    acc, qst = ca.SX.sym("a", n, k), ca.SX.sym("qs", n)
    xd, f, sig = ca.SX.sym("xd", 2 * n), ca.SX.sym("f"), ca.SX.sym("sigma")
    l_dyn, l_stale, l_eom = ca.SX.sym("l_dyn", 2 * n), ca.SX.sym("l_stale", n), ca.SX.sym("l_eom", n * k)
    x_next, stale_next, res, stage = closed_period(chain, site, scale, sharpness)(x, z, xd, acc, s * f, qst)
    lag = sig * stage - ca.dot(l_dyn, x_next) - ca.dot(l_stale, stale_next) + ca.dot(l_eom, ca.vec(res))
    v = ca.vertcat(x, ca.vec(z), s, ca.vec(acc), qst)
    block, b_rows, b_cols = _block_hessian(lag, v, [v, xd, f, sig, l_dyn, l_stale, l_eom])
    # global index of every local variable of every period: (nv, M)
    per = np.arange(M)
    node = (per // N) * (N + 1) + per % N
    g_index = np.concatenate([
        index["X"] + node[None, :] * 2 * n + np.arange(2 * n)[:, None],
        np.repeat(index["z"] + np.arange(nz_)[:, None], M, axis=1),
        np.full((1, M), index["s"]),
        index["A"] + per[None, :] * n * k + np.arange(n * k)[:, None],
        index["QS"] + per[None, :] * n + np.arange(n)[:, None],
    ])  # fmt: skip
    # --- the rest rows ----------------------------------------------------------------------------------------------
    m = 2 * n
    qs, rv = ca.SX.sym("q_star", n), ca.SX.sym("r", tril_count(m) if stable else 0)
    fe = ca.SX.sym("f_end")
    l_eq = ca.SX.sym("l_eq", n)
    outs = rest.call([qs, z, xd, s * fe, rv])
    rest_lag = ca.dot(l_eq, outs[0])
    rest_in = [ca.vertcat(qs, ca.vec(z), s, rv), xd, fe, l_eq]
    if stable:
        l_st, l_tr = ca.SX.sym("l_st", outs[1].shape[0]), ca.SX.sym("l_tr")
        rest_lag += ca.dot(l_st, outs[1]) + l_tr * outs[2]
        rest_in += [l_st, l_tr]
    r_block, r_rows, r_cols = _block_hessian(rest_lag, rest_in[0], rest_in)
    r_index = np.concatenate([index["qs"] + np.arange(n), index["z"] + np.arange(nz_), [index["s"]],
                              index["r"] + np.arange(rv.shape[0])])  # fmt: skip
    # --- the pattern and the assembly --------------------------------------------------------------------------------
    ga, gb = g_index[b_rows, :], g_index[b_cols, :]  # (block nnz, M)
    rows = np.concatenate([np.minimum(ga, gb).ravel("F"), np.minimum(r_index[r_rows], r_index[r_cols])])
    cols = np.concatenate([np.maximum(ga, gb).ravel("F"), np.maximum(r_index[r_rows], r_index[r_cols])])
    sp, mapping = ca.Sparsity.triplet(n_w, n_w, rows.tolist(), cols.tolist(), True)
    n_src = len(rows)
    assemble = ca.DM(ca.Sparsity.triplet(sp.nnz(), n_src, list(mapping), list(range(n_src))), 1.0)
    # --- the function ------------------------------------------------------------------------------------------------
    w = ca.MX.sym("x", n_w)
    n_f = M
    p = ca.MX.sym("p", n_f + 2 * n + 3)
    lam_f = ca.MX.sym("lam_f")
    n_g = int(g_offsets["total"])
    lam_g = ca.MX.sym("lam_g", n_g)
    F, xd_p, fe_p, w_cost = p[:n_f], p[n_f : n_f + 2 * n], p[n_f + 2 * n], p[n_f + 2 * n + 1]
    V = ca.reshape(w[g_index.ravel("F").tolist()], g_index.shape[0], M)
    L_dyn = ca.reshape(lam_g[: 2 * n * M], 2 * n, M)
    so = g_offsets["stale"]
    cases = [ca.horzcat(ca.reshape(lam_g[so + c * (N - 1) * n : so + (c + 1) * (N - 1) * n], n, N - 1),
                        ca.MX.zeros(n, 1)) for c in range(n_cases)]  # fmt: skip
    L_stale = ca.horzcat(*cases)
    eo = g_offsets["eom"]
    L_eom = ca.reshape(lam_g[eo : eo + n * k * M], n * k, M)
    blocks = block.map(M)(V, xd_p, F.T, lam_f * w_cost, L_dyn, L_stale, L_eom)
    qo = g_offsets["equilibrium"]
    r_args = [w[r_index.tolist()], xd_p, fe_p, lam_g[qo : qo + n]]
    if stable:
        st = g_offsets["stability"]
        r_args += [lam_g[st : st + tril_count(m)], lam_g[g_offsets["lyapunov_trace"]]]
    r_vals = r_block(*r_args)
    nz = ca.mtimes(assemble, ca.vertcat(ca.vec(blocks), r_vals))
    hess = ca.MX(sp, nz)
    return ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])


def constraint_jacobian(chain: Any, site: str, scale: np.ndarray, sharpness: int, n_cases: int, n_periods: int,
                        index: dict[str, int], g_offsets: dict[str, int], rest: ca.Function, stable: bool,
                        w: ca.MX, p: ca.MX, g: ca.MX) -> ca.Function:  # fmt: skip
    """The NLP's ``jac_g`` (x, p) -> (g, dg/dx) from per-period blocks (as ``lagrangian_hessian``; the next state,
    the next push posture and the final states enter their rows linearly, with constant entries)."""
    n, N, k = chain.n, n_periods, chain.substeps
    M = n_cases * N
    nz_ = n * 2 * n
    x, z, s = ca.SX.sym("x", 2 * n), ca.SX.sym("z", n, 2 * n), ca.SX.sym("s")
    acc, qst = ca.SX.sym("a", n, k), ca.SX.sym("qs", n)
    xd, f = ca.SX.sym("xd", 2 * n), ca.SX.sym("f")
    x_next, stale_next, res, _ = closed_period(chain, site, scale, sharpness)(x, z, xd, acc, s * f, qst)
    v = ca.vertcat(x, ca.vec(z), s, ca.vec(acc), qst)
    jac = ca.jacobian(ca.vertcat(-x_next, -stale_next, ca.vec(res)), v)
    sp = jac.sparsity()
    j_rows, j_cols = np.array(sp.row()), np.array(sp.get_col())
    block = ca.Function("block_jacobian", [v, xd, f], [jac.nz[:]])
    per = np.arange(M)
    case, t = per // N, per % N
    node = case * (N + 1) + t
    g_index = np.concatenate([
        index["X"] + node[None, :] * 2 * n + np.arange(2 * n)[:, None],
        np.repeat(index["z"] + np.arange(nz_)[:, None], M, axis=1),
        np.full((1, M), index["s"]),
        index["A"] + per[None, :] * n * k + np.arange(n * k)[:, None],
        index["QS"] + per[None, :] * n + np.arange(n)[:, None],
    ])  # fmt: skip
    stale_row = np.where(t < N - 1, g_offsets["stale"] + (case * (N - 1) + t) * n, -1)  # -1: the case's last period
    local_row = np.empty((2 * n + n + n * k, M), dtype=int)
    local_row[: 2 * n] = per[None, :] * 2 * n + np.arange(2 * n)[:, None]
    local_row[2 * n : 3 * n] = np.where(stale_row[None, :] >= 0, stale_row[None, :] + np.arange(n)[:, None], -1)
    local_row[3 * n :] = g_offsets["eom"] + per[None, :] * n * k + np.arange(n * k)[:, None]
    rows_b, cols_b = local_row[j_rows, :], g_index[j_cols, :]
    keep_b = (rows_b >= 0).ravel("F")
    src_b = np.arange(rows_b.size)[keep_b]
    rows_l, cols_l, vals_l = [], [], []  # the constant entries
    dyn_next = index["X"] + (node + 1)[None, :] * 2 * n + np.arange(2 * n)[:, None]
    rows_l.append(local_row[: 2 * n].ravel())
    cols_l.append(dyn_next.ravel())
    vals_l.append(np.ones(dyn_next.size))
    has = t < N - 1
    qs_next = index["QS"] + (per[has] + 1)[None, :] * n + np.arange(n)[:, None]
    rows_l.append(stale_row[has][None, :] + np.arange(n)[:, None])
    cols_l.append(qs_next)
    vals_l.append(np.ones(qs_next.size))
    finals = np.arange(n_cases) * (N + 1) + N
    rest_rows = g_offsets["rest"] + np.arange(n_cases)[None, :] * n + np.arange(n)[:, None]
    rows_l += [rest_rows, rest_rows]
    cols_l += [index["X"] + finals[None, :] * 2 * n + np.arange(n)[:, None],
               np.repeat(index["qs"] + np.arange(n)[:, None], n_cases, axis=1)]  # fmt: skip
    vals_l += [np.ones(rest_rows.size), -np.ones(rest_rows.size)]
    # the rest rows (equilibrium, stability, trace) in (q*, z, s, r)
    m = 2 * n
    qs, rv, fe = ca.SX.sym("q_star", n), ca.SX.sym("r", tril_count(m) if stable else 0), ca.SX.sym("f_end")
    outs = rest.call([qs, z, xd, s * fe, rv])
    rv_in = ca.vertcat(qs, ca.vec(z), s, rv)
    r_jac = ca.jacobian(ca.vertcat(*outs), rv_in)
    r_sp = r_jac.sparsity()
    r_block = ca.Function("rest_jacobian", [rv_in, xd, fe], [r_jac.nz[:]])
    r_index = np.concatenate([index["qs"] + np.arange(n), index["z"] + np.arange(nz_), [index["s"]],
                              index["r"] + np.arange(rv.shape[0])])  # fmt: skip
    r_rows = g_offsets["equilibrium"] + np.array(r_sp.row())  # equilibrium, stability and trace rows follow
    r_cols = r_index[np.array(r_sp.get_col())]
    n_b, n_r = rows_b.size, r_sp.nnz()
    rows = np.concatenate([rows_b.ravel("F")[keep_b], r_rows] + [np.ravel(a) for a in rows_l])
    cols = np.concatenate([cols_b.ravel("F")[keep_b], r_cols] + [np.ravel(a) for a in cols_l])
    consts = np.concatenate([np.ravel(a) for a in vals_l])
    src = np.concatenate([src_b, n_b + np.arange(n_r), n_b + n_r + np.arange(consts.size)])
    n_g = int(g_offsets["total"])
    sp_g, mapping = ca.Sparsity.triplet(n_g, w.shape[0], rows.tolist(), cols.tolist(), True)
    assemble = ca.DM(ca.Sparsity.triplet(sp_g.nnz(), n_b + n_r + consts.size, list(mapping), src.tolist()), 1.0)
    n_f = M
    F, xd_p, fe_p = p[:n_f], p[n_f : n_f + 2 * n], p[n_f + 2 * n]
    V = ca.reshape(w[g_index.ravel("F").tolist()], g_index.shape[0], M)
    blocks = block.map(M)(V, xd_p, F.T)
    r_vals = r_block(w[r_index.tolist()], xd_p, fe_p)
    nz = ca.mtimes(assemble, ca.vertcat(ca.vec(blocks), r_vals, ca.DM(consts)))
    return ca.Function("nlp_jac_g", [w, p], [g, ca.MX(sp_g, nz)], ["x", "p"], ["g", "jac_g_x"])
