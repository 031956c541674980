"""kill -9 trials: start a CLI job, SIGKILL it mid-run, resume, compare.

For each job (`tune`, `sweep`) at a tiny size: one uninterrupted reference run (watched: the
units of work it commits, n_units, and the median time per unit), then `--trials` trials. Each
trial starts the same command in a fresh directory, draws a unit k uniformly in 1..n_units and
a fraction f in [0, 1), waits until the run has COMMITTED unit k (tune: `step` of
checkpoint.json, the tuner's commit point after every step; sweep: the finished parts listed
in manifest.json) and then f median unit times more, and sends SIGKILL there if the process is
still running and has not written its final output (result.json / the results table); a draw
that finds the job already finished is redrawn. So every counted kill lands after a checkpoint
exists and before the run finishes (for the tuner, k = n_units is a kill after the last step,
during the final evaluation). Each trial reports "killed at step (part) j of n_units", j being
what was committed right after the kill. Then the command runs again with `--resume` (as a
user would; if that is refused, the error is recorded and the command is re-run without
`--resume`, also as a user would) and the outputs are compared with the reference:

- tune: result.json (without the date in its provenance) and the final checkpoint.json
  (parameters, optimiser state, best step, history) must be identical as JSON values;
- sweep: the results table must be identical value by value (`sweep.read_table`) and as bytes.

Every process shares one persistent JAX compilation cache (in --out), so after the warm-up run
a trial's processes load their programs instead of compiling them; the cache never changes a
result. Writes trials.json (per trial: where the kill landed, every draw, how it was resumed,
identical or not, and the differing keys) and prints the counts; the exit status is 0 only if
every trial was killed mid-run AND resumed to identical outputs.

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


def _progress(job: str, out: Path) -> int:
    """Units of work the run in `out` has COMMITTED: tune, the step of checkpoint.json (the
    tuner's commit point, written atomically after every step); sweep, the finished parts
    listed in manifest.json (rewritten atomically after every part). 0 before the first."""
    name = "checkpoint.json" if job == "tune" else "manifest.json"
    try:
        doc = json.loads((out / name).read_text())
    except (OSError, ValueError):
        return 0
    if job == "tune":
        return int(doc.get("step", 0))
    return len(doc.get("parts", {}))


def _finished(job: str, out: Path) -> bool:
    """The run wrote its final output (result.json / the results table)."""
    return (out / "result.json").exists() if job == "tune" else any(out.glob("results.*"))


def _watch(proc, job: str, out: Path, until=None, poll: float = 0.01):
    """Poll `proc`'s run directory; returns (times at which each unit was first seen committed,
    whether `until(progress, t)` became true while the process was still running)."""
    t0 = time.time()
    seen: list[float] = []
    while True:
        k = _progress(job, out)
        while len(seen) < k:
            seen.append(time.time() - t0)
        if proc.poll() is not None:
            return seen, False
        if until is not None and until(k, time.time() - t0):
            return seen, True
        time.sleep(poll)


def _reference(job, spec, work, env, timeout):
    """The uninterrupted reference run, watched: (wall s, units, commit times)."""
    out = work / "reference"
    t0 = time.time()
    proc = subprocess.Popen(_command(job, spec, out, False), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    seen, _ = _watch(proc, job, out)
    _, err = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{job} reference failed:\n{err[-3000:]}")
    return time.time() - t0, _progress(job, out), seen


def _kill_once(job, spec, out, env, k, extra_s):
    """Start the job in `out`, wait until unit `k` is committed, then `extra_s` more seconds,
    and SIGKILL it there if it is still running and has not written its final output.
    Returns (killed, committed units right after the kill, seconds since start)."""
    if out.exists():
        shutil.rmtree(out)
    proc = subprocess.Popen(_command(job, spec, out, False), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t_reach = []

    def until(done, t):
        if done >= k and not t_reach:
            t_reach.append(t)
        return bool(t_reach) and t >= t_reach[0] + extra_s

    t0 = time.time()
    _, alive = _watch(proc, job, out, until)
    killed = False
    if alive and proc.poll() is None and not _finished(job, out):
        os.kill(proc.pid, signal.SIGKILL)
        killed = True
    proc.wait()
    return killed, _progress(job, out), time.time() - t0


def _log(msg: str) -> None:
    print(msg, flush=True)


def trials(job: str, n: int, root: Path, seed: int, timeout: float, log=_log) -> dict:
    """`n` trials of `job`; each is REALLY killed mid-run: after a random committed unit k of
    the reference's n_units (k = n_units for the tuner is after its last step, during the
    final evaluation and result files) plus a random fraction of a unit's time; a draw that
    finds the job already finished is redrawn (up to 5 times, then the trial counts as not
    killed)."""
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
    t_ref, n_units, seen = _reference(job, spec, work, env, timeout)
    if n_units < 1:
        raise RuntimeError(f"{job} reference committed no unit of work")
    steps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    unit_s = sorted(steps)[len(steps) // 2] if steps else 0.1
    ref = _outputs(job, work / "reference")
    log(f"{job} reference: {t_ref:.1f} s, {n_units} units committed, median {unit_s:.2f} s per "
        f"unit, first committed at {seen[0]:.1f} s")
    rng = random.Random(seed)
    rows = []
    for i in range(n):
        out = work / f"trial{i:03d}"
        tries = []
        killed = False
        for _attempt in range(5):
            k = rng.randint(1, n_units)
            extra = rng.uniform(0.0, 1.0) * unit_s
            killed, at, t_kill = _kill_once(job, spec, out, env, k, extra)
            tries.append({"target_unit": k, "extra_s": round(extra, 3), "killed": killed,
                          "committed_at_kill": at, "t_kill_s": round(t_kill, 2)})
            if killed:
                break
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
        last = tries[-1]
        row = {
            "trial": i,
            "killed_mid_run": killed and last["committed_at_kill"] >= 1,
            "killed_at_unit": last["committed_at_kill"],
            "units": n_units,
            "t_kill_s": last["t_kill_s"],
            "attempts": tries,
            "how": how,
            "note": note,
            "identical": not diff and how != "failed",
            "differs": diff,
        }
        rows.append(row)
        unit = "step" if job == "tune" else "part"
        where = (f"killed at {unit} {row['killed_at_unit']} of {n_units} ({row['t_kill_s']:.1f} s)"
                 if killed else f"NOT killed ({len(tries)} draws finished first)")
        log(f"{job} trial {i}: {where}, {how}, identical {row['identical']}"
            f"{' ' + note if note else ''}")
        if row["identical"]:
            shutil.rmtree(out, ignore_errors=True)
    return {
        "reference_wall_s": t_ref,
        "units": n_units,
        "unit": "committed tuner step (checkpoint.json)" if job == "tune"
        else "finished part (manifest.json)",
        "median_unit_s": unit_s,
        "trials": rows,
        "n": n,
        "identical": sum(r["identical"] for r in rows),
        "killed_mid_run": sum(r["killed_mid_run"] for r in rows),
        "identical_and_killed_mid_run": sum(r["identical"] and r["killed_mid_run"] for r in rows),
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
        print(f"{j}: {r['identical_and_killed_mid_run']}/{r['n']} killed mid-run and identical "
              f"({r['identical']} identical, {r['killed_mid_run']} killed mid-run; "
              f"{r['resumed']} resumed, {r['fresh_after_failed_resume']} re-run fresh after a "
              f"refused resume, {r['failed']} failed)")
    print(f"wrote {a.out / 'trials.json'}")
    ok = all(r["identical_and_killed_mid_run"] == r["n"] for r in report["jobs"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
