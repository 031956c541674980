"""Number and comment formatting shared by the text writers (MATLAB, C).

Numbers are written with Python's `repr` of the float64 value (the shortest decimal that parses
back to the same double), so every format parses back to exactly the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from tvsjax._errors import UserError
from tvsjax.export.names import PerName


def num(x: float, *, c: bool = False) -> str:
    """Shortest text that parses back to exactly `x` (float64). MATLAB: integers without
    ".0"; C: always a double literal."""
    x = float(x)
    if not math.isfinite(x):
        raise UserError(f"cannot export a non-finite value ({x})")
    if not c and x.is_integer() and abs(x) < 2**53:
        return "-0" if math.copysign(1.0, x) < 0 and x == 0 else str(int(x))
    return repr(x)


def size(value: float | list[float]) -> str:
    return "1x1" if not isinstance(value, list) else f"1x{len(value)}"


def baseline_note(e: PerName, value, baseline: Mapping | None, fmt) -> str:
    if baseline is None or e.name not in baseline or baseline[e.name] == value:
        return ""
    return f" (tuned; baseline {fmt(baseline[e.name])})"
