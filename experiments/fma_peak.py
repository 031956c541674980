"""This machine's measured float32 FMA peak: a compiled microbenchmark, to set the closed loop's
achieved GFLOP/s against what the cores really do (issue 11's "≥ 10 % of this CPU's FLOP peak").

`experiments/profile_closed_loop.py`'s assumed peak (`cpu_peak_gflops`) is a formula: cores ×
clock × 2 FMA ports × SIMD lanes × 2. Its clock is what `lscpu` says (a VM often reports only
BogoMIPS, twice the base clock), not the clock the cores run at under load, which on a VM
with boost is higher; and it does not know whether the host gives each vCPU a whole core.
This script measures instead: a C kernel (generated here, compiled with the C compiler found
on PATH, `-O2 -ffp-contract=fast -march=native`) runs `CHAINS` independent chains of vector FMAs
(`a = a * m + c` on GCC/Clang vectors of 16, 32 and 64 bytes, which the compiler maps to the
widest registers the CPU has, splitting wider ones) on one thread per core, with m and c read
at run time so that nothing folds away. The best rate over the vector widths and `repeats`
runs is the measured peak. Every FMA counts 2 flop, as XLA's cost analysis counts a multiply
and an add. A check run with m = c = 1 returns the sum of the chains' final values, which is
exact in float32 for few iterations: `tests/test_bench_smoke.py` compares it with its closed
form, so the kernel runs as many iterations, chains and lanes as it counts.

On a shared VM the kernel measures what the cores give at the time: 279–433 GFLOP/s on
session 35's 2-core Zen 5 VM at different hours, against the formula's fixed 332. So set the
loop's rate against the peak measured in the same run (`profile_closed_loop.py` runs the
kernel just before it times the loop), not against a number from another hour.

Needs a C compiler (`CC`, else `cc`, `gcc` or `clang` on PATH); without one `measure` returns
None and says why. No part of the package uses it.

    python experiments/fma_peak.py [--threads N] [--seconds 0.5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

CHAINS = 12
"""Independent FMA chains per thread: more than FMA latency (4 cycles) × ports (2) on current
x86 cores, so the kernel is bound by FMA throughput, not by a chain's latency."""

VECTOR_BYTES = (16, 32, 64)
"""Vector sizes compiled and timed (SSE/NEON, AVX2, AVX-512 registers)."""

C_SOURCE = r"""
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef float vec __attribute__((vector_size(VBYTES)));
enum { LANES = VBYTES / 4 };
static long iters;
static float mul, add;
static double sums[256];

static void *work(void *arg) {
    long id = (long)arg;
    vec m = (vec){0} + mul, c = (vec){0} + add, a[CHAINS];
    for (int k = 0; k < CHAINS; k++) a[k] = (vec){0} + (float)k;
    for (long i = 0; i < iters; i++) {
#pragma GCC unroll 16
        for (int k = 0; k < CHAINS; k++) a[k] = a[k] * m + c;
    }
    double s = 0.0;
    for (int k = 0; k < CHAINS; k++)
        for (int l = 0; l < LANES; l++) s += a[k][l];
    sums[id] = s;
    return NULL;
}

int main(int argc, char **argv) {
    if (argc != 5) return 2;
    iters = atol(argv[1]);
    int threads = atoi(argv[2]);
    mul = (float)atof(argv[3]);
    add = (float)atof(argv[4]);
    if (threads < 1 || threads > 256 || iters < 1) return 2;
    pthread_t th[256];
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long i = 0; i < threads; i++)
        if (pthread_create(&th[i], NULL, work, (void *)i)) return 3;
    for (int i = 0; i < threads; i++) pthread_join(th[i], NULL);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double sec = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    printf("%ld %d %d %d %.9f %.17g\n", iters, threads, LANES, CHAINS, sec, sums[0]);
    return 0;
}
"""


def find_compiler() -> str | None:
    """The C compiler to use: `CC`, else the first of cc, gcc, clang on PATH."""
    cc = os.environ.get("CC")
    if cc and shutil.which(cc.split()[0]):
        return cc
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


def compiler_works(workdir: str, cc: str) -> bool:
    """Whether `cc` compiles and links a trivial threaded C program (its headers and libraries
    are there), so that a failure of `build` is the kernel's, not the toolchain's."""
    src = os.path.join(workdir, "probe.c")
    with open(src, "w") as fh:
        fh.write("#include <pthread.h>\n#include <stdio.h>\nint main(void) { return 0; }\n")
    p = subprocess.run([*cc.split(), "-pthread", src, "-o", os.path.join(workdir, "probe")],
                       capture_output=True, text=True)  # fmt: skip
    return p.returncode == 0


