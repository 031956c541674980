"""Where the tuner's gradient (or the forward closed loop) spends its time, per XLA operation
of the compiled program.

`experiments/profile_gradient.py` times the closed loop's stages one by one; this script looks
inside the ONE program the tuner runs: the default job's loss, value and gradient with respect
to the tuned parameters θ (`tvsjax.tuning.step._loss_and_grad_jit`), on `--batch` scenarios
of `--duration` s (the default job's first training turns, repeated), on one CPU device. It
compiles the program once, runs it under `jax.profiler.trace` with XLA's per-thunk trace events
switched on (`--xla_cpu_enable_xprof_traceme`), reads the events back from the profile's XSpace
file and joins every executed thunk to its instruction in the compiled HLO text (its shape and
`op_name`, the JAX transformation path). Time is then summed

- by phase: `forward` (the primal loop, `jvp(...)` in the op path), `backward: recompute` (the
  rematerialised forward inside the reverse loop, `rematted_computation`), `backward:
  transpose` (the transposed operations) and `other` (outside the loops, or not matched);
- by op path (the JAX call path after the outer loops, to `--depth` components);
- by source line (the innermost `tvsjax` frame outside `_numerics.py` of the thunk's
  instruction, from the stack-frame tables of the HLO text, `hlo_stacks`; a fusion counts at
  its root instruction's line);
- by thunk (the largest single operations, with call counts);
- with `--vectorisation`, by whether LLVM vectorised each kernel XLA generated: the script
  has XLA dump the optimised LLVM IR of the program (`--xla_dump_to`, a temporary folder) and
  counts, in each kernel's function, the occurrences of a float vector type (`<8 x float>`,
  ...); a kernel without any ran as scalar code, one element at a time. Thunks that are not
  generated kernels (library calls: dots, sorts, copies, YNNPACK fusions) are counted apart.
  XLA:CPU's loop emitter runs one loop over all elements of a fusion whose operands all have
  its own shape and layout, which LLVM vectorises along the batch; it nests one loop per
  dimension where an operand differs (a per-car value broadcast along the wheels, an operand
  stored transposed, `{0,1}`) or where XLA split the fusion over threads
  (`outer_dimension_partitions` in the HLO), and LLVM then vectorises at most the innermost
  loop, one car's 4 wheels, or leaves it scalar (docs/timings.md, sessions 29 and 30: with the
  vmapped (batch, 4) arrays, the wheel-major (4, batch) layout is the faster one).

`--program forward` profiles the forward closed loop instead: `simulate.simulate_batch` on
`experiments/bench_closed_loop.py`'s mixed manoeuvre set of `--batch` scenarios × `--duration`
s, with its settings (no road patch coverage: no scenario uses a patch, as `tvsjax simulate`
and the tuner decide, `simulate.patches_off_if_unused`);
there is no reverse pass, so the phase `forward` marks only the plant's own forward-mode
tangents (`dynamics.linearise`) and the rest is `other`: read it by source line.

Shares are of the summed leaf thunks (loops and calls contain their bodies' events and are
left out). Profiling adds a fixed cost per thunk (the profiled execution takes about twice the
unprofiled run on the 2-core development VM, both printed), so many small operations are
over-weighted: read the shares as an upper bound for small thunks and compare only numbers
from one run. The XSpace file is read
with a minimal protobuf schema of the few `tsl/profiler/protobuf/xplane.proto` fields needed
here (event names and durations), so no profiler package is needed, only `protobuf`
(installed with the `test` extra's Ray; else `pip install protobuf`).

    python experiments/profile_xla_ops.py [--program step|forward] [--batch 1024]
        [--duration 1.0] [--depth 3] [--top 25] [--vectorisation] [--out runs/profile_xla_ops]
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import pathlib
import re
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent


def _xspace_class():
    """Message class for the XSpace fields read here (field numbers of xplane.proto)."""
    try:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    except ImportError as exc:  # not a tvsjax dependency (Ray, in the test extra, brings it)
        raise SystemExit("profile_xla_ops: needs the protobuf package to read the profile: "
                         "pip install protobuf") from exc

    T = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="tvsjax_xplane_min.proto",
                                             package="tvsjax_xmin", syntax="proto3")

    def message(name, fields):
        m = fdp.message_type.add(name=name)
        for fname, number, typ, label, type_name in fields:
            f = m.field.add(name=fname, number=number, type=typ, label=label)
            if type_name:
                f.type_name = ".tvsjax_xmin." + type_name

    one, rep = T.LABEL_OPTIONAL, T.LABEL_REPEATED
    message("XEvent", [("metadata_id", 1, T.TYPE_INT64, one, None),
                       ("duration_ps", 3, T.TYPE_INT64, one, None)])
    message("XLine", [("events", 4, T.TYPE_MESSAGE, rep, "XEvent")])
    message("XEventMetadata", [("id", 1, T.TYPE_INT64, one, None),
                               ("name", 2, T.TYPE_STRING, one, None)])
    message("MetadataEntry", [("key", 1, T.TYPE_INT64, one, None),
                              ("value", 2, T.TYPE_MESSAGE, one, "XEventMetadata")])
    message("XPlane", [("lines", 3, T.TYPE_MESSAGE, rep, "XLine"),
                       ("event_metadata", 4, T.TYPE_MESSAGE, rep, "MetadataEntry")])
    message("XSpace", [("planes", 1, T.TYPE_MESSAGE, rep, "XPlane")])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tvsjax_xmin.XSpace"))


def event_totals(xspace_path: str) -> tuple[collections.Counter, collections.Counter]:
    """(total duration [ps], count) of every trace event name in an XSpace file."""
    space = _xspace_class()()
    space.ParseFromString(pathlib.Path(xspace_path).read_bytes())
    total, count = collections.Counter(), collections.Counter()
    for plane in space.planes:
        names = {e.key: e.value.name for e in plane.event_metadata}
        for line in plane.lines:
            for ev in line.events:
                name = names.get(ev.metadata_id, "?")
                total[name] += ev.duration_ps
                count[name] += 1
    return total, count


_INSTR = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) .*?metadata=\{([^}]*)\}")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def hlo_metadata(hlo_text: str) -> dict[str, tuple[str, str]]:
    """instruction name -> (shape, op_name) of every instruction with metadata."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            name, shape, md = m.groups()
            op = _OP_NAME.search(md)
            out[name] = (shape, op.group(1) if op else "")
    return out


