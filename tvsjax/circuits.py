"""Closed circuits for the `track` manoeuvre (issue 10): a centre line read from a text file or
the built-in autocross-like lap, closed, moved to the car's start pose and resampled.

Axes as every path of `tvsjax.manoeuvres` (SAE ground axes, TVS_SPEC 0): x forward at the
start, y > 0 to the right; metres. NumPy only (built once, before any tracing).
"""

from __future__ import annotations

import math
import os

import numpy as np

from tvsjax._errors import UserError


def builtin_circuit(n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """The built-in autocross-like closed circuit [m]: the polar curve
    R(φ) = 40·(1 + 0.25 cos 2φ + 0.12 sin 3φ), 274 m long, corner radii from 11 m, curvature
    of both signs (a chicane between two hairpin-like ends). Not a real venue: a fixed, smooth
    test lap (FS autocross corners are 9–50 m). Returns (x, y), n points, not closed."""
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = 40.0 * (1 + 0.25 * np.cos(2 * phi) + 0.12 * np.sin(3 * phi))
    return r * np.cos(phi), r * np.sin(phi)


def read_centreline(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre line (x, y) [m] of a circuit from a text file: one point per line, x and y
    separated by a comma or whitespace; `#` comments, blank lines and one header line are
    skipped. The points run in driving direction; the loop is closed automatically. Axes as
    every path here (SAE ground axes, TVS_SPEC 0): y > 0 to the RIGHT of x; a map drawn with y
    to the left (x east, y north) runs mirrored unless y is negated.
    Errors (`UserError`) name the file and the line."""
    if not os.path.isfile(path):
        raise UserError(f"track centreline {path!r}: no such file (a CSV of x,y in metres)")
    xs, ys = [], []
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"track centreline {path!r}: cannot read it as text ({exc})") from None
    seen_data = False
    for no, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        try:
            x, y = float(fields[0]), float(fields[1])
        except (ValueError, IndexError):
            if not seen_data and not xs:
                seen_data = True  # the header line
                continue
            raise UserError(f"track centreline {path!r} line {no}: expected 'x, y' in metres, "
                            f"got {raw.strip()!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise UserError(f"track centreline {path!r} line {no}: non-finite point")
        seen_data = True
        xs.append(x)
        ys.append(y)
    if len(xs) < 8:
        raise UserError(f"track centreline {path!r}: {len(xs)} points; give at least 8")
    return np.asarray(xs), np.asarray(ys)



def lap_path(x: np.ndarray, y: np.ndarray, laps: float, n: int, name: str = ""):
    """(x, y, lap_length) of `laps` laps of the closed curve through (x, y), resampled to `n`
    points of equal arc length, translated and rotated so that it starts at the origin heading
    +x. Repeated points are dropped; a circuit shorter than 20 m is a `UserError` (a centre
    line in mm or km, most likely)."""
    x = np.append(x, x[0])
    y = np.append(y, y[0])
    seg = np.hypot(np.diff(x), np.diff(y))
    keep = np.concatenate([[True], seg > 1e-9])
    x, y = x[keep], y[keep]
    seg = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s[-1])
    if length < 20.0:
        raise UserError(f"track centreline {name!r}: {length:.1f} m long; give a circuit of at "
                        "least 20 m (coordinates in metres)")
    sq = np.linspace(0.0, laps * length, n)
    xq = np.interp(sq % length, s, x)
    yq = np.interp(sq % length, s, y)
    h = math.atan2(yq[1] - yq[0], xq[1] - xq[0])
    c, sn = math.cos(-h), math.sin(-h)
    xr = c * (xq - xq[0]) - sn * (yq - yq[0])
    yr = sn * (xq - xq[0]) + c * (yq - yq[0])
    return xr, yr, length
