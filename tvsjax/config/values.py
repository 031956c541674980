"""Checks of TOML values shared by every job format (simulation jobs, tune jobs, sweep specs):
numbers, integers, tables, unknown keys and value ranges (`Rule`), each error naming the key.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from tvsjax._errors import UserError

__all__ = ["Rule", "flatten", "integer", "number", "reject_unknown", "table", "type_name"]


@dataclasses.dataclass(frozen=True)
class Rule:
    """Allowed range of a parameter's values: lo < v (or lo <= v if `lo_closed`), v <= hi;
    `increasing`: the values must be strictly increasing (spline knots)."""

    lo: float | None = None
    hi: float | None = None
    lo_closed: bool = False
    increasing: bool = False

    def describe(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        s = f"{'[' if self.lo_closed else '('}{lo}, {hi}]"
        return s + (", strictly increasing" if self.increasing else "")

    def ok(self, v: np.ndarray) -> bool:
        v = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(v)):
            return False
        if self.lo is not None and np.any(v < self.lo if self.lo_closed else v <= self.lo):
            return False
        if self.hi is not None and np.any(v > self.hi):
            return False
        return not (self.increasing and np.any(np.diff(np.reshape(v, (-1,))) <= 0))


def type_name(v: Any) -> str:
    return {bool: "a boolean", str: "a string", list: "a list", dict: "a table"}.get(
        type(v), type(v).__name__
    )


def number(v: Any, key: str, rule: Rule | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise UserError(f"{key}: expected a number, got {type_name(v)} ({v!r})")
    v = float(v)
    if not math.isfinite(v):
        raise UserError(f"{key}: must be finite, got {v}")
    if rule is not None and not rule.ok(np.asarray(v)):
        raise UserError(f"{key} = {v:g} is outside the allowed range {rule.describe()}")
    return v


def integer(v: Any, key: str, lo: int, hi: int | None = None) -> int:
    """An integer (not a bool, not a float such as 3.0) in [lo, hi]."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise UserError(f"{key}: expected an integer, got {type_name(v)} ({v!r})")
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise UserError(f"{key} = {v} must be {rng}")
    return v


def table(v: Any, key: str) -> dict:
    if not isinstance(v, dict):
        raise UserError(f"{key}: expected a table, got {type_name(v)} ({v!r})")
    return v


def reject_unknown(keys, allowed, where: str) -> None:
    bad = [k for k in keys if k not in allowed]
    if bad:
        raise UserError(f"{where}{bad[0]}: unknown key; allowed: {', '.join(allowed)}")


def flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables -> dotted parameter names ({"tire": {"a": 1}} -> {"tire.a": 1})."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