_TABLE = re.compile(r"^(\d+) (?:\"(.*)\"|\{(.*)\})$")
_FIELDS = re.compile(r"(\w+)=(\d+)")
_FRAME = re.compile(r"stack_frame_id=(\d+)")


def hlo_stacks(hlo_text: str) -> dict[str, list[tuple[str, str, int]]]:
    """instruction name -> its Python call stack, innermost first, as (file, function, line),
    from the stack-frame tables XLA prints at the top of the HLO text (FileNames,
    FunctionNames, FileLocations, StackFrames). A frame's printed `parent_frame_id` is its
    parent's id + 1 (0: none), checked in tests/test_experiments.py. Instructions without a
    frame are left out; a fusion carries its root instruction's frame."""
    tables: dict[str, dict[int, object]] = {}
    section = None
    for line in hlo_text.splitlines():
        s = line.strip()
        if s in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = tables.setdefault(s, {})
            continue
        m = _TABLE.match(s) if section is not None else None
        if not m:
            section = None if s else section
            if s.startswith(("%", "ENTRY", "ROOT")):
                break  # the tables come before the computations
            continue
        section[int(m.group(1))] = m.group(2) if m.group(2) is not None else dict(
            (k, int(v)) for k, v in _FIELDS.findall(m.group(3)))
    files, funcs = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locs, frames = tables.get("FileLocations", {}), tables.get("StackFrames", {})

    def stack(fid):
        out = []
        while fid in frames and len(out) < 256:
            loc = locs[frames[fid]["file_location_id"]]
            out.append((files[loc["file_name_id"]], funcs[loc["function_name_id"]], loc["line"]))
            fid = frames[fid]["parent_frame_id"] - 1
        return out

    result = {}
    for line in hlo_text.splitlines():
        m, f = _INSTR.match(line), _FRAME.search(line)
        if m and f:
            result[m.group(1)] = stack(int(f.group(1)))
    return result


