"""A persistent cache of traced and lowered programs, so that a repeated job skips Python tracing
and lowering as well as XLA's compile (issue 11: the tuner step's warm start).

JAX's persistent compilation cache (`tvsjax._progress.enable_compilation_cache`) stores XLA's
compiled executables, keyed by the lowered program; to find one, a process must first trace the
Python function and lower it to StableHLO, which for the tuner step (the closed loop unrolled
through its reverse pass) takes most of a warm start (docs/timings.md). `jit(fn, name)` wraps
`fn` like `equinox.filter_jit` (array leaves of the arguments are traced, every other leaf is
static) and, where the program cache is enabled, keeps the lowered program between processes
with `jax.export`: the first call traces `fn`, exports it and writes it to
`<directory>/<name>-<key>.jaxprog`; a later process with the same key deserialises it and calls
it (`jax.export.Exported.call`), and XLA's executable then comes from the compilation cache. The
outputs are the same arrays the plain `filter_jit` program returns (the same StableHLO is
compiled).

**Key** (`program_key`): the SHA-256 of the program name, the structure, shapes, dtypes and
weak types of the array arguments, the static leaves' `repr`, the source of every module of
this package, the versions of Python, jax, jaxlib, equinox and optax, the JAX configuration
that changes lowering (`_CONFIG`) and the devices (platform, kind, count). A program is
cached on disk only when every static leaf has a `repr` that names its value (no
``<... at 0x...>``); otherwise `jit` still works, through `filter_jit`.

**Enabling**: off unless an application entry point calls `enable(directory)` (the CLI does,
through `enable_compilation_cache`, in `<compilation cache>/tvsjax-programs`);
`PROGRAM_CACHE_ENV=0` keeps it off there. Everything that can go wrong with the cache (a
program `jax.export` cannot serialise, such as one with host callbacks; an output structure
that pickling does not keep, such as an equinox Module's; an unreadable or corrupt entry; a
directory that cannot be written) is reported once as a `RuntimeWarning` and
the call goes on without it (through `filter_jit`, or with the program exported in memory where
only writing the entry failed); errors of the traced function itself
(`tvsjax.UserError` and the rest) are raised as they are. Entries are written atomically
(temporary file and rename) and at most `KEEP` per program name are kept (the newest). An
entry holds the serialised `Exported` and the output structure (pickled: the cache is as
trusted as JAX's, whose entries are machine code).

`STATS` counts, per process and program name, programs traced for the cache, loaded from it,
written to it, and calls that fell back to `filter_jit`.
"""

from __future__ import annotations

import collections
import hashlib
import os
import pickle
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

PROGRAM_CACHE_ENV = "TVSJAX_PROGRAM_CACHE"
"""Environment variable: "0"/"off" keeps the program cache off where the entry point would
enable it (the compilation cache stays on)."""

SUBDIR = "tvsjax-programs"
"""The program cache's directory inside the compilation cache's (JAX's own cache files end in
``-cache`` and JAX manages only those)."""

SUFFIX = ".jaxprog"
KEEP = 16
"""Entries kept per program name (the newest by modification time)."""

_CONFIG = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
           "jax_numpy_rank_promotion", "jax_default_prng_impl", "jax_threefry_partitionable")
"""JAX configuration options that change how a function is traced or lowered."""

STATS: collections.Counter = collections.Counter()
"""Per process, keyed "<event>:<program name>": "traced" (exported), "loaded" (from disk),
"stored" (written), "fallback" (calls through `filter_jit` while the cache is on)."""

_DIR: Path | None = None
_MEMO: dict[Any, Any] = {}
_WARNED: set[str] = set()
_SOURCE_DIGEST: str | None = None


def enable(directory: str | os.PathLike) -> Path:
    """Keep exported programs in `directory` (created if missing). Application entry points
    only, like the compilation cache. Returns the directory."""
    global _DIR
    _DIR = Path(directory)
    _DIR.mkdir(parents=True, exist_ok=True)
    return _DIR


