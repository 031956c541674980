"""Atomic file output: nothing half-written is ever left under the final name.

Every writer in the package goes through `atomic_write`: the content is written to a temporary
file in the destination directory, flushed and fsynced, then renamed over the destination
(`os.replace` is atomic on POSIX and Windows for files on the same filesystem).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs: Any) -> Iterator[IO]:
    """Open a temporary file next to `path`; on clean exit rename it to `path`.

    On an exception the temporary file is removed and `path` is left untouched.
    `mode` is "w" (text) or "wb" (binary).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write `obj` as indented JSON, atomically. NaN/Inf are refused (they are not JSON)."""
    with atomic_write(path, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=2, allow_nan=False, default=_json_default)
        fh.write("\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically."""
    with atomic_write(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def save_figure(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> None:
    """Save a matplotlib figure as PNG atomically (and close it if pyplot manages it).

    Build figures on `matplotlib.figure.Figure`: saving one needs no pyplot and no backend, so
    the user's backend (a notebook's, for example) is never changed."""
    import sys

    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", **savefig_kwargs)
    if "matplotlib.pyplot" in sys.modules:  # a pyplot figure: release it from pyplot's registry
        sys.modules["matplotlib.pyplot"].close(fig)


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")