_DEFINE = re.compile(r'^define [^@]*@"?([\w.\-]+)"?\(')
_FLOAT_VECTOR = re.compile(r"<\d+ x (?:half|bfloat|float|double)>")


def kernel_vector_types(ir_text: str) -> dict[str, int]:
    """function name -> how many times a float vector type (`<8 x float>`, ...) occurs in its
    body, for every function defined in an LLVM IR text (XLA:CPU's `*.ir-with-opt.ll` dumps,
    one function per generated kernel, named as the kernel's thunk): 0 = scalar code."""
    out, name, count = {}, None, 0
    for line in ir_text.splitlines():
        m = _DEFINE.match(line)
        if m:
            name, count = m.group(1), 0
        elif name is not None:
            if line.startswith("}"):
                out[name], name = count, None
            else:
                count += len(_FLOAT_VECTOR.findall(line))
    return out


def source_of(stack: list[tuple[str, str, int]], package: str = "tvsjax") -> str:
    """"file:line (function)" of the innermost frame in `package`, outside its `_numerics.py`
    (whose safe helpers would otherwise take every division), relative to the package; "?"
    without one."""
    for file, func, line in stack:
        parts = pathlib.PurePath(file).parts
        if package in parts and not file.endswith("_numerics.py"):
            rel = "/".join(parts[len(parts) - parts[::-1].index(package):])
            return f"{rel}:{line} ({func})"
    return "?"


def phase(op_name: str) -> str:
    if "rematted_computation" in op_name:
        return "backward: recompute"
    if "transpose(" in op_name:
        return "backward: transpose"
    if "jvp(" in op_name:
        return "forward"
    return "other"


def op_path(op_name: str, depth: int) -> str:
    """The op path after the loops' wrappers (while/body, closed_call, vmap, checkpoint)."""
    skip = {"while", "body", "closed_call", "vmap()", "checkpoint", "rematted_computation"}
    parts = [p for p in op_name.split("/")[1:] if p not in skip and not p.startswith(
        ("jvp(", "transpose("))]
    return "/".join(parts[:depth]) or "(loop)"


def tuner_call(batch: int, duration: float | None = None):
    """(arguments of `tvsjax.tuning.step._loss_and_grad_jit`, the job) for the default tuning
    job's loss and gradient on `batch` of its training scenarios (repeated in order), with every
    simulated duration cut to `duration` [s] (None: the job's own), and the job's simulation
    settings as the tuner uses them (`simulate.patches_off_if_unused` over its training and
    held-out sets). Raises `UserError` for a duration that ends before a turn's events."""
    import tomllib

    import jax
    import jax.numpy as jnp
    import numpy as np

    from tvsjax import simulate, tune
    from tvsjax.tuning import step as S

    doc = tomllib.loads(tune.DEFAULT_TOML)
    if duration is not None:
        doc["simulation"]["duration"] = duration
        for part in ("train", "heldout"):
            for turn in doc[part]:
                turn["duration"] = min(turn.get("duration", duration), duration)
    spec = tune.parse_spec(doc)
    job = tune._config.build_job(spec.train)
    held = tune._config.build_job(spec.heldout)
    # the tuner's settings (tvsjax.tuning.loop): no patch coverage where no scenario uses one
    job = job._replace(sim_config=simulate.patches_off_if_unused(
        job.sim_config, job.scenarios, held.scenarios))
    objective, robust = S._static(spec)
    theta = tune.init_theta(spec.names, jax.tree.map(lambda a: a[0], job.scenarios.controller))
    idx = np.arange(batch) % int(job.scenarios.seed.shape[0])
    scenarios = tune.take(job.scenarios, list(idx))
    return (theta, scenarios, jnp.ones(batch), jnp.asarray(1.0), job.sim_config, objective,
            robust), job


