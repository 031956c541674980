"""The tuner's checkpoint in its run directory (issue 9): three files, each written safely.

- `checkpoint.eqx`: θ, the optimiser state and the best θ so far, as `equinox`'s serialised
  leaves (exact bits, so a resumed job reaches the same result as an uninterrupted one);
- `history.jsonl`: one JSON line per step, appended (O(1) per step, not a rewrite);
- `checkpoint.json`: the small state (format, job hash, step, best held-out value, done): the
  commit point. It is written last and atomically; on resume, history lines beyond its step
  (a crash between the append and the commit) are dropped.
"""

from __future__ import annotations

import io
import json
import os
from typing import Any

import equinox as eqx
import jax

from tvsjax._errors import UserError
from tvsjax._io import atomic_write, write_json

FORMAT = "tvsjax-tune-checkpoint"
VERSION = 2
STATE, LEAVES, HISTORY = "checkpoint.json", "checkpoint.eqx", "history.jsonl"


def exists(out_dir: str) -> bool:
    return os.path.exists(os.path.join(out_dir, STATE))


def append_history(out_dir: str, rec: dict[str, Any]) -> None:
    """Append one step's record to history.jsonl (flushed to disk)."""
    with open(os.path.join(out_dir, HISTORY), "a", encoding="utf-8") as fh:
        fh.write(json.dumps(rec, allow_nan=False) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def save(out_dir: str, job_hash: str, step: int, done: bool, best: dict, nonfinite: int,
         trees: dict[str, Any]) -> None:
    """Write the leaves, then the state (the commit point), both atomically."""
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, trees)
    with atomic_write(os.path.join(out_dir, LEAVES), "wb") as fh:
        fh.write(buf.getvalue())
    write_json(os.path.join(out_dir, STATE), {
        "format": FORMAT, "version": VERSION, "job_hash": job_hash, "step": step,
        "done": done, "best": best, "nonfinite_gradients": nonfinite,
    })


def load(out_dir: str, job_hash: str, like: dict[str, Any]):
    """(state, trees, history) of the checkpoint in `out_dir`; `like` gives the trees'
    structure. `UserError` for a foreign file or another job's checkpoint."""
    path = os.path.join(out_dir, STATE)
    try:
        with open(path, encoding="utf-8") as fh:
            state = json.load(fh)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the tuning checkpoint ({exc})") from None
    if state.get("format") != FORMAT:
        raise UserError(f"{path}: not a tvsjax tune checkpoint (format {state.get('format')!r},"
                        f" this version writes {FORMAT!r} version {VERSION})")
    if state.get("job_hash") != job_hash:
        raise UserError(
            f"{path}: this run directory holds another job's checkpoint (job hash "
            f"{state.get('job_hash')}, this job {job_hash}); use a new run directory or the "
            "same job file")
    try:
        with open(os.path.join(out_dir, LEAVES), "rb") as fh:
            trees = eqx.tree_deserialise_leaves(fh, like)
    except (OSError, RuntimeError, ValueError) as exc:
        raise UserError(f"{os.path.join(out_dir, LEAVES)}: does not match this job ({exc})") \
            from None
    history = []
    hpath = os.path.join(out_dir, HISTORY)
    if os.path.exists(hpath):
        with open(hpath, encoding="utf-8", errors="replace") as fh:
            lines = [line for line in fh if line.strip()]
        for k, line in enumerate(lines):
            try:
                history.append(json.loads(line))
            except json.JSONDecodeError:
                if k < len(lines) - 1:  # only the last line can be torn by a kill mid-write
                    raise UserError(f"{hpath}: line {k + 1} is damaged; the history cannot be "
                                    "resumed (start the job in a new run directory)") from None
    history = [h for h in history if h["step"] <= state["step"]]
    with atomic_write(hpath, "w", encoding="utf-8") as fh:  # drop uncommitted lines
        fh.writelines(json.dumps(h, allow_nan=False) + "\n" for h in history)
    return state, jax.tree.map(lambda a: a, trees), history