def disable() -> None:
    """Stop using the on-disk program cache (programs already loaded stay in memory)."""
    global _DIR
    _DIR = None


def directory() -> Path | None:
    """The program cache's directory, or None when it is off."""
    return _DIR


def clear_memo() -> None:
    """Forget the programs loaded or exported in this process (the next call of each reads the
    directory again); for tests, and after `jax.clear_caches()`."""
    _MEMO.clear()


def _warn_once(what: str, message: str) -> None:
    if what not in _WARNED:
        _WARNED.add(what)
        warnings.warn(f"tvsjax program cache: {message}", RuntimeWarning, stacklevel=3)


def _source_digest() -> str:
    """SHA-256 of every module of this package (path and bytes), computed once per process."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        root = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(p.relative_to(root).as_posix().encode())
            h.update(b"\0")
            h.update(p.read_bytes())
            h.update(b"\0")
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _versions() -> str:
    import jaxlib
    import optax

    return (f"python {sys.version_info[:3]} jax {jax.__version__} jaxlib {jaxlib.__version__} "
            f"equinox {eqx.__version__} optax {optax.__version__}")


def _environment() -> str:
    devices = jax.local_devices()
    config = " ".join(f"{k}={getattr(jax.config, k, None)!r}" for k in _CONFIG)
    return (f"{_versions()} | {config} | {devices[0].platform} {devices[0].device_kind} "
            f"x{len(devices)} | source {_source_digest()}")


def _aval(x) -> tuple:
    return (tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)))


def _split(args: tuple) -> tuple[list, Any, Any]:
    """Array leaves, their structure and the static rest (as `equinox.filter_jit` splits)."""
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    return leaves, treedef, static


def program_key(name: str, args: tuple) -> str | None:
    """The on-disk key of `name` called with `args` (see the module docstring), or None when a
    static leaf's `repr` does not name its value (such a call is not cached on disk)."""
    leaves, treedef, static = _split(args)
    static_leaves, static_def = jax.tree.flatten(static)
    text = repr(static_leaves) + str(static_def) + str(treedef)
    if " at 0x" in text:
        return None
    h = hashlib.sha256()
    for part in (name, str(treedef), repr([_aval(x) for x in leaves]), str(static_def),
                 repr(static_leaves), _environment()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


class _Program:
    """A loaded or freshly exported program: call it with the array leaves.

    On n > 1 devices (`tvsjax.devices`) an argument already split along its leading axis over
    them (`devices.along_batch`, as a program's batch-split output is) is passed as it is and
    every other is replicated (`devices.replicated`): one compiled program per such placement
    (a program called again with arguments placed as before compiles nothing). The outputs are
    replicated, or placed by `out_placement(out, n)` (`jit`)."""

    def __init__(self, exported, out_tree, out_static, out_placement=None):
        from tvsjax.devices import along_batch, replicated

        self.out_tree, self.out_static = out_tree, out_static
        self._exported, self._n, self._calls = exported, exported.nr_devices, {}
        if self._n == 1:
            return
        self._rep, self._along = replicated(self._n), along_batch(self._n)
        self._out = self._rep
        if out_placement is not None:
            out = self.finish([jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.out_avals])
            self._out = list(out_placement(out, self._n))
            if len(self._out) != len(exported.out_avals):
                raise ValueError(f"out_placement gave {len(self._out)} placements for "
                                 f"{len(exported.out_avals)} output arrays")

    def _call_for(self, leaves):
        """The jitted call of the program for arguments placed as `leaves` are."""
        key = None if self._n == 1 else tuple(getattr(x, "sharding", None) == self._along
                                              for x in leaves)
        call = self._calls.get(key)
        if call is None:
            if key is None:
                call = jax.jit(self._exported.call)
            else:
                call = jax.jit(self._exported.call, out_shardings=self._out,
                               in_shardings=[self._along if a else self._rep for a in key])
            self._calls[key] = call
        return call

    def __call__(self, leaves):
        return self.finish(self._call_for(leaves)(*leaves))

    def finish(self, out):
        """The function's output from the program's output leaves."""
        return eqx.combine(jax.tree.unflatten(self.out_tree, out), self.out_static)


def _export(fn: Callable, name: str, leaves, treedef, static) -> tuple[Any, Any, Any]:
    """Trace and lower `fn` at these argument avals with `jax.export`: (the `Exported`, the output
    structure of its array leaves, the output's static part)."""
    from jax import export

    box = {}

    def flat(*dyn_leaves):
        out = fn(*eqx.combine(jax.tree.unflatten(treedef, dyn_leaves), static))
        dyn, box["static"] = eqx.partition(out, eqx.is_array)
        out_leaves, box["tree"] = jax.tree.flatten(dyn)
        return out_leaves

    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype,
                                  weak_type=bool(getattr(x, "weak_type", False))) for x in leaves]
    exported = export.export(jax.jit(flat))(*specs)
    STATS[f"traced:{name}"] += 1
    return exported, box["tree"], box["static"]


