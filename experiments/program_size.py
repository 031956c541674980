"""How big the compiled closed-loop programs are, and which source lines make them big.

XLA's compile time grows with the program it compiles (docs/timings.md, session 19: no single
pass dominates), and XLA's CPU fusion copies cheap elementwise producers into every consumer,
so one line of Python can end up in dozens of fused loops. This script compiles one of the
package's two main programs with the CLI's XLA settings and counts the optimised HLO's
instructions (fused computations included, each instruction once per copy):

- `--program step` (default): the default tuning job's loss, value and gradient with respect
  to θ (`tvsjax.tuning.step._loss_and_grad_jit`) on its first `--batch` training scenarios
  (3: the default minibatch), the program behind the tuner's first step;
- `--program forward`: the closed loop (`simulate.simulate_batch`) on the default job's
  training set, as `tvsjax simulate` runs it.

It prints trace + lower and XLA compile times, then instructions by source file and by source
line (the innermost `tvsjax` frame outside `_numerics.py` of each instruction, read from the
HLO text's stack-frame tables as `experiments/profile_xla_ops.py` reads them; "?" for
instructions JAX made without one, such as fusion parameters), by loop (each while loop's body
with the fusions it calls, named by the line that runs the loop), and the lines whose
instructions are spread over the most fused computations: a line found in many fusions is
being copied into their consumers, and the fix is to compute its value once where XLA has to
store it (session 20: the validity check, 15 % of the tuner step, through the loop's flags).
Compile times vary by ±15 % between runs on the 2-core development VM; instruction counts do
not.

    python experiments/program_size.py [--program step|forward] [--batch 3] [--devices 2]
        [--top 25] [--out runs/program_size]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import importlib.util
import pathlib
import re
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent

_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$")
_INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%?([\w.\-]+) = .*?\s([a-z][\w\-]*)\(")
_CALLED = re.compile(r"(?:calls|body|condition|to_apply)=%?([\w.\-]+)")


def _sibling(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def computations(hlo_text: str):
    """(computations, callers) of an HLO module's text: computation name -> its instructions
    as (name, opcode), in order; called computation -> (calling computation, the instruction
    that calls it, its opcode: a fusion, a while loop's body or condition, a reduction's
    `to_apply`)."""
    comps: dict[str, list[tuple[str, str]]] = {}
    callers: dict[str, tuple[str, str, str]] = {}
    current = None
    for line in hlo_text.splitlines():
        if not line.startswith(" "):
            m = _COMPUTATION.match(line)
            current = m.group(1) if m else None
            if current is not None:
                comps[current] = []
            continue
        m = _INSTRUCTION.match(line)
        if m and current is not None:
            comps[current].append((m.group(1), m.group(2)))
            for called in _CALLED.findall(line):
                callers[called] = (current, m.group(1), m.group(2))
    return comps, callers


def loop_of(name: str, callers) -> str:
    """The computation that runs `name`'s instructions as its own: the entry computation or a
    while loop's body or condition (fusions and reductions belong to the one that calls them)."""
    while name in callers and callers[name][2] != "while":
        name = callers[name][0]
    return name


