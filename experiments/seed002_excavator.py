"""Seed 002 ch. 3-4 / Appendix A: the walking excavator's quasi-static slip minimisation.

    python3 experiments/seed002_excavator.py --out runs/seed002_excavator [--smoke]

The planar, quasi-static model of seed §3.2 (eqs 3.1-3.5) with the constants of the seed's
MATLAB script (Appendix A): K = 1.650 m, L = 2.550 m, Q = 6.190 m, V_i^global =
(Q/3, K/5 + L/4), r_w = 1.14/2 m, m = 12300 kg, g = 9.81, M_max = 26000 N·m, T_max = M_max/r_w,
N_max = m g; F = (0, m g, 0); bounds 0.1 ≤ (T_i, N_i) ≤ (T_max, N_max) (the script's l_b, u_b);
the contact-vector transformation V_i^local = R(γ_i) V_i^global,
R = [[cos γ, sin γ], [-sin γ, cos γ]]; contact angles γ_1, γ_2 = 0..45° in 1° steps.

**What the seed's MATLAB actually minimises.** The script sets T_1 = T_2 = T_max/2 and
N_1 = N_2 = m g/2 BEFORE the solve, so Ratio_1 == Ratio_2 and its "check maximum ratio"
`if` always takes the `else` branch: `fun = @(x) x(1)/x(2)`, i.e. it minimises T_1/N_1 alone
(never the max; Fig 4.1-4.2 say so: "Objective function: T_1/N_1", and Appendix B uses
T_2/N_2). This script solves both:

* `seed`: min T_k/N_k (k = 1 for Figs 4.1-4.2, k = 2 for B.1-B.4), a linear-fractional
  program, made an exact LP by the Charnes-Cooper transform (y = τ f, τ = 1/N_k) and solved
  with qpsolvers (DAQP);
* `minmax`: the seed's stated objective (eq 3.7) min max_i T_i/N_i, a generalized
  fractional program, solved with qpsolvers by Dinkelbach-type iterations (Crouzeix, Ferland
  & Schaible 1985): z ← max_i T_i/N_i at argmin_f max_i (T_i − z N_i)/N_i(f_prev), each an LP;
  checked against an independent closed form (`minmax_closed_form`: the problem has one
  degree of freedom, so the optimum is at an end of the feasible interval or where the two
  linear-fractional ratios cross, a quadratic).

CoG cases: "middle" is the script's V_1^x = V_2^x = Q/3; Appendix B's "close to rear wheel"
and "close to front wheel" give no numbers, **ASSUMED** V^x = (Q/6, Q/2) and (Q/2, Q/6)
(same wheelbase 2Q/3). Note: at γ_1 = γ_2 = 0 the script's lower bound T_i ≥ 0.1 N makes
eq 3.1 (T_1 + T_2 = F_x = 0) infeasible; such points are reported as infeasible (blank).
MATLAB's `imagesc` puts γ_2 (the inner loop, columns) on the x axis although the script labels
it Gamma_1; the figures here label the axes as they are.

Writes `excavator.json` and the figure equivalents fig4_1_*.png, fig4_2_*.png, figB*_*.png.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from tvsjax._io import save_figure, write_json  # noqa: E402

K_ADJ, L_TRAVEL, Q_CHASSIS = 1.650, 2.550, 6.190
R_WHEEL = 1.14 / 2
MASS = 12300.0
G = 9.81
M_MAX = 26000.0
T_MAX = M_MAX / R_WHEEL
N_MAX = MASS * G
LB = np.array([0.1, 0.1, 0.1, 0.1])
UB = np.array([T_MAX, N_MAX, T_MAX, N_MAX])
F_VEC = np.array([0.0, MASS * G, 0.0])
VY = K_ADJ / 5 + L_TRAVEL / 4
CASES = {
    "middle": ((Q_CHASSIS / 3, VY), (Q_CHASSIS / 3, VY), 1),  # (V1 global, V2 global, k)
    "rear": ((Q_CHASSIS / 6, VY), (Q_CHASSIS / 2, VY), 2),
    "front": ((Q_CHASSIS / 2, VY), (Q_CHASSIS / 6, VY), 2),
}
FIGS = {"middle": ("fig4_1", "fig4_2"), "rear": ("figB1", "figB2"), "front": ("figB3", "figB4")}


def g_matrix(g1_deg: float, g2_deg: float, v1, v2) -> np.ndarray:
    """G of seed eq 3.4 for contact angles γ_1, γ_2 [deg] (the MATLAB script's transform)."""
    out = []
    for g, v in ((g1_deg, v1), (g2_deg, v2)):
        c, s = np.cos(np.radians(g)), np.sin(np.radians(g))
        loc = np.array([[c, s], [-s, c]]) @ np.asarray(v, float)
        out.append((c, s, loc))
    (c1, s1, l1), (c2, s2, l2) = out
    return np.array([[c1, -s1, c2, -s2], [s1, c1, s2, c2], [l1[1], -l1[0], l2[1], l2[0]]])


def _lp(q, G=None, h=None, A=None, b=None, lb=None, ub=None):
    import qpsolvers

    n = q.size
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            x = qpsolvers.solve_qp(np.zeros((n, n)), q.copy(), G, h, A, b, lb, ub,
                                   solver="daqp")
        except Exception:  # infeasible or a backend failure: reported as not found
            return None
    if x is None or not np.all(np.isfinite(x)):
        return None
    viol = 0.0
    if lb is not None:
        viol = max(viol, float(np.max(lb - x)), float(np.max(x - ub)))
    if A is not None:
        viol = max(viol, float(np.max(np.abs(A @ x - b)) / (1.0 + np.max(np.abs(b)))))
    if G is not None:
        viol = max(viol, float(np.max(G @ x - h)) / (1.0 + float(np.max(np.abs(h)))))
    return x if viol < 1e-7 else None


def solve_seed(Gm: np.ndarray, k: int) -> np.ndarray | None:
    """min T_k/N_k s.t. G f = F, LB ≤ f ≤ UB (Charnes-Cooper LP). f = (T1, N1, T2, N2)."""
    # variables (y (4), tau); y = tau f; y_Nk = 1 (scaled: divide forces by N_MAX)
    s = N_MAX
    A = np.zeros((4, 5))
    A[:3, :4] = Gm
    A[:3, 4] = -F_VEC / s
    A[3, 2 * (k - 1) + 1] = 1.0
    b = np.array([0.0, 0.0, 0.0, 1.0])
    Gi = np.vstack([np.hstack([np.eye(4), -(UB / s)[:, None]]),
                    np.hstack([-np.eye(4), (LB / s)[:, None]])])
    hi = np.zeros(8)
    q = np.zeros(5)
    q[2 * (k - 1)] = 1.0
    x = _lp(q, Gi, hi, A, b, lb=np.r_[np.full(4, -1e9), 0.0], ub=np.r_[np.full(4, 1e9), 1e9])
    if x is None or x[4] <= 0:
        return None
    return x[:4] / x[4] * s


def solve_minmax(Gm: np.ndarray, iters: int = 30, f0: np.ndarray | None = None):
    """min max_i T_i/N_i s.t. G f = F, LB ≤ f ≤ UB; Dinkelbach-type LPs (module docstring).

    Returns (f, z) or (None, nan) when infeasible.
    """
    s = N_MAX
    A = np.hstack([Gm, np.zeros((3, 1))])
    b = F_VEC / s
    lb, ub = np.r_[LB / s, -1e3], np.r_[UB / s, 1e3]
    if f0 is None:
        f0 = _lp(np.zeros(5), A=A, b=b, lb=lb, ub=ub)
        if f0 is None:
            return None, np.nan
        f0 = f0[:4] * s
    f = np.asarray(f0, float) / s
    z = max(f[0] / f[1], f[2] / f[3])
    for _ in range(iters):
        n1, n2 = f[1], f[3]
        # min w  s.t. (T_i − z N_i)/N_i_prev ≤ w
        Gi = np.array([[1 / n1, -z / n1, 0, 0, -1], [0, 0, 1 / n2, -z / n2, -1]])
        x = _lp(np.r_[0.0, 0.0, 0.0, 0.0, 1.0], Gi, np.zeros(2), A, b, lb, ub)
        if x is None:
            break
        f = x[:4]
        z_new = max(f[0] / f[1], f[2] / f[3])
        if x[4] > -1e-12 or abs(z_new - z) <= 1e-12 * max(1.0, abs(z)):
            z = min(z, z_new)
            break
        z = z_new
    return f * s, z


def minmax_closed_form(Gm: np.ndarray):
    """Independent exact solution of the min-max problem (one degree of freedom).

    f(s) = f_p + s n (G f_p = F, G n = 0); LB ≤ f(s) ≤ UB gives s ∈ [s_lo, s_hi]; the ratios
    T_i(s)/N_i(s) are linear-fractional, hence monotone, so max_i is quasi-convex and its
    minimum is at s_lo, s_hi or where T_1 N_2 = T_2 N_1 (a quadratic in s).
    """
    fp = np.linalg.lstsq(Gm, F_VEC, rcond=None)[0]
    n = np.linalg.svd(Gm)[2][-1]
    lo, hi = -np.inf, np.inf
    for j in range(4):
        if abs(n[j]) < 1e-14:
            if not (LB[j] - 1e-9 <= fp[j] <= UB[j] + 1e-9):
                return None, np.nan
            continue
        a, b = (LB[j] - fp[j]) / n[j], (UB[j] - fp[j]) / n[j]
        lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    if lo > hi + 1e-9 * max(1.0, abs(lo)):
        return None, np.nan
    hi = max(hi, lo)
    cands = [lo, hi]
    # (fp0 + s n0)(fp3 + s n3) − (fp2 + s n2)(fp1 + s n1) = 0
    c2 = n[0] * n[3] - n[2] * n[1]
    c1 = fp[0] * n[3] + n[0] * fp[3] - fp[2] * n[1] - n[2] * fp[1]
    c0 = fp[0] * fp[3] - fp[2] * fp[1]
    roots = np.roots([c2, c1, c0]) if abs(c2) > 1e-300 else (
        np.array([-c0 / c1]) if abs(c1) > 0 else np.array([]))
    cands += [float(r.real) for r in np.atleast_1d(roots)
              if abs(r.imag) < 1e-9 and lo <= r.real <= hi]
    best, fb = np.inf, None
    for sv in cands:
        f = fp + sv * n
        zv = max(f[0] / f[1], f[2] / f[3])
        if zv < best:
            best, fb = zv, f
    return fb, best


def sweep(case: str, angles: np.ndarray) -> dict:
    """All contact-angle pairs for one CoG case, solved in one batch (one qpsolvers LP
    sequence per angle pair). Arrays (n1, n2) over γ_1 (rows) × γ_2 (columns)."""
    v1, v2, k = CASES[case]
    na = angles.size
    out = {m: {q: np.full((na, na), np.nan) for q in ("T1", "N1", "T2", "N2", "z")}
           for m in ("seed", "minmax")}
    cf = np.full((na, na), np.nan)
    for i, g1 in enumerate(angles):
        for j, g2 in enumerate(angles):
            Gm = g_matrix(g1, g2, v1, v2)
            fs = solve_seed(Gm, k)
            fm, zm = solve_minmax(Gm, f0=fs)
            _, zc = minmax_closed_form(Gm)
            cf[i, j] = zc
            for m, f in (("seed", fs), ("minmax", fm)):
                if f is None:
                    continue
                for q, v in zip(("T1", "N1", "T2", "N2"), f, strict=True):
                    out[m][q][i, j] = v
                out[m]["z"][i, j] = max(f[0] / f[1], f[2] / f[3])
    out["closed_form_z"] = cf
    out["k"] = k
    return out


def _grid_figure(res: dict, angles, title: str):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 7.5))
    for ax_i, (q, vmax) in enumerate((("T1", T_MAX), ("T2", T_MAX), ("N1", N_MAX),
                                      ("N2", N_MAX))):
        ax = fig.add_subplot(2, 2, ax_i + 1)
        im = ax.imshow(res[q], origin="lower", vmin=0, vmax=vmax, aspect="auto",
                       extent=(angles[0] - 0.5, angles[-1] + 0.5, angles[0] - 0.5,
                               angles[-1] + 0.5))
        ax.plot(angles, angles, "r-", lw=1)
        ax.set_title(f"{q} [N]")
        ax.set_xlabel("γ₂ [deg]")
        ax.set_ylabel("γ₁ [deg]")
        fig.colorbar(im, ax=ax)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _diag_figure(out: dict, angles, title: str):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 7))
    for ax_i, (q, vmax) in enumerate((("T1", T_MAX), ("T2", T_MAX), ("N1", N_MAX),
                                      ("N2", N_MAX))):
        ax = fig.add_subplot(2, 2, ax_i + 1)
        for m, st in (("seed", "-"), ("minmax", "--")):
            ax.plot(angles, np.diagonal(out[m][q]), st,
                    label="seed objective" if m == "seed" else "true min-max")
        ax.set_ylim(0, vmax * 1.05)
        ax.set_xlim(angles[0], angles[-1])
        ax.set_title(f"{q} for γ₁ = γ₂")
        ax.set_xlabel("γ₁ = γ₂ [deg]")
        ax.set_ylabel(f"{q} [N]")
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _nan_none(v) -> list:
    return [None if not np.isfinite(x) else float(x) for x in v]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/seed002_excavator")
    ap.add_argument("--smoke", action="store_true", help="0..45 deg in 15 deg steps")
    a = ap.parse_args(argv)
    out_dir = Path(a.out)
    angles = np.arange(0.0, 46.0, 15.0 if a.smoke else 1.0)
    summary = {"smoke": a.smoke, "angles_deg": angles.tolist(), "T_max_N": T_MAX,
               "N_max_N": N_MAX, "cases": {}}
    t0 = time.perf_counter()
    for case, (f_grid, f_diag) in FIGS.items():
        res = sweep(case, angles)
        k = res["k"]
        obj = f"T{k}/N{k}"
        gap = np.nanmax(np.abs(res["minmax"]["z"] - res["closed_form_z"]))
        ok = np.isfinite(res["minmax"]["z"])
        sat = np.diagonal(res["seed"][f"T{3 - k}"]) >= T_MAX * (1 - 1e-6)
        first_sat = float(angles[np.argmax(sat)]) if sat.any() else None
        summary["cases"][case] = {
            "seed_objective": obj,
            "feasible_pairs": int(ok.sum()), "pairs": int(ok.size),
            "minmax_vs_closed_form_max_abs_gap": float(gap),
            "seed_objective_peak_ratio_max": float(np.nanmax(res["seed"]["z"])),
            "minmax_peak_ratio_max": float(np.nanmax(res["minmax"]["z"])),
            "diag_angle_other_wheel_saturates_deg": first_sat,
            "diag": {m: {q: _nan_none(np.diagonal(res[m][q])) for q in ("T1", "N1", "T2", "N2")}
                     for m in ("seed", "minmax")},
        }
        save_figure(_grid_figure(res["seed"], angles, f"{case} CoG, objective {obj} "
                                 "(what the seed's MATLAB minimises)"),
                    out_dir / f"{f_grid}_{case}_seed.png")
        save_figure(_grid_figure(res["minmax"], angles, f"{case} CoG, objective "
                                 "max_i T_i/N_i (seed eq 3.7)"),
                    out_dir / f"{f_grid}_{case}_minmax.png")
        save_figure(_diag_figure(res, angles, f"{case} CoG, γ₁ = γ₂"),
                    out_dir / f"{f_diag}_{case}.png")
    summary["seconds"] = time.perf_counter() - t0
    write_json(out_dir / "excavator.json", summary)
    for case, s in summary["cases"].items():
        print(f"{case}: {s['feasible_pairs']}/{s['pairs']} feasible, min-max vs closed form "
              f"{s['minmax_vs_closed_form_max_abs_gap']:.2e}, seed obj {s['seed_objective']}, "
              f"other wheel saturates at {s['diag_angle_other_wheel_saturates_deg']} deg")
    print(f"wrote {out_dir} ({summary['seconds']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
