"""Allocator report (issue 3): parity, gradients, speed, qpsolvers backends, chatter.

    python3 experiments/allocator_report.py --out runs/allocator_report [--smoke] [--n 10000]

Writes `allocator_report.json` and `allocator_report.png` into --out. Hardware: whatever runs
it (recorded in the JSON); JAX on CPU unless a GPU is visible. All timings: compile separate,
`block_until_ready`, medians of repeats.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tvsjax import allocator as al  # noqa: E402
from tvsjax._io import save_figure, write_json  # noqa: E402
from tvsjax.allocation.cases import (  # noqa: E402
    C_T2F,
    CATEGORIES,
    ETA_M,
    P_BATT,
    P_REGEN,
    J,
    random_inputs,
    sequence_inputs,
)

NOMINAL_FORCE = float(np.sum(C_T2F) * 25.0)  # 3200 N: all four motors at 25 N·m
SOLVE = jax.jit(jax.vmap(al.solve, in_axes=(0, None)))  # one compile per (shape, dtype)


def build(inp, dtype):
    kw = {k: jnp.asarray(v, dtype) for k, v in inp.items()}
    return jax.vmap(lambda k: al.build_problem(**k))(kw)


def timeit(fn, *args, repeats=7):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def parity(probs, names, cfg, dtype_name):
    res = SOLVE(probs, cfg)
    qp = al.solve_exact(probs, kind="qp", config=cfg)
    lp = al.solve_exact(probs, kind="lp")
    T = np.asarray(res.torque, np.float64)
    err = np.max(np.abs(T - qp.torque), -1)
    lb, ub = np.asarray(probs.lb, np.float64), np.asarray(probs.ub, np.float64)
    conf = lb > ub
    lo = np.where(conf, np.clip(0, ub, lb), lb)
    hi = np.where(conf, np.clip(0, ub, lb), ub)
    bviol = np.max(np.maximum(lo - T, 0) + np.maximum(T - hi, 0), -1)
    st = np.asarray(res.status)
    pw = np.einsum("bi,bi->b", np.asarray(probs.p_coef, np.float64), T)
    pviol = np.maximum(pw - np.asarray(probs.p_hi), 0) + np.maximum(np.asarray(probs.p_lo) - pw, 0)
    pok = (st & int(al.AllocStatus.POWER_RELAXED)) == 0
    s = np.asarray(probs.direction, np.float64)
    gap = s * (lp.force - np.asarray(res.force, np.float64))
    fbox = np.sum(np.asarray(probs.c_t2f) * np.maximum(np.abs(lb), np.abs(ub)), -1)
    meets = (lp.status & int(al.AllocStatus.YAW_RELAXED)) == 0
    yres = np.abs(np.asarray(res.yaw_acc, np.float64) - (np.asarray(probs.b_eq, np.float64)
                                                          + np.asarray(probs.yaw_offset)))
    per_cat = {c: float(err[names == c].max()) for c in CATEGORIES if np.any(names == c)}
    counts = {c: int(np.sum(names == c)) for c in CATEGORIES}
    return {
        "dtype": dtype_name,
        "n": int(len(names)),
        "categories": counts,
        "vs_exact_qp": {
            "max_torque_err_Nm": float(err.max()),
            "p99_torque_err_Nm": float(np.percentile(err, 99)),
            "median_torque_err_Nm": float(np.median(err)),
            "max_torque_err_by_category_Nm": per_cat,
            "status_agreement": float(np.mean(st == qp.status)),
            "exact_found_fraction": float(np.mean(qp.found)),
        },
        "vs_exact_lp": {
            "max_gap_rel_box_force": float(np.max(gap / np.maximum(fbox, 1.0))),
            "max_gap_rel_nominal_force": float(np.max(gap) / NOMINAL_FORCE),
            "max_gap_N": float(np.max(gap)),
            "median_gap_N": float(np.median(gap)),
            "min_gap_N": float(np.min(gap)),
            "max_yaw_residual_where_lp_meets_equality_rad_s2": float(np.max(yres[meets])),
            "fraction_lp_meets_equality": float(np.mean(meets)),
            "status_agreement": float(np.mean(st == lp.status)),
        },
        "max_bound_violation_Nm": float(np.max(bviol)),
        "max_power_violation_W": float(np.max(pviol[pok])) if np.any(pok) else 0.0,
        "non_finite_values": int(np.sum(~np.isfinite(T))),
        "valid_fraction": float(np.mean(np.asarray(res.valid))),
        "status_counts": {str(int(k)): int(v) for k, v in zip(*np.unique(st, return_counts=True),
                                                             strict=True)},
        "_err": err,
        "_gap_rel": gap / np.maximum(fbox, 1.0),
    }


_FIELDS = ("lb", "ub", "omega_m", "arm_x", "arm_y", "fy", "u", "d", "t_prev")
_SIZES = (4, 4, 4, 4, 4, 4, 1, 1, 4)


def _unflatten(x):
    kw = dict(c_t2f=C_T2F, J=J, p_batt=P_BATT, p_regen=P_REGEN, eta_m=ETA_M)
    i = 0
    for k, n in zip(_FIELDS, _SIZES, strict=True):
        kw[k] = x[i:i + n] if n > 1 else x[i]
        i += n
    return kw


def gradient_checks(n_cases, seed, with_check_grads=True):
    from jax.test_util import check_grads

    cfg = al.AllocatorConfig(weight=0.01, prev_mix=0.3)
    w = np.array([0.3, -0.2, 0.5, 0.1])
    out = {"check_grads": [], "fd_vs_exact_qp_rel_err": []}
    with jax.enable_x64(True):
        f = jax.jit(lambda x: (lambda r: jnp.concatenate([r.torque, r.yaw_acc[None]]))(
            al.solve(al.build_problem(**_unflatten(x)), cfg)))
        gl = jax.jit(jax.grad(lambda x: jnp.dot(w, f(x)[:4]) + (f(x)[4] - 1.0) ** 2))
        inp, names = random_inputs(400, seed=seed)
        rng = np.random.default_rng(seed)
        done = 0
        for i in range(400):
            if names[i] not in ("nominal", "regen", "zero_crossing"):
                continue
            x0 = np.concatenate([np.ravel(np.asarray(inp[k][i], np.float64)) for k in _FIELDS])
            y0 = np.asarray(f(x0))
            nondeg = True
            for _ in range(4):
                d = rng.standard_normal(x0.size)
                d /= np.linalg.norm(d)
                if np.max(np.abs(np.asarray(f(x0 + 1e-5 * d)) + np.asarray(f(x0 - 1e-5 * d))
                                 - 2 * y0)) > 1e-9:
                    nondeg = False
            if not nondeg:
                continue
            try:
                if with_check_grads:
                    check_grads(f, (jnp.asarray(x0),), order=1, modes=("fwd", "rev"),
                                eps=1e-6, atol=1e-5, rtol=1e-5)
                    out["check_grads"].append("pass")
            except AssertionError as e:  # recorded, not hidden
                out["check_grads"].append(f"fail: {str(e)[:200]}")
            g = np.asarray(gl(x0))

            def ex(x):
                e = al.solve_exact(al.build_problem(**_unflatten(x)), kind="qp", config=cfg,
                                   solver_options=dict(primal_tol=1e-12, dual_tol=1e-12))
                return w @ e.torque + (e.yaw_acc - 1.0) ** 2

            h = 1e-6
            fd = np.array([(ex(x0 + h * e) - ex(x0 - h * e)) / (2 * h) for e in np.eye(x0.size)])
            out["fd_vs_exact_qp_rel_err"].append(
                float(np.max(np.abs(g - fd)) / (1 + np.max(np.abs(fd)))))
            done += 1
            if done == n_cases:
                break
    return out


def speed(n_big, smoke):
    out = {"differentiable": {}, "exact_host_loop": {}, "exact_callback": {}}
    inp, _ = random_inputs(max(n_big, 64), seed=99)
    probs = build(inp, jnp.float32)
    solve_b = jax.jit(jax.vmap(al.solve))
    vg = jax.jit(jax.value_and_grad(
        lambda p: jnp.sum(jax.vmap(al.solve)(p).torque * jnp.array([1.0, -0.5, 0.7, 0.2]))))
    cb = jax.jit(jax.vmap(lambda p: al.exact_callback(p, kind="lp")))
    for b in ((64,) if smoke else (1, 64, n_big)):
        pb = jax.tree.map(lambda x, b=b: x[:b], probs)
        first, med = timeit(solve_b, pb, repeats=3 if smoke else 7)
        gfirst, gmed = timeit(vg, pb, repeats=2 if smoke else 5)
        out["differentiable"][str(b)] = {
            "compile_plus_first_s": first, "median_s": med, "problems_per_s": b / med,
            "grad_compile_plus_first_s": gfirst, "grad_median_s": gmed,
            "grad_problems_per_s": b / gmed}
        nb = min(b, 256 if smoke else 4096)
        pn = jax.tree.map(lambda x, nb=nb: np.asarray(x[:nb]), pb)
        ts = []
        for _ in range(3):
            r = al.solve_exact(pn, kind="lp")
            ts.append(r.seconds)
        out["exact_host_loop"][str(b)] = {"n_timed": nb, "median_s": float(np.median(ts)),
                                          "problems_per_s": nb / float(np.median(ts))}
        pc = jax.tree.map(lambda x, nb=nb: x[:nb], pb)
        first, med = timeit(cb, pc, repeats=3)
        out["exact_callback"][str(b)] = {"n_timed": nb, "compile_plus_first_s": first,
                                         "median_s": med, "problems_per_s": nb / med}
    return out


def backends(n, seed):
    import qpsolvers

    inp, _ = random_inputs(n, seed=seed)
    probs = jax.tree.map(np.asarray, build(inp, jnp.float32))
    ref_qp = al.solve_exact(probs, kind="qp", solver="daqp")
    ref_lp = al.solve_exact(probs, kind="lp", solver="daqp")
    out = {}
    for s in ("daqp", "quadprog", "proxqp", "osqp", "clarabel", "piqp", "highs"):
        if s not in qpsolvers.available_solvers:
            out[s] = {"available": False}
            continue
        # the slow backends (ms per solve; ProxQP's QP mode ~0.2 s at defaults) on a subset
        m = n if s in ("daqp", "quadprog", "piqp") else min(n, 200)
        sub = jax.tree.map(lambda x, m=m: x[:m], probs)
        row = {"available": True, "n": m}
        r = al.solve_exact(sub, kind="qp", solver=s)
        e = np.max(np.abs(r.torque - ref_qp.torque[:m]), -1)
        row["qp"] = {"us_per_solve": 1e6 * r.seconds / m, "max_torque_diff_vs_daqp_Nm":
                     float(e.max()), "p99_torque_diff_Nm": float(np.percentile(e, 99)),
                     "failed_fraction": float(np.mean(~r.found))}
        if s != "quadprog":
            r = al.solve_exact(sub, kind="lp", solver=s)
            gap = np.asarray(sub.direction) * (ref_lp.force[:m] - r.force)
            row["lp"] = {"us_per_solve": 1e6 * r.seconds / m,
                         "max_abs_force_diff_vs_daqp_N": float(np.max(np.abs(gap))),
                         "max_abs_yaw_residual_rad_s2": float(np.max(np.abs(r.yaw_residual))),
                         "max_torque_diff_vs_daqp_Nm": float(np.max(np.abs(r.torque
                                                                           - ref_lp.torque[:m]))),
                         "failed_fraction": float(np.mean(~r.found))}
        else:
            row["lp"] = "rejects P = 0"
        out[s] = row
    return out


@jax.jit
def _scan(probs, cfg):
    """Closed loop over the sequence: t_prev is the previous step's allocation."""

    def step(tp, pr):
        pr = al.AllocationProblem(**{**{k: getattr(pr, k) for k in
                                        al.AllocationProblem.__dataclass_fields__},
                                     "t_prev": tp})
        t = al.solve(pr, cfg).torque
        return t, t

    return jax.lax.scan(step, jnp.zeros(4), probs)[1]