def build(workdir: str, vector_bytes: int, cc: str) -> str:
    """Compile the kernel for `vector_bytes`-byte vectors into `workdir`; returns the
    executable's path. Raises RuntimeError with the compiler's message where it fails."""
    src = os.path.join(workdir, "fma.c")
    with open(src, "w") as fh:
        fh.write(C_SOURCE)
    exe = os.path.join(workdir, f"fma{vector_bytes}")
    # -ffp-contract=fast: `a * m + c` as one FMA (GCC's default in GNU C, Clang's only within
    # a statement), so a compiler's default cannot halve the kernel's rate
    base = [*cc.split(), "-O2", "-ffp-contract=fast", "-pthread", f"-DVBYTES={vector_bytes}",
            f"-DCHAINS={CHAINS}"]  # fmt: skip
    err = ""
    for arch in (["-march=native"], []):  # some compilers (or CPUs) know no -march=native
        p = subprocess.run([*base, *arch, src, "-o", exe], capture_output=True, text=True)
        if p.returncode == 0:
            return exe
        err = p.stderr.strip() or f"exit status {p.returncode}, no message"
    raise RuntimeError(f"{cc} could not compile the FMA kernel: {err[-500:]}")


def run(exe: str, iters: int, threads: int, mul: float = 1.0, add: float = 1.0) -> dict:
    """Run a built kernel: {"gflops", "seconds", "flops", "lanes", "checksum"}; `checksum` is
    thread 0's sum of its chains' final values (`expected_checksum` for m = c = 1)."""
    out = subprocess.run([exe, str(iters), str(threads), repr(mul), repr(add)],
                         capture_output=True, text=True, check=True).stdout.split()
    n, t, lanes, chains = (int(v) for v in out[:4])
    sec, checksum = float(out[4]), float(out[5])
    flops = 2.0 * n * t * lanes * chains
    return {"gflops": flops / sec / 1e9 if sec > 0 else float("nan"), "seconds": sec,
            "flops": flops, "lanes": lanes, "checksum": checksum}  # fmt: skip


def expected_checksum(iters: int, lanes: int, chains: int = CHAINS) -> float:
    """The kernel's checksum with m = c = 1: chain k starts at k and adds 1 per iteration, so
    it ends at k + iters (exact in float32 while k + iters < 2**24), in each of `lanes` lanes."""
    return float(lanes * sum(k + iters for k in range(chains)))


def measure(threads: int | None = None, seconds: float = 0.5, repeats: int = 3) -> dict | None:
    """The measured fp32 FMA peak of `threads` threads (default: one per core this process may
    use), in GFLOP/s: the best of `repeats` runs of about `seconds` each, over the vector
    sizes of `VECTOR_BYTES`; also one thread's. None (and the reason on stderr) without a
    working C compiler."""
    if threads is None:
        from tvsjax._host import usable_cores

        threads = usable_cores()
    cc = find_compiler()
    if cc is None:
        print("fma_peak: no C compiler on PATH (set CC): no measured peak", file=sys.stderr)
        return None
    best: dict = {}
    with tempfile.TemporaryDirectory(prefix="tvsjax-fma-") as tmp:
        try:
            exes = {b: build(tmp, b, cc) for b in VECTOR_BYTES}
        except RuntimeError as exc:
            print(f"fma_peak: {exc}", file=sys.stderr)
            return None
        try:
            for b, exe in exes.items():
                probe = run(exe, 200_000, 1, 0.9999999, 1e-7)
                iters = max(1000, int(200_000 * seconds / max(probe["seconds"], 1e-6)))
                for label, t in (("all", threads), ("one", 1)):
                    rates = [run(exe, iters, t, 0.9999999, 1e-7)["gflops"]
                             for _ in range(repeats)]  # fmt: skip
                    best[label, b] = max(rates)
        except (subprocess.CalledProcessError, ValueError, IndexError) as exc:
            print(f"fma_peak: the FMA kernel did not run: {exc}", file=sys.stderr)
            return None
    all_b = max(VECTOR_BYTES, key=lambda b: best["all", b])
    return {
        "gflops": best["all", all_b],
        "threads": threads,
        "vector_bytes": all_b,
        "one_thread_gflops": max(best["one", b] for b in VECTOR_BYTES),
        "by_vector_bytes": {b: {"all_threads": best["all", b], "one_thread": best["one", b]}
                            for b in VECTOR_BYTES},  # fmt: skip
        "compiler": cc,
        "basis": f"measured: {CHAINS} FMA chains per thread on {threads} thread(s), best of "
        f"{repeats} runs of ~{seconds:g} s, {all_b}-byte vectors ({cc} -O2 -ffp-contract=fast, "
        "-march=native where the compiler takes it)",
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None, help="default: one per usable core")
    ap.add_argument("--seconds", type=float, default=0.5, help="length of each timed run")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.threads is not None and not 1 <= args.threads <= 256:
        ap.error(f"--threads must be between 1 and 256, got {args.threads}")
    if not args.seconds > 0 or args.repeats < 1:
        ap.error("--seconds must be positive and --repeats at least 1")
    rep = measure(args.threads, args.seconds, args.repeats)
    if rep is None:
        return 1
    for b, r in rep["by_vector_bytes"].items():
        print(f"{b:2d}-byte vectors: {r['all_threads']:8.1f} GFLOP/s on {rep['threads']} "
              f"thread(s), {r['one_thread']:8.1f} on one")  # fmt: skip
    print(f"measured peak {rep['gflops']:.1f} GFLOP/s ({rep['basis']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
