"""The one run-directory protocol of every job (simulate, tune, sweep, tire synth/fit).

A run directory holds everything one job wrote, and a `manifest.json` saying what it is:

```json
{"format": "tvsjax-run", "format_version": 1, "kind": "sweep", "job_hash": "…",
 "created": "2026-12-16T15:00:00+00:00", "finished": "…" | null, "provenance": {…}, …}
```

Opening a run directory decides, BEFORE any computation, what happens to what is there:

- `mode="new"`: the directory must not exist or be empty (`RunDirExists` otherwise, with
  `resumable` set when it holds the same job, so the caller can offer to resume it);
- `mode="resume"`: the directory must hold a run of the same kind and job hash
  (`NothingToResume`, `RunDirMismatch`);
- `mode="force"`: the directory is replaced as a whole (a path that is a file is refused:
  `NotARunDir`).

Two ways of writing:

- `RunDir.open(...)`: files are written in place, one atomic file at a time (`tvsjax._io`), so
  an interrupted job leaves finished files and a manifest that says it is not finished; this is
  what resumable jobs (tune, sweep) use.
- `RunDir.staged(...)`: the directory is assembled under a temporary name next to its target
  and renamed into place by `commit()` (replacing the old one under `mode="force"`), so a
  reader never sees a half-written run; a failure removes the temporary directory. This is
  what one-shot jobs (simulate, tire synth/fit) use.

Errors are `tvsjax.UserError` subclasses that speak in library terms (a directory, a mode);
the command line maps them to its flags (`tvsjax.cli`). Nothing here touches global state.

Layer: the protocol sits with the foundation modules (it imports only `_errors`, `_io` and
`_version`), below the studies, because resumable studies (sweeps, tuning) write their run
directory as they go; the application layer and the command line use it too.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Literal

from tvsjax._errors import UserError
from tvsjax._io import save_figure, write_json, write_text
from tvsjax._version import __version__

__all__ = [
    "MANIFEST",
    "NotARunDir",
    "NothingToResume",
    "RunDir",
    "RunDirError",
    "RunDirExists",
    "RunDirMismatch",
    "RunDirNotWritable",
    "git_commit",
    "provenance",
    "read_manifest",
]

MANIFEST = "manifest.json"
"""File name of the manifest in every run directory."""
FORMAT = "tvsjax-run"
FORMAT_VERSION = 1

Mode = Literal["new", "resume", "force"]
MODES = ("new", "resume", "force")


class RunDirError(UserError):
    """A run directory cannot be used as asked; `path` is the directory."""

    def __init__(self, path: Path, message: str):
        super().__init__(message)
        self.path = Path(path)


class RunDirExists(RunDirError):
    """The directory already holds results; `resumable`: they are of the same job (so it can
    be resumed), `kind`: what kind of run it is (None if it is not a run directory)."""

    def __init__(self, path: Path, message: str, *, resumable: bool, kind: str | None):
        super().__init__(path, message)
        self.resumable = resumable
        self.kind = kind


class RunDirMismatch(RunDirError):
    """Resume asked for, but the directory holds another job (or another kind of run)."""


class NothingToResume(RunDirError):
    """Resume asked for, but there is no run (no directory, or no manifest) to resume."""


class NotARunDir(RunDirError):
    """The path is a file, or a non-empty directory that no tvsjax job wrote."""


class RunDirNotWritable(RunDirError):
    """The directory (or its parent) cannot be created or written."""


def git_commit(path: str | os.PathLike | None = None) -> str | None:
    """The git commit of the checkout holding `path` (default: this package's source), or None
    outside a git checkout."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and len(commit) == 40 else None


def provenance() -> dict[str, Any]:
    """Package version, git commit of the package source, JAX version and backend, and the
    time, as written into every manifest."""
    import jax

    return {
        "tvsjax_version": __version__,
        "git_commit": git_commit(),
        "jax_version": jax.__version__,
        "jax_backend": jax.default_backend(),
        "created": _now(),
    }


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def read_manifest(path: str | os.PathLike) -> dict[str, Any] | None:
    """The manifest of run directory `path`, or None if it has none (or it is unreadable or not
    a tvsjax manifest)."""
    f = Path(path) / MANIFEST
    try:
        m = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return m if isinstance(m, dict) and "kind" in m and "job_hash" in m else None


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _check_parent_writable(path: Path) -> None:
    parent = path.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        msg = f"{path}: cannot create its parent directory ({exc})"
        raise RunDirNotWritable(path, msg) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirNotWritable(path, f"{path}: its parent directory {parent} is not writable")


def _inspect(path: Path, kind: str, job_hash: str, mode: Mode) -> dict[str, Any] | None:
    """Validate `path` for `mode`; returns the existing manifest when resuming."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if path.exists() and not path.is_dir():
        raise NotARunDir(path, f"{path}: exists and is not a directory")
    manifest = read_manifest(path) if path.is_dir() else None
    if mode == "resume":
        if manifest is None:
            what = "does not exist" if not path.exists() else "holds no tvsjax run manifest"
            raise NothingToResume(path, f"{path}: nothing to resume (the directory {what})")
        if manifest.get("kind") != kind:
            raise RunDirMismatch(
                path, f"{path}: holds a {manifest.get('kind')} run, not a {kind} run"
            )
        if manifest.get("job_hash") != job_hash:
            raise RunDirMismatch(
                path,
                f"{path}: holds a different {kind} job (job hash "
                f"{str(manifest.get('job_hash'))[:12]}, this job {job_hash[:12]}); resume it "
                "with the job that made it, or choose another directory",
            )
        return manifest
    if not path.exists() or _is_empty_dir(path):
        return None
    if mode == "force":
        return None
    same = manifest is not None and manifest.get("kind") == kind and (
        manifest.get("job_hash") == job_hash
    )
    if manifest is None:
        msg = f"{path}: directory exists and is not empty"
    elif same:
        msg = f"{path}: directory is not empty: it already holds this {kind} job"
    else:
        msg = f"{path}: directory is not empty: it holds another {manifest.get('kind')} run"
    kind_there = None if manifest is None else manifest.get("kind")
    raise RunDirExists(path, msg, resumable=same, kind=kind_there)


class RunDir:
    """A run directory being written (see the module docstring). Create with `RunDir.open` or
    `RunDir.staged`; `path` is where files go now (the temporary directory while staged),
    `target` where the run ends up; `resumed` is True when an existing run was opened to
    resume, and `manifest` the manifest as it is now."""

    def __init__(self, path: Path, target: Path, manifest: dict[str, Any], *, staged: bool,
                 resumed: bool, replace: bool):  # fmt: skip
        self.path = path
        self.target = target
        self.manifest = manifest
        self.staged = staged
        self.resumed = resumed
        self._replace = replace

    # -- opening ---------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike, *, kind: str, job_hash: str, mode: Mode = "new",
             **fields: Any) -> RunDir:  # fmt: skip
        """Open `path` for a resumable job written in place; extra `fields` go into a new
        manifest. Validates everything before returning (no computation has to be wasted)."""
        path = Path(path)
        old = _inspect(path, kind, job_hash, mode)
        if old is not None:
            rd = cls(path, path, old, staged=False, resumed=True, replace=False)
            return rd
        _check_parent_writable(path)
        if mode == "force" and path.exists() and not _is_empty_dir(path):
            shutil.rmtree(path)
        try:
            path.mkdir(exist_ok=True)
        except OSError as exc:
            raise RunDirNotWritable(path, f"{path}: cannot create the directory ({exc})") from None
        if not os.access(path, os.W_OK | os.X_OK):
            raise RunDirNotWritable(path, f"{path}: directory is not writable")
        rd = cls(path, path, _new_manifest(kind, job_hash, fields), staged=False, resumed=False,
                 replace=False)  # fmt: skip
        rd.write_manifest()
        return rd

    @classmethod
    def staged(cls, path: str | os.PathLike, *, kind: str, job_hash: str, force: bool = False,
               **fields: Any) -> RunDir:  # fmt: skip
        """Start assembling a one-shot run for `path` in a temporary sibling directory (created
        now, so an unwritable place fails before any computation). Call `commit()` when
        everything is written, or `discard()` (a `with` block does either)."""
        target = Path(path).absolute()
        _inspect(target, kind, job_hash, "force" if force else "new")
        _check_parent_writable(target)
        try:
            tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
        except OSError as exc:
            raise RunDirNotWritable(target, f"{target}: cannot write next to it ({exc})") from None
        os.chmod(tmp, 0o777 & ~_umask())
        return cls(tmp, target, _new_manifest(kind, job_hash, fields), staged=True,
                   resumed=False, replace=force)  # fmt: skip

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.staged:
            return
        if exc_type is None:
            self.commit()
        else:
            self.discard()

    # -- writing ---------------------------------------------------------------------------

    def file(self, rel: str | os.PathLike) -> Path:
        """Path of the file `rel` inside the directory being written."""
        return self.path / rel

    def write_json(self, rel: str | os.PathLike, obj: Any) -> Path:
        p = self.file(rel)
        write_json(p, obj)
        return p

    def write_text(self, rel: str | os.PathLike, text: str) -> Path:
        p = self.file(rel)
        write_text(p, text)
        return p

    def save_figure(self, rel: str | os.PathLike, fig: Any, **kw: Any) -> Path:
        p = self.file(rel)
        save_figure(fig, p, **kw)
        return p

    def update(self, **fields: Any) -> None:
        """Set manifest fields and rewrite the manifest atomically."""
        self.manifest.update(fields)
        self.write_manifest()

    def write_manifest(self) -> None:
        write_json(self.path / MANIFEST, self.manifest)

    def finish(self, **fields: Any) -> None:
        """Mark the run finished (manifest `finished` = now) with extra manifest fields."""
        self.update(finished=_now(), **fields)

    # -- staged runs -----------------------------------------------------------------------

    def commit(self) -> Path:
        """Move a staged run into place (replacing the old one when opened with force)."""
        if not self.staged:
            return self.target
        if self.manifest.get("finished") is None:
            self.finish()
        target = self.target
        if target.exists():
            if not self._replace and not _is_empty_dir(target):
                self.discard()
                raise RunDirExists(target, f"{target}: appeared while the run was written",
                                   resumable=False, kind=None)  # fmt: skip
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rename(target, old / target.name)
            try:
                os.rename(self.path, target)
            except BaseException:
                os.rename(old / target.name, target)
                raise
            finally:
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.path, target)
        self.path = target
        self.staged = False
        return target

    def discard(self) -> None:
        """Remove a staged run's temporary directory (nothing of it reaches the target)."""
        if self.staged:
            shutil.rmtree(self.path, ignore_errors=True)


def _new_manifest(kind: str, job_hash: str, fields: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "job_hash": job_hash,
        "finished": None,
        "provenance": provenance(),
        **fields,
    }


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
