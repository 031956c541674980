"""Criteria tables and figures for logged or simulated runs (the application layer of
`tvsjax criteria`).

`criteria_report(inputs, out)` evaluates every run's criteria first (any bad log raises
`UserError` before anything is written), then assembles the output directory under a
temporary name next to `out` and renames it into place (a staged `tvsjax.rundir.RunDir`,
opened before anything is evaluated):

- `criteria.json`: per run its name, kind, source and {criterion: {key: {value, unit}}};
- `criteria.csv`: one row per (run, criterion, key) with value and unit;
- `figures/<run>/slip_curve.png` (axle F_y against α, binned curve, the fitted linear range
  and the peak), `yaw_response.png` (r and the scaled steering input against time with the
  marked 50 % steer, T_90 and peak times), `understeer.png` (δ − L r/V against a_y with the
  fitted gradient), each where the run's kind yields that criterion.

Figures are built on `matplotlib.figure.Figure` (no pyplot, no global state).
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax._errors import UserError
from tvsjax._io import atomic_write
from tvsjax.criteria import metrics as M
from tvsjax.criteria.channels import Log, require
from tvsjax.criteria.evaluate import KIND_CRITERIA, Car, axle_quantities, evaluate, road_wheel_angle
from tvsjax.rundir import RunDir


@dataclass
class RunInput:
    """One run to report: `name`, test `kind`, its `log`, known event time `t_event` [s]
    (None: detected) and where it came from."""

    name: str
    kind: str
    log: Log
    t_event: float | None = None
    source: str = ""
    notes: list[str] = field(default_factory=list)


def ukf_inputs(log: Log):
    """`tvsjax.estimation.ukf.UKFInput` from a `Log` (needs t, steer_wheel, r, vx, ax, ay;
    a `UserError` names a missing channel)."""
    from tvsjax.estimation import ukf

    require(log, ("steer_wheel", "r", "vx", "ax", "ay"), "ukf")
    return ukf.UKFInput(t=log.t, steer_wheel=log.steer_wheel, r=log.r, vx=log.vx, ax=log.ax,
                        ay=log.ay, valid=log.valid)  # fmt: skip


def with_estimates(log: Log, config=None) -> Log:
    """Fill `vy`, `alpha`, `fy`, `fz` of a log that lacks them from the UKF
    (`tvsjax.estimation.ukf`, PER22 configuration unless `config`): v_y = V sin β."""
    from tvsjax.estimation import ukf

    cfg = ukf.UKFConfig.per22() if config is None else config
    est = ukf.run_jit(cfg, ukf_inputs(log))
    x = est.x
    import equinox as eqx

    return eqx.tree_at(
        lambda lg: (lg.vy, lg.alpha, lg.fy, lg.fz),
        log,
        (x[:, 1] * jnp.sin(x[:, 2]), est.alpha, x[:, 3:7], est.fz),
        is_leaf=lambda v: v is None,
    )


def evaluate_all(runs: Sequence[RunInput], car: Car | None = None) -> list[dict]:
    """Criteria of every run (eager, validated); raises on the first bad log."""
    car = Car.from_plant() if car is None else car
    out = []
    for r in runs:
        if r.kind not in KIND_CRITERIA:
            raise UserError(
                f"run {r.name!r}: no criteria for test kind {r.kind!r}; known kinds: "
                f"{sorted(KIND_CRITERIA)}"
            )
        try:
            res = evaluate(r.log, r.kind, car, r.t_event)
        except UserError as exc:
            raise UserError(f"run {r.name!r} ({r.source}): {exc}") from None
        out.append(
            {
                "name": r.name,
                "kind": r.kind,
                "source": r.source,
                "notes": r.notes,
                "criteria": {
                    c: {k: {"value": _num(v), "unit": M.UNITS.get(k, "")} for k, v in d.items()}
                    for c, d in res.items()
                },
            }
        )
    return out


def _num(v: float):
    return float(v) if np.isfinite(v) else None


def table_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["run", "kind", "criterion", "key", "value", "unit"])
    for r in rows:
        for c, d in r["criteria"].items():
            for k, v in d.items():
                val = "" if v["value"] is None else f"{v['value']:.7g}"
                w.writerow([r["name"], r["kind"], c, k, val, v["unit"]])
    return buf.getvalue()


# --- figures ------------------------------------------------------------------------------------


_slip_curve = jax.jit(M.slip_curve, static_argnames="n_bins")


def _save(fig, path: Path) -> None:
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)


def fig_slip_curve(log: Log, car: Car, res: dict, title: str):
    """Axle lateral force against slip angle, binned curve, linear-range fit and peak."""
    from matplotlib.figure import Figure

    af, fyf, ar, fyr, _, _ = (np.asarray(a) for a in axle_quantities(log, car))
    ay = np.asarray(log.ay)
    v = np.asarray(log.valid) > 0
    fig = Figure(figsize=(9, 4))
    for i, (name, a, f, ck, sk) in enumerate(
        (
            ("front", af, fyf, "C_front", "slip_curve_front"),
            ("rear", ar, fyr, "C_rear", "slip_curve_rear"),
        )
    ):
        ax = fig.add_subplot(1, 2, i + 1)
        ax.plot(np.rad2deg(a[v]), f[v], ".", ms=2, alpha=0.4, label="samples")
        sc = _slip_curve(jnp.asarray(a), jnp.asarray(f), jnp.asarray(log.valid))
        cnt = np.asarray(sc["curve_count"]) > 0
        ax.plot(
            np.rad2deg(np.asarray(sc["curve_alpha"])[cnt]),
            np.asarray(sc["curve_fy"])[cnt],
            "-",
            lw=2,
            label="binned curve",
        )
        lin = v & (np.abs(ay) <= M.LINEAR_AY) & (np.abs(a) <= M.LINEAR_ALPHA)
        c = res.get("cornering_stiffness", {}).get(ck)
        if c is not None and lin.any():
            aa = np.linspace(a[lin].min(), a[lin].max(), 10)
            b0 = np.mean(f[lin]) - c * np.mean(a[lin])
            ax.plot(
                np.rad2deg(aa), b0 + c * aa, "k--", lw=2, label=f"linear range: C = {c:.0f} N/rad"
            )
        pk = res.get(sk)
        if pk is not None:
            s = np.sign(np.sum(f[v])) or 1.0
            ax.plot(
                np.rad2deg(s * pk["alpha_peak"]),
                s * pk["F_peak"],
                "rv",
                label=f"peak {pk['F_peak']:.0f} N",
            )
        ax.set_xlabel(f"{name} axle slip angle α [deg]")
        ax.set_ylabel(f"{name} axle F_y [N]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{title}: lateral slip curve (seed 001 5.2)")
    fig.tight_layout()
    return fig


def fig_yaw_response(log: Log, res: dict, title: str):
    """Yaw rate and the scaled steering input with the ISO 7401 times marked."""
    from matplotlib.figure import Figure

    t, r = np.asarray(log.t), np.asarray(log.r)
    sw = np.asarray(log.steer_wheel)
    sr = res["step_response"]
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot(1, 1, 1)
    gain = sr["gain"]
    ax.plot(t, r, label="yaw rate r [rad/s]")
    ax.plot(t, gain * sw, "--", label=f"steering x gain ({gain:.3f} 1/s)")
    r_ss = sr["r_ss"] * (np.sign(np.sum(sw)) or 1.0)  # r_ss is sign-normalised
    ax.axhline(r_ss, color="k", lw=0.8, ls=":", label="r_ss")
    t50 = sr["t_steer50"]
    for tt, lab, c in (
        (t50, "50 % steer", "g"),
        (t50 + sr["T_90"], f"T_90 = {sr['T_90']:.3f} s", "b"),
        (t50 + sr["T_peak"], f"T_peak = {sr['T_peak']:.3f} s", "r"),
    ):
        ax.axvline(tt, color=c, lw=1, label=lab)
    ax.set_xlabel("t [s]")
    ax.set_title(f"{title}: yaw-rate response, overshoot {100 * sr['overshoot']:.1f} %")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def fig_understeer(log: Log, car: Car, res: dict, title: str):
    """δ − L r/V against a_y, the linear range and the fitted gradient."""
    from matplotlib.figure import Figure

    v = np.asarray(log.valid) > 0
    ay = np.asarray(log.ay)
    vx = np.maximum(np.asarray(log.vx), 2.0)
    y = np.asarray(road_wheel_angle(log, car)) - float(car.wheelbase) * np.asarray(log.r) / vx
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(ay[v] / M.G, np.rad2deg(y[v]), ".", ms=2, alpha=0.5, label="samples")
    for name in ("understeer_gradient", "understeer_constant_radius", "understeer_constant_steer"):
        if name in res:
            k = res[name]["K"]
            lin = v & (np.abs(ay) <= M.LINEAR_AY) & (np.abs(ay) >= M.MIN_AY)
            if lin.any() and name == "understeer_gradient":
                b0 = np.mean(y[lin]) - k * np.mean(ay[lin])
                aa = np.linspace(ay[lin].min(), ay[lin].max(), 10)
                ax.plot(
                    aa / M.G,
                    np.rad2deg(b0 + k * aa),
                    "k--",
                    lw=2,
                    label=f"K = {res[name]['K_deg_per_g']:.2f} deg/g (linear range)",
                )
            else:
                ax.plot([], [], " ", label=f"{name}: K = {res[name]['K_deg_per_g']:.2f} deg/g")
    ax.axvspan(-M.LINEAR_AY / M.G, M.LINEAR_AY / M.G, color="g", alpha=0.08)
    ax.set_xlabel("a_y [g]")
    ax.set_ylabel("δ − L r/V [deg]")
    ax.set_title(f"{title}: understeer gradient (seed 001 eq. 3.9)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def figures_for(run: RunInput, car: Car, res: dict):
    """(file name, Figure) pairs for one run (res: plain-float criteria)."""
    out = []
    if "slip_curve_front" in res:
        out.append(("slip_curve.png", fig_slip_curve(run.log, car, res, run.name)))
    if "step_response" in res:
        out.append(("yaw_response.png", fig_yaw_response(run.log, res, run.name)))
    if any(k.startswith("understeer") for k in res):
        out.append(("understeer.png", fig_understeer(run.log, car, res, run.name)))
    return out


# --- the output directory -----------------------------------------------------------------------


def criteria_report(
    runs: Sequence[RunInput],
    out: str | os.PathLike,
    *,
    car: Car | None = None,
    force: bool = False,
    figures: bool = True,
    meta: dict | None = None,
) -> dict:
    """Evaluate, then write the report directory atomically (module docstring). Returns the
    JSON document."""
    import hashlib
    import json

    key = json.dumps([r.name for r in runs] + [meta or {}], sort_keys=True, default=str)
    rd = RunDir.staged(out, kind="criteria", job_hash=hashlib.sha256(key.encode()).hexdigest(),
                       force=force)  # fmt: skip
    with rd:
        car = Car.from_plant() if car is None else car
        rows = evaluate_all(runs, car)
        plain = [
            {
                c: {k: (v["value"] if v["value"] is not None else float("nan"))
                    for k, v in d.items()}  # fmt: skip
                for c, d in r["criteria"].items()
            }
            for r in rows
        ]
        figs = [figures_for(r, car, p) if figures else [] for r, p in zip(runs, plain,
                                                                          strict=True)]  # fmt: skip
        doc = {**(meta or {}), "units": dict(M.UNITS), "runs": rows}
        for r, f in zip(rows, figs, strict=True):
            r["figures"] = [f"figures/{r['name']}/{n}" for n, _ in f]
        rd.write_json("criteria.json", doc)
        rd.write_text("criteria.csv", table_csv(rows))
        for r, f in zip(rows, figs, strict=True):
            for n, fig in f:
                _save(fig, rd.file(Path("figures") / r["name"] / n))
    return doc