def forward_call(batch: int, duration: float):
    """(jitted `simulate.simulate_batch` on one device, its scenario batch) for `--program
    forward`: `experiments/bench_closed_loop.py`'s manoeuvre set and settings."""
    import jax

    from tvsjax import simulate

    bench = _sibling("bench_closed_loop")
    sc = bench.scenario_batch(batch, duration)
    cfg = simulate.patches_off_if_unused(simulate.SimConfig(duration=duration), sc)
    return jax.jit(lambda sc: simulate.simulate_batch(sc, cfg, devices=1)), (sc,)


def _sibling(name: str):
    """Another script of this folder, imported as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--program", choices=("step", "forward"), default="step",
                    help="the tuner's loss and gradient (default) or the forward closed loop")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--depth", type=int, default=3, help="op path components to group by")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--vectorisation", action="store_true",
                    help="also sum the time by whether LLVM vectorised each generated kernel "
                         "(dumps the program's LLVM IR to a temporary folder)")
    ap.add_argument("--out", default="runs/profile_xla_ops")
    args = ap.parse_args(argv)
    if args.batch < 1 or not args.duration > 0:
        print("profile_xla_ops: --batch must be >= 1 and --duration > 0", file=sys.stderr)
        return 2

    sys.path.insert(0, str(HERE.parent))
    from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults

    apply_xla_cpu_defaults()
    apply_cpu_devices(1)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_xprof_traceme=true").strip()
    dump = tempfile.TemporaryDirectory() if args.vectorisation else None
    if dump is not None:  # every module's HLO and IR (the program's is picked by its name)
        os.environ["XLA_FLAGS"] += f" --xla_dump_to={dump.name}"
    import jax

    from tvsjax._errors import UserError
    from tvsjax._io import write_json
    from tvsjax.tuning import step as S

    try:
        if args.program == "forward":
            fn, call = forward_call(args.batch, args.duration)
        else:
            fn, (call, _) = S._loss_and_grad_jit, tuner_call(args.batch, args.duration)
    except UserError as exc:  # e.g. a duration that ends before a turn's events
        print(f"profile_xla_ops: --duration {args.duration}: {exc}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    lowered = fn.lower(*call)
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    hlo = getattr(compiled, "compiled", compiled).as_text()
    jax.block_until_ready(compiled(*call))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*call))
    t_run = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with jax.profiler.trace(tmp):
            jax.block_until_ready(compiled(*call))
        t_profiled = time.perf_counter() - t0
        files = glob.glob(os.path.join(tmp, "plugins", "profile", "*", "*.xplane.pb"))
        if not files:
            print("profile_xla_ops: the profiler wrote no XSpace file", file=sys.stderr)
            return 1
        total, count = event_totals(files[0])

    meta = hlo_metadata(hlo)
    stacks = hlo_stacks(hlo)
    vector_types = {}
    if dump is not None:
        module = re.match(r"HloModule (\S+?),? ", hlo).group(1)
        for path in glob.glob(os.path.join(dump.name, f"module_*.{module}.*ir-with-opt.ll")):
            vector_types.update(kernel_vector_types(pathlib.Path(path).read_text()))
        dump.cleanup()
    # leaf thunks only: a loop's or call's event contains the events of its body
    containers = ("while", "conditional", "call", "ThunkExecutor", "$")
    thunks = {k: v for k, v in total.items() if k in meta and not k.startswith(containers)}
    unmatched = sum(v for k, v in total.items() if k not in meta and not k.startswith(
        containers))
    executed = total.get("ThunkExecutor::Execute (wait for completion)", 0) / 1e12
    whole = sum(thunks.values()) + unmatched
    by_phase, by_path, by_source = (collections.Counter() for _ in range(3))
    for name, ps in thunks.items():
        op = meta[name][1]
        by_phase[phase(op)] += ps
        by_path[(phase(op), op_path(op, args.depth))] += ps
        by_source[(phase(op), source_of(stacks.get(name, [])))] += ps
    by_phase["other"] += unmatched

    def pct(ps):
        return round(100.0 * ps / whole, 2) if whole else 0.0

    what = "forward closed loop" if args.program == "forward" else "tuning loss value+gradient"
    print(f"{what}, {args.batch} x {args.duration} s, one CPU device: "
          f"compile {t_compile:.1f} s, run {t_run:.2f} s, profiled run {executed:.2f} s "
          f"({t_profiled:.1f} s with the profile's collection), "
          f"{sum(count[k] for k in thunks)} thunk events ({pct(unmatched)} % not matched)")
    print("\nby phase:")
    for k, v in by_phase.most_common():
        print(f"  {pct(v):6.2f} %  {k}")
    print(f"\nby op path (depth {args.depth}):")
    for (ph, path), v in by_path.most_common(args.top):
        print(f"  {pct(v):6.2f} %  {ph:22s} {path}")
    print("\nby source line (a fusion counts at its root instruction's line):")
    for (ph, src), v in by_source.most_common(args.top):
        print(f"  {pct(v):6.2f} %  {ph:22s} {src}")
    print("\nlargest thunks:")
    rows = sorted(thunks.items(), key=lambda kv: -kv[1])[: args.top]
    for name, ps in rows:
        shape, op = meta[name]
        print(f"  {pct(ps):6.2f} %  {count[name]:7d} x {ps / count[name] / 1e6:8.2f} us  "
              f"{name} {shape}  [{phase(op)}] {op_path(op, args.depth)}  "
              f"{source_of(stacks.get(name, []))}")
    by_vector = collections.Counter()
    if vector_types:
        for name, ps in thunks.items():
            kind = ("other thunks (not generated kernels: library calls, copies)"
                    if name not in vector_types else
                    "vectorised kernels" if vector_types[name] else "scalar kernels")
            by_vector[kind] += ps
        by_vector["other thunks (not generated kernels: library calls, copies)"] += unmatched
        print("\nby vectorisation (LLVM's code for each generated kernel):")
        for k, v in by_vector.most_common():
            print(f"  {pct(v):6.2f} %  {k}")
        print("largest scalar kernels:")
        scalar = [(n, ps) for n, ps in thunks.items() if vector_types.get(n, 1) == 0]
        for name, ps in sorted(scalar, key=lambda kv: -kv[1])[: args.top]:
            print(f"  {pct(ps):6.2f} %  {count[name]:7d} x  {name} {meta[name][0]}  "
                  f"{source_of(stacks.get(name, []))}")
    out = pathlib.Path(args.out)
    write_json(out / "summary.json", {
        "program": args.program, "batch": args.batch, "duration_s": args.duration, "devices": 1,
        "compile_s": t_compile, "run_s": t_run, "profiled_run_s": executed,
        "profiled_with_collection_s": t_profiled,
        "unmatched_percent": pct(unmatched),
        "by_phase_percent": {k: pct(v) for k, v in by_phase.items()},
        "by_op_path_percent": [{"phase": ph, "path": path, "percent": pct(v)}
                               for (ph, path), v in by_path.most_common(200)],
        "by_source_percent": [{"phase": ph, "source": src, "percent": pct(v)}
                              for (ph, src), v in by_source.most_common(200)],
        "thunks": [{"name": n, "shape": meta[n][0], "op_name": meta[n][1], "calls": count[n],
                    "source": source_of(stacks.get(n, [])), "percent": pct(ps),
                    "vector_types": vector_types.get(n)}
                   for n, ps in rows],
        "by_vectorisation_percent": {k: pct(v) for k, v in by_vector.items()},
    })
    print(f"\nwrote {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
