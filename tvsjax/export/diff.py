"""What an export changes in a team's configuration: PER-named values, old against new.

`diff_values(old, new)` compares two `{PER name: float or list}` tables (a team's `startup.m`
read with `read_startup`, and `per_values` of the tuned controller) name by name in
`PER_NAMES` order, then the names only the old table has; `format_diff` prints it as a table
with units. Values are compared exactly (both sides are float64 decimals that round-trip); a
difference below `ROUNDING_TOL` relative is `ROUNDING` (a float32 value against its float64
decimal), listed apart from the real changes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tvsjax.export.names import BY_NAME, PER_NAMES

CHANGED = "changed"
ROUNDING = "rounding only"
UNCHANGED = "unchanged"
NEW = "not in the old file"
OLD_ONLY = "only in the old file"
STATUSES = (CHANGED, ROUNDING, UNCHANGED, NEW, OLD_ONLY)
ROUNDING_TOL = 1e-6
"""Relative difference below which a changed value counts as `ROUNDING` (a float32 value
against its float64 decimal differs by up to 6e-8)."""


@dataclasses.dataclass(frozen=True)
class DiffRow:
    """One name: `old`/`new` values (None where absent), `status` (one of `STATUSES`), the
    largest relative change `rel` over its elements (None if not comparable), and its unit."""

    name: str
    unit: str
    old: Any
    new: Any
    status: str
    rel: float | None = None
    note: str = ""


def _rel(old, new) -> tuple[float | None, str]:
    """Largest relative change over the elements (inf where an old 0 became non-zero), and a
    note (how many elements changed; rounding only)."""
    a = np.atleast_1d(np.asarray(old, dtype=float))
    b = np.atleast_1d(np.asarray(new, dtype=float))
    if a.shape != b.shape:
        return None, f"length {a.size} -> {b.size}"
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(a != 0, d / np.where(a != 0, np.abs(a), 1.0), np.where(d != 0, np.inf, 0.0))
    rel = float(r[int(np.argmax(np.abs(r)))])
    note = f"{int(np.sum(d != 0))} of {a.size} elements" if a.size > 1 else ""
    return rel, note


def diff_values(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[DiffRow]:
    """Name-by-name comparison (see the module docstring); `PER_NAMES` order first."""
    rows = []
    for e in PER_NAMES:
        if e.name not in new and e.name not in old:
            continue
        if e.name not in old:
            rows.append(DiffRow(e.name, e.unit, None, new[e.name], NEW))
        elif e.name not in new:
            rows.append(DiffRow(e.name, e.unit, old[e.name], None, OLD_ONLY))
        elif _same(old[e.name], new[e.name]):
            rows.append(DiffRow(e.name, e.unit, old[e.name], new[e.name], UNCHANGED))
        else:
            rel, note = _rel(old[e.name], new[e.name])
            st = ROUNDING if rel is not None and abs(rel) < ROUNDING_TOL else CHANGED
            rows.append(DiffRow(e.name, e.unit, old[e.name], new[e.name], st, rel, note))
    for k in old:
        if k not in BY_NAME:
            rows.append(DiffRow(k, "", old[k], None, OLD_ONLY, note="not a tvsjax parameter"))
    return rows


def _same(a, b) -> bool:
    a = np.atleast_1d(np.asarray(a, dtype=float))
    b = np.atleast_1d(np.asarray(b, dtype=float))
    return a.shape == b.shape and bool(np.all(a == b))


def _v(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, (list, tuple)):
        return "[" + " ".join(f"{float(v):.6g}" for v in x) + "]"
    return f"{float(x):.6g}"


def format_diff(rows: Sequence[DiffRow], *, old_label: str = "old", new_label: str = "new",
                show_unchanged: bool = False) -> str:  # fmt: skip
    """A text table of the rows (unchanged ones only with `show_unchanged`) and a summary."""
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    shown = [r for r in rows if show_unchanged or r.status not in (UNCHANGED, ROUNDING)]
    head = ("name", "unit", old_label, new_label, "change", "")
    table = [head]
    for r in shown:
        if r.status in (CHANGED, ROUNDING):
            ch = "-" if r.rel is None else f"{100 * r.rel:+.3g} %"
        else:
            ch = r.status
        table.append((r.name, r.unit, _v(r.old), _v(r.new), ch, r.note))
    widths = [min(40, max(len(row[i]) for row in table)) for i in range(len(head))]
    lines = []
    for row in table:
        cells = [c if len(c) <= 40 else c[:37] + "..." for c in row]
        lines.append("  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip())
    summary = (
        f"{counts[CHANGED]} changed, {counts[ROUNDING]} equal to rounding (< "
        f"{ROUNDING_TOL:g} relative), {counts[UNCHANGED]} unchanged, {counts[NEW]} not in "
        f"{old_label}, {counts[OLD_ONLY]} only in {old_label}"
    )
    return "\n".join([*lines, "", summary]) + "\n"