def _load(path: Path, name: str, out_placement=None) -> _Program | None:
    from jax import export

    try:
        with open(path, "rb") as fh:
            record = pickle.load(fh)
        if record.get("format") != "tvsjax-program" or record.get("name") != name:
            raise ValueError("not a tvsjax program entry")
        exported = export.deserialize(bytearray(record["exported"]))
        program = _Program(exported, record["out_tree"], record["out_static"], out_placement)
    except Exception as exc:  # noqa: BLE001 - any unreadable entry is rebuilt
        _warn_once(f"load:{name}", f"cannot read {path} ({type(exc).__name__}: {exc}); "
                   "tracing the program again and replacing the entry")
        return None
    STATS[f"loaded:{name}"] += 1
    return program


def _store(path: Path, name: str, exported, out_tree, out_static) -> None:
    from tvsjax._io import atomic_write

    try:
        if pickle.loads(pickle.dumps(out_tree)) != out_tree:  # equinox Modules do not
            raise ValueError("the output structure does not survive pickling (return dicts, "
                             "tuples or lists of arrays, not equinox Modules)")
        record = {"format": "tvsjax-program", "version": 1, "name": name,
                  "exported": bytes(exported.serialize()), "out_tree": out_tree,
                  "out_static": out_static}
        with atomic_write(path, "wb") as fh:
            pickle.dump(record, fh, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:  # noqa: BLE001 - the run goes on without the entry
        _warn_once(f"store:{name}", f"cannot write {path} ({type(exc).__name__}: {exc}); "
                   "the next run traces and lowers the program again")
        return
    STATS[f"stored:{name}"] += 1
    _prune(path.parent, name)


def _prune(folder: Path, name: str) -> None:
    try:
        entries = sorted(folder.glob(f"{name}-*{SUFFIX}"), key=lambda p: p.stat().st_mtime,
                         reverse=True)
        for old in entries[KEEP:]:
            old.unlink(missing_ok=True)
    except OSError:
        pass


def jit(fn: Callable, name: str, out_placement: Callable | None = None) -> Callable:
    """`equinox.filter_jit(fn)` whose lowered program is kept in the program cache when it is
    enabled (module docstring). `name` names the program's entries (letters, digits, "-").

    The returned function also has `lower(*args)`: the program for these arguments traced (or
    loaded) and lowered; its `compile()` compiles it, and the next call with arguments of the
    same shapes, types and placements runs that executable. XLA's compile releases the GIL, so
    two programs can compile in threads while the caller goes on tracing (`tvsjax.tuning.step`).

    `out_placement(out, n)`, for a program on n > 1 devices: the placement (a
    `jax.sharding.Sharding`) of each array leaf of the output `out` (given with
    `jax.ShapeDtypeStruct` leaves), as a list in `jax.tree.leaves` order; default: every output
    replicated. A cached program's outputs are placed by it; `fn`'s own sharding constraints
    place `filter_jit`'s, so the two must agree (they change placement, never values)."""
    if not name or not all(c.isalnum() or c == "-" for c in name):
        raise ValueError(f"program name must be letters, digits and '-', got {name!r}")
    plain = eqx.filter_jit(fn)

    def program_for(args):
        """(the cached program or None for `filter_jit`, the array leaves)."""
        leaves, treedef, static = _split(args)
        static_leaves, static_def = jax.tree.flatten(static)
        try:
            memo_key = (name, treedef, tuple(_aval(x) for x in leaves), static_def,
                        tuple(static_leaves), jax.config.jax_enable_x64)
            hash(memo_key)
        except TypeError:  # an unhashable static leaf: filter_jit raises its own error
            return None, leaves
        program = _MEMO.get(memo_key)
        if program is None and memo_key not in _MEMO:
            program = _obtain(fn, name, args, leaves, treedef, static, out_placement)
            _MEMO[memo_key] = program
        if program is None:
            STATS[f"fallback:{name}"] += 1
        return program, leaves

    def call(*args):
        if _DIR is None:
            return plain(*args)
        program, leaves = program_for(args)
        return plain(*args) if program is None else program(leaves)

    def lower(*args):
        program = None if _DIR is None else program_for(args)[0]
        return plain.lower(*args) if program is None else _Lowered(program, args)

    call.__wrapped__ = fn
    call.__name__ = getattr(fn, "__name__", name)
    call.__doc__ = fn.__doc__
    call.lower = lower
    return call


class _Lowered:
    """A cached program lowered for one call (`jit(...).lower`)."""

    def __init__(self, program: _Program, args: tuple):
        self._program = program
        leaves = _split(args)[0]
        self._lowered = program._call_for(leaves).lower(*leaves)

    @property
    def out_info(self):
        """The output's structure, with `jax.ShapeDtypeStruct` array leaves."""
        return self._program.finish(self._lowered.out_info)

    def compile(self):
        """Compile it (XLA's compile releases the GIL); the next call with such arguments runs
        this executable."""
        return self._lowered.compile()


def remember(key: Any, build: Callable[[], Any]) -> Any:
    """`build()` once per `key` in this process, forgotten with the loaded programs
    (`clear_memo`): for callers that prepare programs of their own (the tuner step compiles its
    two programs in parallel once per shape), so that a test's `clear_memo` prepares them again
    like a new process."""
    key = ("remember", key)
    if key not in _MEMO:
        _MEMO[key] = build()
    return _MEMO[key]


def signature(args: tuple) -> str:
    """A short digest of the array shapes, dtypes and static values of `args` (as `jit` splits
    them): equal for calls that run the same compiled program, in this process and the next
    (static leaves are read by `repr`, as `program_key` reads them)."""
    leaves, treedef, static = _split(args)
    static_leaves, static_def = jax.tree.flatten(static)
    h = hashlib.sha256()
    for part in (str(treedef), repr([_aval(x) for x in leaves]), str(static_def),
                 repr(static_leaves), str(jax.config.jax_enable_x64)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _obtain(fn, name, args, leaves, treedef, static, out_placement) -> _Program | None:
    """The program for this call: from disk, else exported (and stored); None: use filter_jit."""
    from tvsjax._errors import UserError

    key = program_key(name, args)
    if key is None:
        _warn_once(f"key:{name}", f"{name}: a static argument has no stable repr; the "
                   "program is compiled without the program cache")
        return None
    path = _DIR / f"{name}-{key[:32]}{SUFFIX}"
    if path.exists():
        program = _load(path, name, out_placement)
        if program is not None:
            return program
    try:
        exported, out_tree, out_static = _export(fn, name, leaves, treedef, static)
        program = _Program(exported, out_tree, out_static, out_placement)
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - filter_jit raises the function's own errors
        _warn_once(f"export:{name}", f"{name} cannot be exported ({type(exc).__name__}: "
                   f"{exc}); compiling it without the program cache")
        return None
    _store(path, name, exported, out_tree, out_static)
    return program
