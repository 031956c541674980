"""Exact allocator on the host: NumPy float64 + qpsolvers (TVS_SPEC 7, issue 3 item 2).

Same problem and the same lexicographic priority as `tvsjax.allocator.solve`, solved by an
exact dense solver, independently of the JAX closed forms:

* levels 0 and 1 (bound conflicts, power interval against the box) are separable and done in
  closed form here as well (a per-motor min/max; nothing to solve);
* the primary problem (LP, or the regularised QP) is solved with the yaw equality; if the solver
  reports it infeasible, PER's secondary optimisation (TVS_SPEC 7) is solved as an LP,
  `minimise e  s.t. |A_eq·T − b_eq| ≤ e, power, bounds`, and the primary is solved again with
  the equality at the achieved yaw acceleration (level 2 → level 3).

Scaled as in `allocator` (torques by T_s, the yaw and power rows by their largest coefficient),
so solver tolerances mean the same thing for every problem.
"""

from __future__ import annotations

import itertools
import time
import warnings
from typing import Literal, NamedTuple

import numpy as np

from tvsjax.allocation.problem import (
    FORCE_SCALE,
    TORQUE_SCALE,
    AllocationProblem,
    AllocationResult,
    AllocatorConfig,
    AllocStatus,
)
from tvsjax.allocation.solver import yaw_range

_LP_SOLVERS = ("daqp", "highs", "clarabel", "piqp", "proxqp", "osqp")
_BIG = 1e6


class ExactResult(NamedTuple):
    """Result of `solve_exact`; arrays with the batch shape of the input ((B,) or ()).

    torque (…, 4) N·m; status (…) int32 `AllocStatus` flags; yaw_acc (…) achieved
    A_eq·T + Σ y F_y / J, rad/s²; yaw_target (…) the (level-2 clipped) target, rad/s²;
    yaw_residual (…) yaw_acc − yaw_target, rad/s²; force (…) Σ C_T2F T, N; power (…)
    Σ T ω_m/η_m, W; power_violation (…) W beyond the (level-1 resolved) interval;
    bound_violation (…) N·m beyond the (level-0 resolved) bounds; objective (…) value of
    the solved objective in scaled units; found (…) bool; seconds: total host time, s.
    """

    torque: np.ndarray
    status: np.ndarray
    yaw_acc: np.ndarray
    yaw_target: np.ndarray
    yaw_residual: np.ndarray
    force: np.ndarray
    power: np.ndarray
    power_violation: np.ndarray
    bound_violation: np.ndarray
    objective: np.ndarray
    found: np.ndarray
    seconds: float


def _np_leaves(problems):
    """The problem's fields as float64 NumPy arrays; `p_coef_neg` only for the loss-aware row."""
    f = {k: np.asarray(getattr(problems, k), dtype=np.float64)
         for k in AllocationProblem.__dataclass_fields__
         if getattr(problems, k) is not None}
    return f


