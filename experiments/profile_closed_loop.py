"""Profile of one closed-loop controller period, per car-step: FLOPs, bytes, time by stage.

A "car-step" is one controller period (15 ms) of one scenario: driver, controller (yaw
reference, PI, tire estimates, bounds, allocator), plant (`PlantParams.n_substeps` implicit
substeps) and the KPI share of the run. Each stage is jitted ALONE, vmapped over the batch, on
representative inputs (the state of a short closed-loop run of the benchmark's mixed manoeuvre
set, with the benchmark's settings: no scenario uses a road patch, so the loop and the plant
stages run without the patch coverage, as `tvsjax simulate` and the tuner do), and

- FLOPs and bytes come from XLA's cost analysis of that stage (one call, so no scan body is
  counted once for many trips): the plant step's count is the substep's (as the step's scan
  body runs it: from carried loads to the next substep's, `dynamics.SubstepLoads`) times
  `n_substeps` plus the step's own part (the first substep's loads and `dynamics.step_output`,
  counted alone), the KPIs' count is per run divided by the number of periods.
  The column "loop" says where a stage program still holds a `while` (checked in the HLO):
  the driver's and KPIs' `searchsorted` binary searches (~8 trips of a few compares, counted
  once: a negligible undercount). The whole loop's own cost analysis (which
  counts the scan body once, and the substep scan inside it once) is printed next to the
  honest total to show the size of that undercount.
- time: each stage runs 8 times inside a `lax.scan` (its inputs perturbed by the carry, so
  nothing is hoisted), median of `--repeats` such calls; the sum of the stages is compared
  with the full `simulate_batch` time per car-step (the difference is the loop's own
  overhead: NaN guard, flags, trace writes, and what fusion across stages saves).
- achieved GFLOP/s = FLOPs per car-step x car-steps/s of the full loop, against an assumed
  peak of the whole CPU: cores x clock x 2 FMA ports x SIMD lanes x 2 (read from `lscpu`,
  `cpu_peak_gflops`; `--peak-gflops` overrides), and against the peak of the cores the loop
  kept busy (the process's CPU time over the wall time of the timed calls: XLA's runtime
  spreads even one device's program over its thread pool). The full loop is timed on one
  device (the stages' device, for the comparison with their sum) and, where there are
  several, on all of them as `simulate_batch` runs by default (the issue's target: the whole
  CPU's peak). The script makes one CPU device per core with the `tvsjax` command's XLA code
  generation, as experiments/bench_closed_loop.py does (`--devices N` to choose).
- the measured peak (`experiments/fma_peak.py`, where a C compiler is found; `--no-measure-peak`
  skips it): a compiled kernel of independent vector FMAs on one thread per core, run before
  the loop is timed. The formula's clock is lscpu's (BogoMIPS / 2, the base clock, on a VM
  that reports no maximum), and the cores may run faster under load: on session 35's Zen 5
  VM the kernel reached 341-433 GFLOP/s against the formula's 332 (and 268-279 in a slow hour:
  it measures what the VM gives at the time, as the loop's own timing does). Each full-loop
  row gives its share of both; the larger peak gives the stricter share.

The machine is shared and noisy: compare only numbers from the same run.

    python experiments/profile_closed_loop.py [--batch 1024] [--duration 1.0] [--repeats 5]
        [--devices N] [--peak-gflops G] [--no-measure-peak] [--out runs/profile_closed_loop]
        [--smoke]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import re
import resource
import statistics
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from tvsjax import allocator as alloc
from tvsjax import controller as ctl
from tvsjax import driver as drv
from tvsjax import dynamics as dyn
from tvsjax import kpis, steering, tire
from tvsjax import simulate as sim
from tvsjax._io import write_json
from tvsjax._numerics import safe_norm
from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults
from tvsjax.kinematics import wheel_slip

HERE = pathlib.Path(__file__).resolve().parent


def _load(name):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def cpu_peak_gflops(lscpu: str | None = None) -> tuple[float, int, str]:
    """Assumed fp32 peak of the whole CPU from `lscpu`'s output (default: run it), in GFLOP/s,
    its core count, and why: cores x GHz x 2 FMA ports x lanes x 2 flop. Lanes: 16 with AVX-512
    where the cores execute 512-bit FMAs at full width, 8 with AVX2, and 8 on AMD's family 19h
    (Zen 4), whose AVX-512 runs each 512-bit operation as two 256-bit halves. The clock is
    lscpu's maximum where the VM reports one, else BogoMIPS / 2 (the base clock)."""
    txt = lscpu
    if txt is None:
        try:
            txt = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        except (OSError, subprocess.CalledProcessError):
            return float("nan"), os.cpu_count() or 1, "lscpu not available"
    flags = re.search(r"Flags:\s*(.*)", txt)
    flags = flags.group(1).split() if flags else []
    cores = int(re.search(r"^CPU\(s\):\s*(\d+)", txt, re.M).group(1))
    mhz = re.search(r"CPU max MHz:\s*([\d.]+)", txt)
    bogo = re.search(r"BogoMIPS:\s*([\d.]+)", txt)
    ghz = float(mhz.group(1)) / 1e3 if mhz else float(bogo.group(1)) / 2e3 if bogo else 2.0
    family = re.search(r"^CPU family:\s*(\d+)", txt, re.M)
    amd = re.search(r"^Vendor ID:\s*AuthenticAMD", txt, re.M) is not None
    zen4 = amd and family is not None and int(family.group(1)) == 0x19
    if "avx512f" in flags and not zen4:
        lanes, isa = 16, "AVX-512"
    elif "avx512f" in flags:
        lanes, isa = 8, "AVX-512 at 256 bits per operation (Zen 4)"
    else:
        lanes, isa = (8, "AVX2") if "avx2" in flags else (4, "SSE")
    peak = cores * ghz * 2 * lanes * 2
    why = (
        f"{cores} cores x {ghz:.2f} GHz (lscpu {'max MHz' if mhz else 'BogoMIPS/2'}) x 2 FMA "
        f"ports x {lanes} fp32 lanes ({isa}) x 2 flop/FMA"
    )
    return peak, cores, why


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, list):
        ca = ca[0] if ca else {}
    return {
        "flops": float(ca.get("flops", 0.0)),
        "transcendentals": float(ca.get("transcendentals", 0.0)),
        "bytes": float(ca.get("bytes accessed", 0.0)),
    }


