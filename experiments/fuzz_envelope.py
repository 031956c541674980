"""Fuzz campaign over the documented envelope: many random scenarios plus gradients.

Draws `--n` cases from `tvsjax.envelope.ENVELOPE` (speed 0–30 m/s incl. standstill, steer
±120°, μ 0.2–1.5, mass ±20 %, pedal ±1, braking, split μ; seven manoeuvre kinds), runs them in
chunks of `--chunk` through ONE compiled program (closed loop + reverse-mode gradients of
`envelope.loss_terms` w.r.t. `envelope.GRAD_LEAVES`; the last chunk is padded with repeats of
its first case and the padding is dropped), audits every run (`envelope.audit`: finite states,
KPIs and gradients, consistent status) and writes a JSON summary: counts of non-finite values
and gradients, status counts, per-kind counts, timings, and the worst cases (every failing
case, else the largest |gradient| and largest KPIs) with their case rows, so that
`envelope.build([row], duration)` reproduces each one.

    python3 experiments/fuzz_envelope.py --n 100000 --chunk 256 --out runs/fuzz
    python3 experiments/fuzz_envelope.py --smoke --out /tmp/fuzz      # 16 cases, 0.6 s runs
    python3 experiments/fuzz_envelope.py --controller tvsjax --out runs/fuzz_tv  # tuner's start

Progress (chunk, cumulative counts) is printed and summary.json is rewritten (atomically)
after every chunk, so a campaign stopped by `--max-seconds` or killed reports the cases it
actually ran (`n_cases`, against `n_planned`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from tvsjax import envelope as env
from tvsjax import simulate as sim
from tvsjax._io import write_json
from tvsjax.controller import PRESETS


def _row(case) -> dict:
    d = {f: float(case[f]) for f in env.CASE_FIELDS}
    d["kind"] = env.KINDS[int(case["kind"])]
    d["seed"] = int(case["seed"])
    return d


def _num(x) -> float | None:
    """A JSON number, None for NaN/inf (which JSON cannot hold; they sort first)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _worst_first(t):
    return -np.inf if t[0] is None else -t[0]


def _flag_names(code: int) -> list[str]:
    names = [f.name for f in sim.Status if f.value and (code & f.value)]
    return names or ["OK"]


def _log(msg: str) -> None:
    print(msg, flush=True)


def run(n: int, chunk: int, duration: float, seed: int, worst: int = 10, log=_log,
        max_seconds: float | None = None, on_chunk=None, controller: str = "per22",
        first: int = 0, last: int | None = None) -> dict:
    """Run the campaign; stops early (at a chunk boundary) after `max_seconds`. `on_chunk`
    gets the summary so far after every chunk (the script writes it, so a killed or
    time-limited campaign still leaves its counts). `controller`: the preset every case runs
    (`controller.PRESETS`). `first`, `last`: run only cases first..last-1 of the seed's n cases
    (default all; to finish a campaign stopped early, or to split one over processes; case
    indices stay those of the whole campaign)."""
    last = n if last is None else last
    if not 0 <= first < last <= n:
        raise ValueError(f"need 0 <= first = {first} < last = {last} <= n = {n}")
    rng = np.random.default_rng(seed)
    cases = env.sample(rng, n)
    evaluate = env.make_evaluator(sim.SimConfig(duration=duration))
    props = ("finite_state", "finite_kpis", "finite_grads", "no_numerical", "status_consistent")
    fails = {p: 0 for p in props}
    status_counts: dict[str, int] = {}
    kind_fail = {k: 0 for k in env.KINDS}
    kind_n = {k: 0 for k in env.KINDS}
    failing = []
    top_grad = []  # (max |grad|, row)
    top_kpi = {k: [] for k in ("yaw_rms", "beta_peak", "torque_chatter")}
    t0 = time.time()
    t_first = None

    def padded(start):
        part = cases[start : min(start + chunk, last)]
        m = len(part)
        if m < chunk:  # pad to the compiled shape
            part = np.concatenate([part, np.repeat(part[:1], chunk - m)])
        return part, m

    starts = list(range(first, last, chunk))
    part, m = padded(first)
    pending = evaluate(env.build(part, duration, controller))  # dispatched asynchronously
    for j, start in enumerate(starts):
        res, grads = pending
        if j + 1 < len(starts):  # build (host) and dispatch the next chunk while this one runs
            nxt = padded(starts[j + 1])
            pending = evaluate(env.build(nxt[0], duration, controller))
        res = jax.tree.map(lambda a, m=m: np.asarray(a)[:m], res)
        grads = {k: np.asarray(v)[:m] for k, v in grads.items()}
        if t_first is None:
            t_first = time.time() - t0
        flags = env.audit(res, grads)
        status = np.asarray(res.status)
        for i in range(m):
            row = part[i]
            kind = env.KINDS[int(row["kind"])]
            kind_n[kind] += 1
            key = "|".join(_flag_names(int(status[i])))
            status_counts[key] = status_counts.get(key, 0) + 1
            bad = [p for p in props if not flags[p][i]]
            for p in bad:
                fails[p] += 1
            if bad:
                kind_fail[kind] += 1
                failing.append(
                    {"index": start + i, "failed": bad, "status": key, "case": _row(row)}
                )
        gmax = np.max(np.stack([np.abs(v.reshape(m, -1)).max(axis=1) for v in grads.values()]),
                      axis=0)
        for i in np.argsort(-np.nan_to_num(gmax, nan=np.inf))[:worst]:
            top_grad.append((_num(gmax[i]), start + int(i), _row(part[i])))
        top_grad = sorted(top_grad, key=_worst_first)[:worst]
        for k in top_kpi:
            v = res.kpis[k]
            for i in np.argsort(-np.nan_to_num(v, nan=np.inf))[:worst]:
                top_kpi[k].append((_num(v[i]), start + int(i), _row(part[i])))
            top_kpi[k] = sorted(top_kpi[k], key=_worst_first)[:worst]
        done = min(start + chunk, last)
        log(f"{done}/{n} cases, {time.time() - t0:.0f} s; failures {fails}")
        summary = _summary(locals(), t0)
        if on_chunk is not None:
            on_chunk(summary)
        if max_seconds is not None and time.time() - t0 > max_seconds and done < last:
            log(f"stopping after {done} cases: --max-seconds {max_seconds:g} reached")
            break
        if j + 1 < len(starts):
            part, m = nxt
    return summary