def _qp(P, q, G, h, A, b, lb, ub, solver, opts, tol=1e-7):
    """One qpsolvers solve, verified: a returned point that violates the constraints by more
    than `tol` (scaled units) counts as not found (DAQP's LP mode has been seen to report
    success on an infeasible equality when every variable is fixed)."""
    import qpsolvers

    prob = qpsolvers.Problem(P, q, G, h, A, b, lb, ub)
    o = dict(opts)
    if solver == "highs":
        o.setdefault("output_flag", False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sol = qpsolvers.solve_problem(prob, solver=solver, **o)
        except Exception:  # a backend error is a failed solve, reported by status
            return False, None
    x = sol.x
    ok = bool(sol.found) and x is not None and bool(np.all(np.isfinite(x)))
    if not ok:
        return False, None
    x = np.asarray(x, dtype=np.float64)
    viol = max(0.0, float(np.max(lb - x)), float(np.max(x - ub)))
    if G is not None:
        viol = max(viol, float(np.max(G @ x - h)))
    if A is not None:
        viol = max(viol, float(np.max(np.abs(A @ x - b))))
    return viol <= tol, x


def _linprog(c, G, h, lb, ub, tol=1e-7):
    """min c·x s.t. G x <= h, lb <= x <= ub with SciPy's HiGHS (exact LP), verified."""
    from scipy.optimize import linprog

    res = linprog(c, A_ub=G, b_ub=h, bounds=list(zip(lb, ub, strict=True)), method="highs")
    if res.status != 0 or res.x is None:
        return False, None
    x = np.asarray(res.x, dtype=np.float64)
    viol = max(0.0, float(np.max(lb - x)), float(np.max(x - ub)), float(np.max(G @ x - h)))
    return viol <= tol, x


def _solve_one(f, i, kind, solver, lp_solver, eps, mix, opts, tol_feas):

    ts = TORQUE_SCALE
    g = {k: v[i] for k, v in f.items()}
    lb, ub = g["lb"] / ts, g["ub"] / ts
    status = 0
    conflict = lb > ub
    if np.any(conflict):
        status |= int(AllocStatus.BOUNDS_CONFLICT)
        mid = np.clip(0.0, ub, lb)
        lb = np.where(conflict, mid, lb)
        ub = np.where(conflict, mid, ub)
    ya = np.max(np.abs(g["a_eq"])) * ts
    ya = ya if ya > 0 else 1.0
    pa = np.max(np.abs(g["p_coef"])) * ts
    pa = pa if pa > 0 else 1.0
    kinked = "p_coef_neg" in g
    if kinked:
        pa = max(np.max(np.abs(g["p_coef"])), np.max(np.abs(g["p_coef_neg"]))) * ts
        pa = pa if pa > 0 else 1.0
    a = g["a_eq"] * ts / ya
    b = g["b_eq"] / ya
    p = g["p_coef"] * ts / pa
    pn = g["p_coef_neg"] * ts / pa if kinked else p
    plo, phi = g["p_lo"] / pa, g["p_hi"] / pa
    if plo > phi:
        status |= int(AllocStatus.POWER_RELAXED)
        plo = phi = 0.5 * (plo + phi)
    pl, pu = np.maximum(p * lb, pn * lb), np.maximum(p * ub, pn * ub)  # monotone rows
    rlo = np.sum(np.minimum(pl, pu))
    rhi = np.sum(np.maximum(pl, pu))
    if plo > rhi + 1e-9 or phi < rlo - 1e-9:
        status |= int(AllocStatus.POWER_RELAXED)
    plo, phi = np.clip(plo, rlo, rhi), np.clip(phi, rlo, rhi)
    c = g["direction"] * g["c_t2f"] * ts / FORCE_SCALE
    tref = mix * g["t_prev"] / ts if kind == "qp" else np.zeros(4)
    if kinked:
        t, st, target, obj = _solve_kinked(a, b, p, pn, plo, phi, c, tref, lb, ub, kind, eps,
                                           solver, lp_solver, opts)
        status |= st
        pw = float(np.sum(np.maximum(p * t, pn * t)))
        pviol = max(pw - phi, 0.0) + max(plo - pw, 0.0)
        bviol = max(np.max(lb - t), np.max(t - ub), 0.0)
        if pviol > tol_feas or bviol > tol_feas:
            status |= int(AllocStatus.FAILED)
        return (t * ts, status, target * ya + g["yaw_offset"], pviol * pa, bviol * ts, obj,
                not (status & int(AllocStatus.FAILED)))
    t, st, target, obj = _solve_linear(a, b, p, plo, phi, c, tref, lb, ub, kind, eps, solver,
                                       lp_solver, opts)
    status |= st
    pw = p @ t
    pviol = max(pw - phi, 0.0) + max(plo - pw, 0.0)
    bviol = max(np.max(lb - t), np.max(t - ub), 0.0)
    if pviol > tol_feas or bviol > tol_feas:
        status |= int(AllocStatus.FAILED)
    T = t * ts
    return (T, status, target * ya + g["yaw_offset"], pviol * pa, bviol * ts, obj,
            not (status & int(AllocStatus.FAILED)))


def _solve_linear(a, b, p, plo, phi, c, tref, lb, ub, kind, eps, solver, lp_solver, opts):
    """Levels 2-3 with a linear power row on n variables (scaled units): the primary problem
    with the yaw equality, else PER's secondary optimisation and the primary at the achieved
    yaw acceleration. Returns (t, status flags, yaw target, objective value)."""
    n = a.size
    status = 0
    if kind == "qp":
        P = eps * np.eye(n)
        q = -c - eps * tref
    else:
        P = np.zeros((n, n))
        q = -c
    G = np.stack([p, -p])
    h = np.array([phi, -plo])
    A = a[None, :]
    ok, t = _qp(P, q, G, h, A, np.array([b]), lb, ub, solver, opts)
    target = b
    if not ok:
        # Secondary optimisation (TVS_SPEC 7): minimise the yaw error e over power and bounds.
        Ps = np.zeros((n + 1, n + 1))
        qs = np.append(np.zeros(n), 1.0)
        Gs = np.array([
            [*a, -1.0], [*(-a), -1.0], [*p, 0.0], [*(-p), 0.0],
        ])
        hs = np.array([b, -b, phi, -plo])
        ok_s, x = _qp(Ps, qs, Gs, hs, None, None, np.append(lb, 0.0), np.append(ub, _BIG),
                      lp_solver, {})
        if not ok_s:  # degenerate optimum (a single vertex): HiGHS through SciPy, exact LP
            ok_s, x = _linprog(qs, Gs, hs, np.append(lb, 0.0), np.append(ub, _BIG))
        if ok_s:
            target = float(a @ x[:n])
            if abs(target - b) > 1e-7:
                status |= int(AllocStatus.YAW_RELAXED)
            ok, t = _qp(P, q, G, h, A, np.array([target]), lb, ub, solver, opts)
            # the target sits on the boundary of the reachable range, where the equality may
            # touch the feasible set in a single vertex: allow a band of rounding size, then
            # wider (1e-5 scaled is ~1e-4 rad/s², far inside the 0.05 rad/s² success test)
            for tau in (1e-9, 1e-7, 1e-5):
                if ok:
                    break
                G2 = np.vstack([G, a, -a])
                h2 = np.concatenate([h, [target + tau, -(target - tau)]])
                ok, t = _qp(P, q, G2, h2, None, None, lb, ub, solver, opts)
            if not ok:
                t = x[:n]
                status |= int(AllocStatus.FAILED)
        else:
            status |= int(AllocStatus.FAILED)
            t = np.clip(np.zeros(n), lb, ub)
    obj = float(0.5 * t @ P @ t + q @ t)
    return t, status, target, obj


def _solve_kinked(a, b, p, pn, plo, phi, c, tref, lb, ub, kind, eps, solver, lp_solver, opts):
    """Levels 2-3 with the loss-aware row Σ max(p⁺t, p⁻t) (issue 10), exactly.

    Split t = t⁺ + t⁻ (t⁺ ≥ 0 on the drive slope p⁺, t⁻ ≤ 0 on the regen slope p⁻) gives an
    LP/QP in 8 variables whose row is linear. Using both halves of one motor only raises the
    row's value, which never helps against the ceiling but can against the regen floor (the
    non-convex part); when the split solution does that, the problem is solved on each of
    the 16 sign orthants (linear row there) and the lexicographically best is kept (smallest
    yaw error, then objective). The QP's regulariser is ε/2(|t⁺ − t_ref⁺|² + |t⁻ − t_ref⁻|²),
    equal to ε/2|t − t_ref|² whenever only one half is used."""
    lo2 = np.concatenate([np.maximum(lb, 0.0), np.minimum(lb, 0.0)])
    hi2 = np.concatenate([np.maximum(ub, 0.0), np.minimum(ub, 0.0)])
    lo2 = np.minimum(lo2, hi2)
    tr2 = np.concatenate([np.maximum(tref, 0.0), np.minimum(tref, 0.0)])
    t2, status, target, obj = _solve_linear(
        np.tile(a, 2), b, np.concatenate([p, pn]), plo, phi, np.tile(c, 2), tr2, lo2, hi2,
        kind, eps, solver, lp_solver, opts)
    tp, tn = t2[:4], t2[4:]
    if not np.any((tp > 1e-9) & (tn < -1e-9)):
        return tp + tn, status, target, obj
    best = None
    for signs in itertools.product((True, False), repeat=4):
        s_ = np.asarray(signs)
        lo = np.where(s_, np.maximum(lb, 0.0), lb)
        hi = np.where(s_, ub, np.minimum(ub, 0.0))
        if np.any(lo > hi + 1e-12):
            continue
        lo = np.minimum(lo, hi)
        po = np.where(s_, p, pn)
        r_lo = np.sum(np.minimum(po * lo, po * hi))
        r_hi = np.sum(np.maximum(po * lo, po * hi))
        if r_lo > phi + 1e-9 or r_hi < plo - 1e-9:
            continue
        tref_o = np.clip(tref, lo, hi)
        t, st, tg, ob = _solve_linear(a, b, po, plo, phi, c, tref_o, lo, hi, kind, eps,
                                      solver, lp_solver, opts)
        if st & int(AllocStatus.FAILED):
            continue
        key = (round(abs(tg - b), 9), ob)
        if best is None or key < best[0]:
            best = (key, t, st, tg, ob)
    if best is None:
        return tp + tn, status | int(AllocStatus.FAILED), target, obj
    return best[1], best[2], best[3], best[4]


def solve_exact(
    problems,
    *,
    kind: Literal["lp", "qp"] = "lp",
    solver: str = "daqp",
    config=None,
    lp_solver: str | None = None,
    solver_options: dict | None = None,
    tol_feas: float = 1e-6,
) -> ExactResult:
    """Exact allocation on the host for one problem or a batch (leading axis) (TVS_SPEC 7).

    Args:
        problems: an `AllocationProblem` (arrays (4,)/() or (B, 4)/(B,)); any array type.
        kind: "lp" (default), the LP of TVS_SPEC 7 (maximise force); or "qp", the regularised
            problem that `allocator.solve` solves (weights from `config`, default
            AllocatorConfig()).
        solver: qpsolvers backend for the primary problem ("daqp" default: exact active set,
            LP and QP; "quadprog" QP only; "highs", "proxqp", "osqp", "clarabel", "piqp").
        lp_solver: backend for the secondary (yaw-error) LP; default `solver` if it accepts
            LPs, else "daqp".
        solver_options: keyword options passed to `qpsolvers.solve_problem`.
        tol_feas: scaled feasibility tolerance above which a solution is flagged FAILED.

    Returns: `ExactResult` (float64 arrays, host NumPy). Not differentiable; for use inside
    jit see `exact_callback`. LP optima are often not unique: compare LP solutions by
    objective, residuals and achieved force / yaw acceleration, not by torques.
    """

    if kind not in ("lp", "qp"):
        raise ValueError(f"kind must be 'lp' or 'qp', got {kind!r}")
    if kind == "lp" and solver == "quadprog":
        raise ValueError("solver 'quadprog' cannot solve LPs (it needs P > 0); use 'daqp'")
    cfg = config if config is not None else AllocatorConfig()
    eps = float(np.asarray(cfg.weight))
    mix = float(np.asarray(cfg.prev_mix))
    lp_solver = lp_solver or (solver if solver in _LP_SOLVERS else "daqp")
    f = _np_leaves(problems)
    single = f["lb"].ndim == 1
    if single:
        f = {k: v[None] for k, v in f.items()}
    n = f["lb"].shape[0]
    f = {k: np.broadcast_to(v, (n,) + v.shape[1:]) for k, v in f.items()}
    opts = dict(solver_options or {})
    out_T = np.zeros((n, 4))
    out_s = np.zeros(n, np.int32)
    out_tg = np.zeros(n)
    out_pv = np.zeros(n)
    out_bv = np.zeros(n)
    out_obj = np.zeros(n)
    out_ok = np.zeros(n, bool)
    t0 = time.perf_counter()
    for i in range(n):
        if not all(np.all(np.isfinite(v[i])) for v in f.values()):

            out_s[i] = int(AllocStatus.INVALID_INPUT)
            continue
        T, st, tg, pv, bv, obj, ok = _solve_one(f, i, kind, solver, lp_solver, eps, mix, opts,
                                                tol_feas)
        out_T[i], out_s[i], out_tg[i], out_pv[i], out_bv[i], out_obj[i], out_ok[i] = (
            T, st, tg, pv, bv, obj, ok)
    secs = time.perf_counter() - t0
    yaw = np.einsum("bi,bi->b", f["a_eq"], out_T) + f["yaw_offset"]
    res = ExactResult(
        torque=out_T, status=out_s, yaw_acc=yaw, yaw_target=out_tg,
        yaw_residual=yaw - out_tg, force=np.einsum("bi,bi->b", f["c_t2f"], out_T),
        power=(np.einsum("bi,bi->b", f["p_coef"], out_T) if "p_coef_neg" not in f else
               np.sum(np.maximum(f["p_coef"] * out_T, f["p_coef_neg"] * out_T), axis=1)),
        power_violation=out_pv,
        bound_violation=out_bv, objective=out_obj, found=out_ok, seconds=secs,
    )
    if single:
        res = res._replace(**{k: getattr(res, k)[0] for k in res._fields if k != "seconds"})
    return res


def exact_callback(problem, *, kind: Literal["lp", "qp"] = "lp", solver: str = "daqp",
                   config=None):
    """`solve_exact` inside jit: a `jax.pure_callback`, vmappable (vmap_method="broadcast_all").

    Takes one `AllocationProblem` (batch with vmap, as for `allocator.solve`) and returns an
    `AllocationResult` computed on the host in float64 and cast to the problem's dtype;
    `yaw_range` comes from the exact closed form `allocator.yaw_range` (computed in JAX).
    Not differentiable (a host callback); for validation runs of the simulator.
    """
    import jax
    import jax.numpy as jnp

    names = [k for k in AllocationProblem.__dataclass_fields__
             if getattr(problem, k) is not None]
    leaves = [jnp.asarray(getattr(problem, k)) for k in names]
    dt = leaves[0].dtype

    def host(*arrs):
        batch = arrs[0].shape[:-1]
        n = int(np.prod(batch)) if batch else 1
        flat = {}
        for k, x in zip(names, arrs, strict=True):
            x = np.asarray(x, np.float64)
            per = x.shape[len(batch):]
            flat[k] = np.broadcast_to(x, batch + per).reshape((n,) + per)
        probs = AllocationProblem(**flat)
        r = solve_exact(probs, kind=kind, solver=solver, config=config)
        return (r.torque.reshape(batch + (4,)).astype(dt), r.yaw_acc.reshape(batch).astype(dt),
                r.yaw_target.reshape(batch).astype(dt), r.force.reshape(batch).astype(dt),
                r.power.reshape(batch).astype(dt), r.status.reshape(batch).astype(np.int32),
                r.found.reshape(batch))

    shapes = (
        jax.ShapeDtypeStruct((4,), dt), jax.ShapeDtypeStruct((), dt),
        jax.ShapeDtypeStruct((), dt), jax.ShapeDtypeStruct((), dt),
        jax.ShapeDtypeStruct((), dt), jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.bool_),
    )
    T, yaw, tgt, force, power, status, found = jax.pure_callback(
        host, shapes, *leaves, vmap_method="broadcast_all"
    )
    ok = found & ((status & int(AllocStatus.FAILED)) == 0)
    return AllocationResult(torque=T, yaw_acc=yaw, yaw_target=tgt, yaw_range=yaw_range(problem),
                            force=force, power=power, status=status, valid=ok)
