"""kill -9 trials: start a CLI job, SIGKILL it at a random moment, resume, compare.

For each job (`tune`, `sweep`) at a tiny size: one uninterrupted reference run (its wall time
T sets the kill window), then `--trials` trials, each of which starts the same command in a
fresh directory, sends SIGKILL after a uniformly random delay in [0.05·T, 0.95·T], then runs
the command again with `--resume` (as a user would; when the killed run left nothing to resume
the error is recorded and the command is re-run without `--resume`, also as a user would) and
compares the outputs with the reference:

- tune: result.json (without the date in its provenance) and the final checkpoint.json
  (parameters, optimiser state, best step, history) must be identical as JSON values;
- sweep: the results table must be identical value by value (`sweep.read_table`) and as bytes.

Every process shares one persistent JAX compilation cache (in --out), so after the reference
run a trial's processes load their programs instead of compiling them; the cache never changes
a result. Writes trials.json (per trial: delay, whether the kill landed before the job ended,
how it was resumed, identical or not, and the differing keys) and prints the counts.

    python3 experiments/kill_trials.py --trials 20 --out runs/kill_trials
    python3 experiments/kill_trials.py --smoke --out /tmp/kill      # 1 trial per job
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

TUNE_JOB = """
[tune]
steps = 6
batch_size = 2
eval_every = 2
learning_rate = 0.05
seed = 3
[simulation]
duration = 0.6
[[train]]
kind = "constant_velocity_turn"
speed = [10.0, 14.0]
steer_deg = 60.0
t_ramp = 0.1
ramp_time = 0.2
duration = 0.6
[[heldout]]
kind = "step_steer"
speed = 15.0
steer_deg = 30.0
t_step = 0.1
duration = 0.6
"""

SWEEP_SPEC = """
[sweep]
design = "sobol"
n = 16
seed = 3
chunk = 2
kpis = ["yaw_rms", "ay_peak", "beta_peak", "energy"]
format = "csv"
[[parameter]]
name = "plant.mu_road"
min = 0.5
max = 1.0
[[parameter]]
name = "controller.p_gain"
min = 5.0
max = 60.0
scale = "log"
[simulation]
duration = 0.6
[[scenario]]
kind = "step_steer"
speed = 12.0
steer_deg = 40.0
t_step = 0.1
duration = 0.6
"""


def _command(job: str, spec: Path, out: Path, resume: bool) -> list[str]:
    cmd = [sys.executable, "-m", "tvsjax", job, str(spec), "--out", str(out), "--no-progress"]
    if job == "tune":
        cmd.append("--no-validate")
    else:
        cmd.append("--no-figures")
    if resume:
        cmd.append("--resume")
    return cmd


def _env(cache: Path) -> dict:
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def _strip(doc):
    """JSON value without wall-clock fields (dates, seconds)."""
    if isinstance(doc, dict):
        return {
            k: _strip(v)
            for k, v in doc.items()
            if k not in ("date", "seconds", "timing", "timings", "wall_s", "created")
        }
    if isinstance(doc, list):
        return [_strip(v) for v in doc]
    return doc


def _outputs(job: str, out: Path):
    """What must be identical: {name: comparable value}; None for a missing file."""
    def load(name):
        p = out / name
        return _strip(json.loads(p.read_text())) if p.exists() else None

    if job == "tune":
        return {"result.json": load("result.json"), "checkpoint.json": load("checkpoint.json")}
    from tvsjax import sweep

    tables = sorted(out.glob("results.*"))
    if not tables:
        return {"table": None, "table_bytes": None}
    t = sweep.read_table(tables[0])
    return {
        "table": {k: [repr(x) for x in v.tolist()] for k, v in t.items()},
        "table_bytes": tables[0].read_bytes(),
    }


def _run(cmd, env, timeout):
    t0 = time.time()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    return p, time.time() - t0


def trials(job: str, n: int, root: Path, seed: int, timeout: float, log=print) -> dict:
    work = root / job
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    spec = work / ("job.toml" if job == "tune" else "spec.toml")
    spec.write_text(TUNE_JOB if job == "tune" else SWEEP_SPEC)
    env = _env(root / "jax_cache")
    # warm the cache, then time a reference run with warm caches
    p, _ = _run(_command(job, spec, work / "warmup", False), env, timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{job} warm-up failed:\n{p.stderr[-3000:]}")
    p, t_ref = _run(_command(job, spec, work / "reference", False), env, timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{job} reference failed:\n{p.stderr[-3000:]}")
    ref = _outputs(job, work / "reference")
    rng = random.Random(seed)
    rows = []
    for i in range(n):
        out = work / f"trial{i:03d}"
        delay = rng.uniform(0.05, 0.95) * t_ref
        proc = subprocess.Popen(
            _command(job, spec, out, False), env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(delay)
        killed = proc.poll() is None
        if killed:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        p, _ = _run(_command(job, spec, out, True), env, timeout)
        how = "resume"
        note = ""
        if p.returncode != 0:
            note = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"rc {p.returncode}"
            p, _ = _run(_command(job, spec, out, False), env, timeout)
            how = "fresh after failed resume"
            if p.returncode != 0:
                how = "failed"
                note += " | fresh: " + (p.stderr.strip().splitlines() or ["?"])[-1]
        got = _outputs(job, out)
        diff = [k for k in ref if got.get(k) != ref[k]]
        row = {
            "trial": i,
            "delay_s": round(delay, 3),
            "killed_before_end": killed,
            "how": how,
            "note": note,
            "identical": not diff and how != "failed",
            "differs": diff,
        }
        rows.append(row)
        log(f"{job} trial {i}: delay {delay:.1f}/{t_ref:.1f} s, killed {killed}, {how}, "
            f"identical {row['identical']}{' ' + note if note else ''}")
        if row["identical"]:
            shutil.rmtree(out, ignore_errors=True)
    return {
        "reference_wall_s": t_ref,
        "trials": rows,
        "n": n,
        "identical": sum(r["identical"] for r in rows),
        "killed_before_end": sum(r["killed_before_end"] for r in rows),
        "resumed": sum(r["how"] == "resume" for r in rows),
        "fresh_after_failed_resume": sum(r["how"] == "fresh after failed resume" for r in rows),
        "failed": sum(r["how"] == "failed" for r in rows),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="trials per job")
    ap.add_argument("--jobs", default="tune,sweep", help="comma-separated: tune, sweep")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=1800.0, help="per command [s]")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--smoke", action="store_true", help="1 trial per job")
    a = ap.parse_args(argv)
    n = 1 if a.smoke else a.trials
    jobs = [j.strip() for j in a.jobs.split(",") if j.strip()]
    bad = [j for j in jobs if j not in ("tune", "sweep")]
    if bad or n < 1:
        print(f"error: --jobs must name tune and/or sweep (got {bad}); --trials >= 1",
              file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    from tvsjax._io import write_json

    report = {"smoke": a.smoke, "seed": a.seed, "jobs": {}}
    for j in jobs:
        report["jobs"][j] = trials(j, n, a.out, a.seed, a.timeout)
        write_json(a.out / "trials.json", report)
    for j, r in report["jobs"].items():
        print(f"{j}: {r['identical']}/{r['n']} identical ({r['killed_before_end']} killed "
              f"before the end; {r['resumed']} resumed, {r['fresh_after_failed_resume']} "
              f"re-run fresh after a refused resume, {r['failed']} failed)")
    print(f"wrote {a.out / 'trials.json'}")
    ok = all(r["identical"] == r["n"] for r in report["jobs"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