def _summary(v: dict, t0: float) -> dict:
    fails, n, chunk, duration, seed = v["fails"], v["n"], v["chunk"], v["duration"], v["seed"]
    status_counts, kind_n, kind_fail = v["status_counts"], v["kind_n"], v["kind_fail"]
    failing, top_grad, top_kpi, t_first = v["failing"], v["top_grad"], v["top_kpi"], v["t_first"]
    wall = time.time() - t0
    return {
        "n_cases": v["done"] - v["first"],
        "first_case": v["first"],
        "end_case": v["last"],
        "n_planned": n,
        "chunk": chunk,
        "duration_s": duration,
        "seed": seed,
        "controller": v["controller"],
        "envelope": {k: list(v) for k, v in env.ENVELOPE.items()},
        "kinds": list(env.KINDS),
        "grad_leaves": list(env.GRAD_LEAVES),
        "loss": env.loss_terms.__doc__.split("\n")[0],
        "non_finite": {
            "states": fails["finite_state"],
            "kpis": fails["finite_kpis"],
            "gradients": fails["finite_grads"],
        },
        "numerical_status": fails["no_numerical"],
        "status_inconsistent": fails["status_consistent"],
        "status_counts": dict(sorted(status_counts.items(), key=lambda t: -t[1])),
        "per_kind": {k: {"n": kind_n[k], "failing": kind_fail[k]} for k in env.KINDS},
        "failing_cases": failing[:200],
        "n_failing_cases": len(failing),
        "largest_gradient": [{"max_abs_grad": g, "index": i, "case": r} for g, i, r in top_grad],
        "largest_kpis": {
            k: [{"value": v, "index": i, "case": r} for v, i, r in top]
            for k, top in top_kpi.items()
        },
        "timing_s": {"total": wall, "first_chunk_incl_compile": t_first},
        "reproduce": "envelope.build([case], duration_s, controller) with the case row (kind by "
        "name -> index in kinds), then envelope.make_evaluator(SimConfig(duration=duration_s))",
        "machine": {"cpus": os.cpu_count(), "jax": jax.__version__,
                    "backend": jax.default_backend()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000, help="number of cases")
    ap.add_argument("--chunk", type=int, default=256, help="cases per compiled call")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated time per case [s]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="first case to run (finish a campaign "
                    "stopped by --max-seconds: cases START..N-1 of the same --n and --seed)")
    ap.add_argument("--end", type=int, help="run cases before this one only (default --n): split "
                    "a campaign over processes")
    ap.add_argument("--out", type=Path, required=True, help="directory for summary.json")
    ap.add_argument("--smoke", action="store_true", help="16 cases, chunk 8, 0.6 s")
    ap.add_argument("--controller", default="per22", choices=sorted(PRESETS),
                    help="controller preset every case runs (default per22)")
    ap.add_argument("--max-seconds", type=float, help="stop after this wall time (at a chunk "
                    "boundary); summary.json then reports the cases actually run")
    a = ap.parse_args(argv)
    if a.smoke:
        a.n, a.chunk, a.duration = 16, 8, 0.6
    if a.n < 1 or a.chunk < 1 or a.duration <= 0:
        print("error: --n, --chunk and --duration must be positive", file=sys.stderr)
        return 2
    end = a.n if a.end is None else a.end
    if not 0 <= a.start < end <= a.n:
        print(f"error: need 0 <= --start {a.start} < --end {end} <= --n {a.n}", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    args = sys.argv[1:] if argv is None else argv
    extra = {
        "smoke": bool(a.smoke),
        "command": " ".join(["python3", "experiments/fuzz_envelope.py", *args]),
    }

    def save(summary):
        write_json(a.out / "summary.json", {**summary, **extra})

    summary = run(a.n, a.chunk, a.duration, a.seed, max_seconds=a.max_seconds, on_chunk=save,
                  controller=a.controller, first=a.start, last=end)
    nf = summary["non_finite"]
    print(
        f"wrote {a.out / 'summary.json'}: {summary['n_cases']} cases, non-finite states "
        f"{nf['states']}, KPIs {nf['kpis']}, gradients {nf['gradients']}, NUMERICAL "
        f"{summary['numerical_status']}, inconsistent status {summary['status_inconsistent']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