def _has_loop(compiled) -> bool:
    return re.search(r"\bwhile\b", compiled.as_text()) is not None


def _time(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _time_and_busy(fn, args, repeats):
    """`_time`, and the cores the process kept busy meanwhile (its CPU time over the wall time
    of `_time`'s calls, all of them runs: the first call, which may compile, is made before)."""
    jax.block_until_ready(fn(*args))
    r0, w0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    t = _time(fn, args, repeats)
    r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - w0
    return t, (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / wall


def _stage(name, f, args, batch, repeats, scale=1.0, carried=None, iters=8):
    """Jit `f` (already vmapped), return its per-car-step cost and time (x `scale`).

    FLOPs and bytes: XLA's cost analysis of ONE call. Time: `iters` calls inside a `lax.scan`,
    as in the loop, with a scalar carry added to every float leaf of the `carried` arguments
    (default: all) and fed back from all outputs (x 0), so no call can be hoisted out of the
    scan and no output is dead code; the per-iteration time excludes dispatch overheads.
    """
    jf = jax.jit(f)
    compiled = jf.lower(*args).compile()
    c = _cost(compiled)
    carried = range(len(args)) if carried is None else carried

    def perturb(a, eps):
        return jax.tree.map(
            lambda x: x + eps.astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, a
        )

    def looped(*a):
        def body(eps, _):
            aa = [perturb(x, eps) if i in carried else x for i, x in enumerate(a)]
            out = f(*aa)
            used = [
                jnp.mean(x) for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating)
            ]
            return 0.0 * sum(used), None  # every output is used: nothing is dead code

        return jax.lax.scan(body, jnp.zeros(()), None, length=iters)[0]

    lc = jax.jit(looped).lower(*args).compile()
    t = _time(lc, args, repeats) / iters
    return {
        "stage": name,
        "flops": c["flops"] / batch * scale,
        "transcendentals": c["transcendentals"] / batch * scale,
        "bytes": c["bytes"] / batch * scale,
        "time_us": t / batch * scale * 1e6,
        "has_loop": _has_loop(compiled),
    }


def profile(batch: int, duration: float, repeats: int, loop_cost_analysis: bool = True,
            loop_devices=(None,), peak_gflops: float | None = None,
            measured_peak: dict | None = None):
    """The report (module docstring): every stage timed on one device, the full loop on each
    device count of `loop_devices` (1 = one device, None = all; the first is the one compared
    with the stages' sum), FLOP shares against `peak_gflops` (the whole CPU's; None: from
    lscpu, `cpu_peak_gflops`) and against `measured_peak` (`fma_peak.measure`'s report, or
    None)."""
    bench = _load("bench_closed_loop")
    sc = bench.scenario_batch(batch, duration)
    # the tuner's settings: no road patch coverage where no scenario uses a patch (none here)
    cfg = sim.patches_off_if_unused(sim.SimConfig(duration=duration), sc)
    patches = cfg.surface_patches
    period = float(sc.controller.period)
    n_periods = sim.n_periods(cfg, period)
    res = sim.simulate_batch(sc, cfg)  # the benchmark's compiled loop (shared jit cache)
    # the stages run on one device: their inputs there, not split as the loop's outputs are
    res = jax.device_put(res, jax.local_devices()[0])
    jax.block_until_ready(res)

    # representative inputs: the state at the end of the run
    ps = res.final_plant
    tr = res.trace
    last = lambda a: a[:, -1]  # noqa: E731
    steer_wheel = last(tr.steer_wheel)
    pedal, brake_p = last(tr.pedal), last(tr.brake_pressure)
    torque = last(tr.torque)
    t_now = jnp.full((batch,), duration)
    ds0 = jax.vmap(lambda _: drv.DriverState.initial())(jnp.arange(batch))
    cs0 = jax.vmap(lambda _: ctl.ControllerState.initial())(jnp.arange(batch))
    pp = sc.plant
    n_sub = int(pp.n_substeps)
    h = period / n_sub
    rows = []

    def driver_stage(dp, ds, m, t, ps):
        speed = safe_norm(ps.vx, ps.vy)
        return drv.step(dp, ds, m, t, ps.x, ps.y, ps.psi, speed, period)

    rows.append(
        _stage(
            "driver",
            jax.vmap(driver_stage),
            (sc.driver, ds0, sc.manoeuvre, t_now, ps),
            batch,
            repeats,
            carried=(1, 3, 4),
        )
    )

    def meas_of(ps, sw):
        return ctl.Measurement(
            vx=ps.vx, vy=ps.vy, r=ps.r, omega=ps.omega, ax=ps.ax, ay=ps.ay, steer_wheel=sw
        )

    def tire_estimates(cp, ps, sw):
        m = meas_of(ps, sw)
        theta_l, theta_r = steering.tire_angles(cp.steering, m.steer_wheel)
        z = jnp.zeros_like(theta_l)
        steer4 = jnp.stack([theta_l, theta_r, z, z])
        speed = safe_norm(m.vx, m.vy)
        fz = ctl.estimated_loads(cp, speed, m.ax, m.ay)
        sl = wheel_slip(cp.geometry, m.vx, m.vy, m.r, steer4, m.omega, cp.r_eff)
        _, fy = tire.tire_forces(cp.tire, fz, sl.alpha, sl.slip)
        fxm = tire.fx_max(cp.tire, fz, sl.alpha, cp.k_limit)
        return fy, fxm

    rows.append(
        _stage(
            "controller: tire estimates (Fy, Fx,max)",
            jax.vmap(tire_estimates),
            (sc.controller, ps, steer_wheel),
            batch,
            repeats,
            carried=(1, 2),
        )
    )

    def ctl_whole(cp, cs, ps, sw, d, bp):
        return ctl.step(cp, cs, meas_of(ps, sw), d, bp)

    ctl_args = (sc.controller, cs0, ps, steer_wheel, pedal, brake_p)
    prob = jax.jit(jax.vmap(ctl_whole))(*ctl_args)[1].problem  # this step's allocation problem
    acfg = alloc.AllocatorConfig()
    rows.append(
        _stage(
            "controller: allocator (solve)",
            jax.vmap(lambda pr: alloc.solve(pr, acfg)),
            (prob,),
            batch,
            repeats,
        )
    )

    whole = _stage(
        "controller (whole step)",
        jax.vmap(ctl_whole),
        ctl_args,
        batch,
        repeats,
        carried=(1, 2, 3, 4, 5),
    )

    # the wheel angles and their cos/sin are computed once per step (`dynamics.step`), outside
    # the substeps: here too (not carried, so invariant across the timing loop, as in a step)
    angles = jax.jit(jax.vmap(lambda p, sw: dyn.WheelAngles.of(
        steering.wheel_steer(p.steering, sw))))(pp, steer_wheel)  # fmt: skip

    # one substep as the step's scan body runs it: from the loads carried in (computed at the
    # end of the previous substep) to the new state and the next substep's loads
    # (`dynamics.SubstepLoads`)
    loads0 = jax.jit(jax.vmap(lambda p, st: dyn.substep_loads(p, st, patches)))(pp, ps)

    def sub(p, st, ang, tq, bp, loads):
        inp = dyn.PlantInput(steer=0.0, torque=tq, brake=bp)  # the steer enters through ang
        new, extra = dyn.substep(p, st, inp, ang, h, loads)
        return new, extra, dyn.substep_loads(p, new, patches)

    sub_row = _stage(
        f"plant: one substep (x{n_sub})",
        jax.vmap(sub),
        (pp, ps, angles, torque, brake_p, loads0),
        batch,
        repeats,
        scale=n_sub,
        carried=(1, 3, 4, 5),
    )

    # the step's own part outside its substep scan: the first substep's loads and the
    # end-of-step outputs (`dynamics.step_output`), on one substep's outputs
    def sub_out(p, st, ang, tq, bp):
        inp = dyn.PlantInput(steer=0.0, torque=tq, brake=bp)
        return (ang, *dyn.substep(p, st, inp, ang, h))

    w4, ps1, extra1 = jax.jit(jax.vmap(sub_out))(pp, ps, angles, torque, brake_p)

    def step_own(p, st, new, ex, w):
        return dyn.substep_loads(p, st, patches), dyn.step_output(p, st, new, ex, w, period)

    out_row = _stage(
        "plant: first substep's loads + end-of-step outputs",
        jax.vmap(step_own),
        (pp, ps, ps1, extra1, w4),
        batch,
        repeats,
        carried=(1, 2, 3, 4),
    )

    def plant_step(p, st, sw, tq, bp):
        inp = dyn.PlantInput(steer=sw, torque=tq, brake=bp)
        return dyn.step(p, st, inp, period, patches=patches)

    plant_row = _stage(
        "plant: whole step (timed; FLOPs of the substep scan counted once)",
        jax.vmap(plant_step),
        (pp, ps, steer_wheel, torque, brake_p),
        batch,
        repeats,
        carried=(1, 2, 3, 4),
    )

    def kpi_stage(tr, man, cp):
        return kpis.compute(
            tr, jnp.minimum(man.duration, n_periods * period), man.t_event, cp.geometry.wheelbase
        )

    kpi_row = _stage(
        "KPIs (per run / periods)",
        jax.vmap(kpi_stage),
        (tr, sc.manoeuvre, sc.controller),
        batch,
        repeats,
        scale=1.0 / n_periods,
        carried=(0,),
    )

    ctl_other = {
        "stage": "controller: rest (reference, PI, loads, bounds, problem)",
        **{
            k: whole[k] - rows[1][k] - rows[2][k]
            for k in ("flops", "transcendentals", "bytes", "time_us")
        },
        "has_loop": whole["has_loop"],
        "derived": "the whole controller step minus its tire estimates and allocator, each "
        "timed alone: within the timing noise its time can be negative",
    }
    rows.insert(3, ctl_other)
    # plant: FLOPs = n_substeps x substep + the end-of-step part, each counted alone (the
    # step's own cost analysis counts the substep scan body once, and XLA may hoist part of
    # the body out of the loop, so "step - substep" is not the end-of-step part); time = the
    # whole step timed (one call, as in the loop)
    plant = {
        "stage": f"plant: step = {n_sub} substeps + end-of-step outputs",
        **{k: sub_row[k] + out_row[k] for k in ("flops", "transcendentals", "bytes")},
        "time_us": plant_row["time_us"],
        "has_loop": sub_row["has_loop"],
    }
    rows += [plant, kpi_row]

    # the full loop as the benchmark runs it: on one device (the stages' device) and, where
    # there are several, on all of them (`loop_devices`; None = all)
    full = []
    for d in loop_devices:
        t_loop, busy = _time_and_busy(lambda s, d=d: sim.simulate_batch(s, cfg, devices=d),
                                      (sc,), max(1, repeats // 2))  # fmt: skip
        used = sim.batch_devices(batch, cfg, d)
        full.append((used, t_loop / (batch * n_periods) * 1e6, busy))
    loop_cost = {"flops": None}
    if loop_cost_analysis:  # a second compilation of the loop, for XLA's own (undercounted) FLOPs
        loop = jax.jit(lambda s: sim.simulate_batch(s, cfg))
        loop_cost = _cost(loop.lower(sc).compile())

    total = {k: sum(r[k] for r in rows) for k in ("flops", "transcendentals", "bytes", "time_us")}
    peak, cores, why = cpu_peak_gflops() if peak_gflops is None else (
        peak_gflops, os.cpu_count() or 1, "given (--peak-gflops)")  # fmt: skip
    measured = measured_peak["gflops"] if measured_peak else None
    loops = []
    for used, us, busy in full:
        rate = 1e6 / us
        achieved = total["flops"] * rate / 1e9
        # the peak of the CPU time the loop took (XLA's runtime spreads one device's program
        # over its thread pool, so one device keeps more than one core busy)
        peak_busy = peak * min(busy, cores) / cores
        loops.append({
            "devices": used,
            "time_us_per_car_step": us,
            "car_steps_per_s": rate,
            "achieved_gflops": achieved,
            "cores_busy": busy,
            "fraction_of_peak": achieved / peak if peak > 0 else None,  # None: no peak known
            "fraction_of_peak_of_busy_cores": achieved / peak_busy if peak_busy > 0 else None,
            "fraction_of_measured_peak": achieved / measured if measured else None,
        })  # fmt: skip
    best = max(loops, key=lambda r: r["devices"])
    return {
        "batch": batch,
        "duration_s": duration,
        "periods": n_periods,
        "n_substeps": n_sub,
        "stages": rows,
        "plant_substep_alone": sub_row,
        "plant_step_output_alone": out_row,
        "sum_of_stages": total,
        "full_loop": {
            **loops[0],
            "cost_analysis_flops_per_car_step_as_reported": None
            if loop_cost["flops"] is None
            else loop_cost["flops"] / (batch * n_periods),
            "note": "XLA counts each loop body once: the reported whole-program FLOPs are per "
            "ONE period and ONE substep; divide by batch x periods gives this tiny number",
        },
        "full_loop_by_devices": loops,
        "achieved_gflops": best["achieved_gflops"],
        "assumed_peak_gflops": peak,
        "cores": cores,
        "peak_basis": why,
        "measured_peak": measured_peak,
        "fraction_of_peak": best["fraction_of_peak"],
        "any_stage_has_loop": any(r["has_loop"] for r in rows),
    }


def print_table(rep):
    print(
        f"batch {rep['batch']}, {rep['periods']} periods, {rep['n_substeps']} substeps, "
        f"backend {jax.default_backend()}"
    )
    print(f"{'stage':66s} {'kFLOP':>8s} {'transc':>7s} {'kB':>8s} {'us':>8s} {'time %':>6s} loop")
    tot = rep["sum_of_stages"]
    for r in rep["stages"]:
        print(
            f"{r['stage']:66s} {r['flops'] / 1e3:8.2f} {r['transcendentals']:7.0f} "
            f"{r['bytes'] / 1e3:8.2f} {r['time_us']:8.3f} "
            f"{100 * r['time_us'] / tot['time_us']:6.1f} {'yes' if r['has_loop'] else ''}"
        )
    print(
        f"{'sum of stages':66s} {tot['flops'] / 1e3:8.2f} {tot['transcendentals']:7.0f} "
        f"{tot['bytes'] / 1e3:8.2f} {tot['time_us']:8.3f}"
    )
    for r in rep["stages"]:
        if r.get("derived"):
            print(f"  ({r['stage'].split(' (')[0]}: {r['derived']})")
    fl = rep["full_loop"]
    print(
        f"whole-loop cost analysis as reported "
        f"{(fl['cost_analysis_flops_per_car_step_as_reported'] or float('nan')) / 1e3:.3f} "
        f"kFLOP/car-step (XLA counts each loop body once); {rep['n_substeps']} substeps timed "
        f"alone {rep['plant_substep_alone']['time_us']:.3f} us"
    )
    print(f"assumed peak {rep['assumed_peak_gflops']:.0f} GFLOP/s ({rep['peak_basis']})")
    mp = rep["measured_peak"]
    print(f"measured peak {mp['gflops']:.0f} GFLOP/s ({mp['basis']})" if mp
          else "measured peak: not measured (no C compiler, or --no-measure-peak)")
    for r in rep["full_loop_by_devices"]:
        print(
            f"full loop on {r['devices']} device(s): {r['time_us_per_car_step']:.3f} us/car-step"
            f" = {r['car_steps_per_s']:.0f} car-steps/s, {r['cores_busy']:.2f} cores busy; "
            f"achieved {r['achieved_gflops']:.2f} GFLOP/s = "
            f"{100 * (r['fraction_of_peak'] or 0):.2f} % of the peak, "
            f"{100 * (r['fraction_of_peak_of_busy_cores'] or 0):.2f} % of the busy cores' peak"
            + (f", {100 * r['fraction_of_measured_peak']:.2f} % of the measured peak"
               if r["fraction_of_measured_peak"] else "")
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="runs/profile_closed_loop")
    ap.add_argument(
        "--devices", type=int, default=None,
        help="CPU devices to create, as the tvsjax command does (default: one per core); the "
        "full loop is timed on one device and on all of them",
    )  # fmt: skip
    ap.add_argument("--peak-gflops", type=float, default=None,
                    help="the whole CPU's fp32 peak to compare with (default: from lscpu)")
    ap.add_argument("--no-measure-peak", dest="measure_peak", action="store_false",
                    help="skip the measured FMA peak (experiments/fma_peak.py, which needs a C "
                    "compiler)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (the test suite runs this)")
    args = ap.parse_args(argv)
    if args.smoke:  # the shapes of bench_closed_loop.py --smoke (one compiled loop for both)
        args.batch, args.duration, args.repeats = 2, 0.3, 1
    # as the `tvsjax` command does, before JAX's first computation (no effect if JAX already
    # runs in this process, e.g. the test suite calling main())
    apply_xla_cpu_defaults()
    apply_cpu_devices(args.devices)
    # one device and all of them (the smoke run: all of them only, bench_closed_loop.py
    # --smoke's one compiled loop)
    loop_devices = (1, None) if jax.local_device_count() > 1 and not args.smoke else (None,)
    # the FMA kernel before any JAX work, while the machine runs nothing else of ours
    measured = None
    if args.measure_peak:
        measured = _load("fma_peak").measure(seconds=0.05 if args.smoke else 0.5,
                                             repeats=1 if args.smoke else 3)  # fmt: skip
    rep = profile(args.batch, args.duration, args.repeats, loop_cost_analysis=not args.smoke,
                  loop_devices=loop_devices, peak_gflops=args.peak_gflops,
                  measured_peak=measured)  # fmt: skip
    print_table(rep)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "profile_closed_loop.json"), rep)
    return rep


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