def chatter(n_steps):
    inp = sequence_inputs(n_steps, v=6.0)
    probs = build(inp, jnp.float32)
    seqs = {}
    seqs["lp_daqp"] = al.solve_exact(probs, kind="lp").torque
    import qpsolvers

    if "highs" in qpsolvers.available_solvers:
        seqs["lp_highs"] = al.solve_exact(probs, kind="lp", solver="highs").torque
    for eps in (0.01, 0.03, 0.1):
        for mix in (0.0, 1.0):
            cfg = al.AllocatorConfig(weight=eps, prev_mix=mix)
            seqs[f"reg_eps{eps}" + ("_prev" if mix else "")] = np.asarray(_scan(probs, cfg))
    out = {}
    for k, T in seqs.items():
        dT = np.abs(np.diff(T, axis=0))
        out[k] = {"mean_abs_dT_per_step_Nm": float(dT.mean()),
                  "max_abs_dT_per_step_Nm": float(dT.max()),
                  "steps_with_jump_gt_2Nm": int(np.sum(np.max(dT, -1) > 2.0)),
                  "total_variation_Nm": float(dT.sum()),
                  "mean_force_N": float(np.mean(np.einsum("bi,i->b", T, C_T2F)))}
    return out, seqs


def weight_sweep(n, seed, weights=(0.001, 0.003, 0.01, 0.02, 0.03, 0.1)):
    inp, _ = random_inputs(n, seed=seed)
    probs = build(inp, jnp.float32)
    lp = al.solve_exact(probs, kind="lp")
    lb, ub = np.asarray(probs.lb), np.asarray(probs.ub)
    fbox = np.sum(np.asarray(probs.c_t2f) * np.maximum(np.abs(lb), np.abs(ub)), -1)
    out = {}
    for eps in weights:
        cfg = al.AllocatorConfig(weight=eps)
        r = SOLVE(probs, cfg)
        qp = al.solve_exact(probs, kind="qp", config=cfg)
        gap = np.asarray(probs.direction) * (lp.force - np.asarray(r.force, np.float64))
        out[str(eps)] = {"f32_max_torque_err_vs_exact_qp_Nm":
                         float(np.max(np.abs(np.asarray(r.torque) - qp.torque))),
                         "max_lp_gap_rel_box_force": float(np.max(gap / np.maximum(fbox, 1))),
                         "median_lp_gap_N": float(np.median(gap))}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (for the test suite)")
    ap.add_argument("--n", type=int, default=10000, help="random problems for parity")
    ap.add_argument("--seed", type=int, default=2024)
    args = ap.parse_args(argv)
    out = Path(args.out)
    n = 200 if args.smoke else args.n
    rep = {"hardware": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                        "jax": jax.__version__, "device": str(jax.devices()[0])},
           "config": {"weight": 0.01, "prev_mix": 0.0, "refine_steps": 3},
           "smoke": bool(args.smoke)}
    inp, names = random_inputs(n, seed=args.seed)
    cfg = al.AllocatorConfig()
    t0 = time.perf_counter()
    p32 = parity(build(inp, jnp.float32), names, cfg, "float32")
    with jax.enable_x64(True):
        p64 = parity(build(inp, jnp.float64), names, cfg, "float64")
    errs = (p32.pop("_err"), p32.pop("_gap_rel"))
    p64.pop("_err"), p64.pop("_gap_rel")
    rep["parity"] = {"float32": p32, "float64": p64}
    print("parity", time.perf_counter() - t0, flush=True)
    rep["gradients"] = gradient_checks(1 if args.smoke else 5, args.seed,
                                       with_check_grads=not args.smoke)
    inp_g, _ = random_inputs(n, seed=args.seed + 1)
    pg = build(inp_g, jnp.float32)
    g = jax.jit(jax.grad(lambda p, c: jnp.sum(jax.vmap(al.solve, in_axes=(0, None))(p, c)
                                              .torque), argnums=(0, 1)))(pg, cfg)
    rep["gradients"]["all_finite_on_random_set"] = bool(
        all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g)))
    print("grads", time.perf_counter() - t0, flush=True)
    rep["speed"] = speed(256 if args.smoke else 4096, args.smoke)
    print("speed", time.perf_counter() - t0, flush=True)
    rep["backends"] = backends(40 if args.smoke else 1000, args.seed + 2)
    print("backends", time.perf_counter() - t0, flush=True)
    rep["weight_sweep"] = (weight_sweep(n, args.seed + 3, (0.01, 0.1)) if args.smoke
                           else weight_sweep(10000, args.seed + 3))
    ch, seqs = chatter(60 if args.smoke else 400)
    rep["chatter"] = ch
    print("chatter", time.perf_counter() - t0, flush=True)
    write_json(out / "allocator_report.json", rep)

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    ax[0, 0].hist(np.log10(np.maximum(errs[0], 1e-9)), bins=60)
    ax[0, 0].axvline(-3, color="r", ls="--", label="target 1e-3 N·m")
    ax[0, 0].set(xlabel="log10 max |T − T_exactQP| (N·m), float32", ylabel="problems")
    ax[0, 0].legend()
    ax[0, 1].hist(100 * errs[1], bins=60)
    ax[0, 1].axvline(0.5, color="r", ls="--", label="target 0.5 %")
    ax[0, 1].set(xlabel="LP objective gap, % of box force", ylabel="problems")
    ax[0, 1].legend()
    tt = np.arange(len(seqs["lp_daqp"])) * 0.015
    for i, nm in enumerate(("FL", "FR", "RL", "RR")):
        ax[1, 0].plot(tt, seqs["lp_daqp"][:, i], lw=0.8, label=f"LP {nm}")
        ax[1, 1].plot(tt, seqs["reg_eps0.01"][:, i], lw=0.8, label=f"reg ε=0.01 {nm}")
    ax[1, 0].set(title="pure LP (DAQP), slalom at 6 m/s", xlabel="t (s)", ylabel="T (N·m)")
    ax[1, 1].set(title="regularised (towards zero)", xlabel="t (s)", ylabel="T (N·m)")
    ax[1, 0].legend(fontsize=7)
    ax[1, 1].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "allocator_report.png", dpi=110)
    print(f"wrote {out / 'allocator_report.json'} and {out / 'allocator_report.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