def size_tables(hlo_text: str, package: str = "tvsjax") -> dict:
    """Instruction counts of a compiled HLO text: `total`, `fusions` (fused computations),
    `by_file`, `by_line` (Counters of "file:line (function)" as `profile_xla_ops.source_of`
    gives it), `fusions_by_line` (Counter: in how many fused computations each line has
    instructions) and `by_loop` (Counter of "loop at <line>[, <phase>]" / "entry": each instruction
    counted in the loop body, or the entry computation, that runs it; the phase, as
    `profile_xla_ops.phase` names it from the loop's op path, tells a gradient's forward loop
    from its backward one)."""
    pxo = _sibling("profile_xla_ops")
    stacks, meta = pxo.hlo_stacks(hlo_text), pxo.hlo_metadata(hlo_text)
    comps, callers = computations(hlo_text)
    by_line, by_file, fusions_by_line, by_loop = (collections.Counter() for _ in range(4))
    total = 0
    for comp, instrs in comps.items():
        owner = loop_of(comp, callers)
        if owner in callers:
            instr = callers[owner][1]
            loop = f"loop at {pxo.source_of(stacks.get(instr, []), package)}"
            part = pxo.phase(meta.get(instr, ("", ""))[1])  # forward or backward in a gradient
            loop += f", {part}" if part != "other" else ""
        else:
            loop = "entry"
        lines_here = set()
        for name, _ in instrs:
            src = pxo.source_of(stacks.get(name, []), package)
            by_line[src] += 1
            by_file[src.split(":")[0]] += 1
            by_loop[loop] += 1
            lines_here.add(src)
            total += 1
        if comp.startswith("fused"):
            for src in lines_here:
                fusions_by_line[src] += 1
    return {"total": total, "fusions": sum(c.startswith("fused") for c in comps),
            "by_file": by_file, "by_line": by_line, "fusions_by_line": fusions_by_line,
            "by_loop": by_loop}


def _build(program: str, batch: int):
    """(jitted function, its arguments) for `--program`."""
    import jax

    from tvsjax import simulate
    from tvsjax.tuning import step as S

    call, job = _sibling("profile_xla_ops").tuner_call(batch)
    if program == "forward":  # as `tvsjax simulate` runs it: the patch coverage kept
        cfg = dataclasses.replace(job.sim_config, surface_patches=True)
        return jax.jit(lambda sc: simulate.simulate_batch(sc, cfg)), (job.scenarios,)
    return S._loss_and_grad_jit, call


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--program", choices=("step", "forward"), default="step")
    ap.add_argument("--batch", type=int, default=3, help="scenarios of --program step")
    ap.add_argument("--devices", type=int, default=2, help="CPU devices (the CLI: one per core)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", default="runs/program_size")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.devices < 1 or args.top < 1:
        print("program_size: --batch, --devices and --top must be >= 1", file=sys.stderr)
        return 2

    sys.path.insert(0, str(HERE.parent))
    from tvsjax.cli.xla import apply_cpu_devices, apply_xla_cpu_defaults

    apply_xla_cpu_defaults()
    apply_cpu_devices(args.devices)
    from tvsjax._io import write_json

    fn, call = _build(args.program, args.batch)
    t0 = time.perf_counter()
    lowered = fn.lower(*call)
    t_lower = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    hlo = getattr(compiled, "compiled", compiled).as_text()
    tables = size_tables(hlo)
    total = tables["total"]
    what = ("the default job's tuner loss and gradient, " f"{args.batch} scenarios"
            if args.program == "step" else "the default job's closed loop, training set")
    print(f"{what}, {args.devices} CPU device(s): trace + lower {t_lower:.1f} s, XLA compile "
          f"{t_compile:.1f} s; {total} HLO instructions, {tables['fusions']} fused computations")

    def show(title, counter, n, of_total=True):
        print(title)
        for key, v in counter.most_common(n):
            share = f"{100 * v / total:6.2f} %  " if of_total else ""
            print(f"  {v:7d}  {share}{key}")

    show("by file:", tables["by_file"], args.top)
    show("by loop (a loop body with its fusions; the entry computation outside every loop):",
         tables["by_loop"], args.top)
    show("by source line:", tables["by_line"], args.top)
    show("source lines in the most fused computations (copied into consumers):",
         tables["fusions_by_line"], args.top, of_total=False)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"program": args.program, "batch": args.batch, "devices": args.devices,
               "lower_s": round(t_lower, 2), "compile_s": round(t_compile, 2),
               "instructions": total, "fused_computations": tables["fusions"],
               **{k: dict(tables[k].most_common()) for k in
                  ("by_file", "by_loop", "by_line", "fusions_by_line")}}
    write_json(out / "summary.json", summary)
    print(f"wrote {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
