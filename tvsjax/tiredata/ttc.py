"""Calspan / FSAE TTC tire-test data: load `.dat` and `.mat` runs into one tidy table.

File formats (TVS_SPEC 8):

- `.dat`: ASCII, whitespace (usually tab) separated; line 1 a title, line 2 the channel names,
  line 3 their units, then one row per sample (100 Hz). Channel order is read from line 2.
- `.mat`: MATLAB v5/v7 file (`scipy.io.loadmat`) with one vector per channel, a `channel`
  struct whose `name` and `units` give each channel's units, and `tireid` / `testid` strings.
  MATLAB v7.3 (HDF5) files are not read: re-save them with `save(..., '-v7')`.

Both come in SI (N, kPa, km/h, cm, N-m) and USCS (lb, psi, mph, in, ft-lb) variants; the units
are read from the file, never guessed from the file name.

Output (`TireData`), SI units and the project's conventions (TVS_SPEC 0):

| column | unit | meaning |
|---|---|---|
| `fz` | N | normal load, **positive in compression** (the file's FZ is negative, z-down) |
| `fx` | N | longitudinal force, SAE x (> 0 driving) |
| `fy` | N | lateral force, SAE y (to the right) |
| `alpha` | rad | slip angle, **α > 0 produces F_y > 0** (the negative of strict SAE SA) |
| `slip` | - | SAE slip ratio (channel SL if present, else SR), > 0 driving |
| `camber` | rad | inclination angle IA, as in the file (SAE: top of the wheel to the right > 0) |
| `time` | s | ET |
| `speed` | m/s | road speed V |
| `omega` | rad/s | wheel speed N |
| `pressure` | Pa | inflation pressure P |
| `mx`, `mz` | N·m | overturning and aligning moments, as in the file (SAE axes) |
| `loaded_radius`, `effective_radius` | m | RL, RE |
| `temp_surface` | °C | TSTC (centre tread surface temperature) |
| `run` | - | index into `TireData.runs` |

Optional channels missing from a file are NaN for its rows.

**Sign checks, per file (TVS_SPEC 8).** FZ: the file's normal load is expected negative (SAE
z-down); a file whose median FZ is positive is taken as z-up and not negated (recorded). FY vs
SA: the least-squares slope of FY against SA over the samples with |SA| < 3° (those with FZ
under load) decides the sign that makes α·F_y > 0; `alpha = alpha_sign · SA`. With too little
SA variation to tell (a drive/brake run at one slip angle), the TTC convention (strict SAE:
FY = −C·SA, so `alpha_sign = −1`) is assumed and recorded as such. FX vs slip likewise
(`slip_sign`, default +1). Every decision is in `RunInfo.notes`.

Malformed input raises `tvsjax.UserError` naming the file, the line or channel and what was
expected. Rows whose required channels are NaN are dropped and counted (`RunInfo.n_dropped`).

Why this file is long: it is one concept (a TTC run read into the tidy table) for two
file formats and two unit systems, with the per-file sign checks and the error messages that
name file, line and channel; the parts share the channel and unit tables, so they stay together.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from tvsjax._errors import UserError

# ---------------------------------------------------------------------------------------------
# units

_DEG = math.pi / 180.0
_LBF = 4.4482216152605  # N per lbf
_IN = 0.0254  # m per inch

# (scale, offset): SI = scale * value + offset
UNITS: dict[str, dict[str, tuple[float, float]]] = {
    "time": {"s": (1.0, 0.0), "sec": (1.0, 0.0), "ms": (1e-3, 0.0)},
    "speed": {
        "kph": (1 / 3.6, 0.0),
        "km/h": (1 / 3.6, 0.0),
        "kmh": (1 / 3.6, 0.0),
        "kmph": (1 / 3.6, 0.0),
        "m/s": (1.0, 0.0),
        "mph": (0.44704, 0.0),
        "mi/h": (0.44704, 0.0),
    },
    "rotation": {
        "rpm": (2 * math.pi / 60, 0.0),
        "rev/min": (2 * math.pi / 60, 0.0),
        "rad/s": (1.0, 0.0),
    },
    "angle": {"deg": (_DEG, 0.0), "degree": (_DEG, 0.0), "degrees": (_DEG, 0.0), "rad": (1, 0)},
    "length": {
        "cm": (0.01, 0.0),
        "mm": (1e-3, 0.0),
        "m": (1.0, 0.0),
        "in": (_IN, 0.0),
        "inch": (_IN, 0.0),
        "inches": (_IN, 0.0),
    },
    "pressure": {
        "kpa": (1e3, 0.0),
        "pa": (1.0, 0.0),
        "bar": (1e5, 0.0),
        "psi": (6894.757293168, 0.0),
    },
    "force": {
        "n": (1.0, 0.0),
        "kn": (1e3, 0.0),
        "lb": (_LBF, 0.0),
        "lbf": (_LBF, 0.0),
        "lbs": (_LBF, 0.0),
    },
    "moment": {
        "n-m": (1.0, 0.0),
        "nm": (1.0, 0.0),
        "n*m": (1.0, 0.0),
        "n.m": (1.0, 0.0),
        "n·m": (1.0, 0.0),
        "m-n": (1.0, 0.0),
        "ft-lb": (_LBF * 0.3048, 0.0),
        "ft-lbf": (_LBF * 0.3048, 0.0),
        "lb-ft": (_LBF * 0.3048, 0.0),
        "lbf-ft": (_LBF * 0.3048, 0.0),
        "in-lb": (_LBF * _IN, 0.0),
        "in-lbf": (_LBF * _IN, 0.0),
        "lb-in": (_LBF * _IN, 0.0),
        "lbf-in": (_LBF * _IN, 0.0),
    },
    "ratio": {"none": (1.0, 0.0), "-": (1.0, 0.0), "1": (1.0, 0.0), "": (1.0, 0.0)},
    "temperature": {
        "degc": (1.0, 0.0),
        "deg c": (1.0, 0.0),
        "c": (1.0, 0.0),
        "°c": (1.0, 0.0),
        "degf": (5 / 9, -32 * 5 / 9),
        "deg f": (5 / 9, -32 * 5 / 9),
        "f": (5 / 9, -32 * 5 / 9),
        "°f": (5 / 9, -32 * 5 / 9),
    },
}

# channel name -> (kind, output column or None)
_CHANNELS: dict[str, tuple[str, str | None]] = {
    "ET": ("time", "time"),
    "V": ("speed", "speed"),
    "N": ("rotation", "omega"),
    "SA": ("angle", None),
    "IA": ("angle", "camber"),
    "RL": ("length", "loaded_radius"),
    "RE": ("length", "effective_radius"),
    "P": ("pressure", "pressure"),
    "FX": ("force", None),
    "FY": ("force", "fy"),
    "FZ": ("force", None),
    "MX": ("moment", "mx"),
    "MZ": ("moment", "mz"),
    "NFX": ("ratio", None),
    "NFY": ("ratio", None),
    "RST": ("temperature", None),
    "TSTI": ("temperature", None),
    "TSTC": ("temperature", "temp_surface"),
    "TSTO": ("temperature", None),
    "AMBTMP": ("temperature", None),
    "SR": ("ratio", None),
    "SL": ("ratio", None),
}

REQUIRED_CHANNELS: tuple[str, ...] = ("FX", "FY", "FZ", "SA", "IA")
"""Channels every run must have (plus one slip channel, SL or SR)."""

COLUMNS: tuple[str, ...] = (
    "fz",
    "fx",
    "fy",
    "alpha",
    "slip",
    "camber",
    "time",
    "speed",
    "omega",
    "pressure",
    "mx",
    "mz",
    "loaded_radius",
    "effective_radius",
    "temp_surface",
)
"""Float columns of `TireData`, in SI (see the module docstring)."""

RUN_TYPES = ("cornering", "drive-brake", "unknown")


def _normalise_unit(u: str) -> str:
    return u.replace("\u00a0", " ").strip().lower().replace("_", "-")


def _unit_factor(path: Path, channel: str, unit: str) -> tuple[float, float]:
    kind = _CHANNELS[channel][0]
    table = UNITS[kind]
    key = _normalise_unit(unit)
    if key not in table:
        key2 = key.replace(" ", "")
        if key2 in table:
            key = key2
        else:
            allowed = ", ".join(repr(k) for k in table if k)
            raise UserError(
                f"{path}: channel {channel} has unknown unit {unit!r}; expected one of "
                f"{allowed} ({kind})"
            )
    return table[key]


def unit_system(units: dict[str, str]) -> str:
    """'SI', 'USCS' or 'mixed', from the force and pressure units of a run."""
    kinds = set()
    for ch in ("FX", "FY", "FZ", "P", "V"):
        if ch in units:
            u = _normalise_unit(units[ch])
            if u in ("lb", "lbf", "lbs", "psi", "mph", "mi/h"):
                kinds.add("USCS")
            else:
                kinds.add("SI")
    if len(kinds) == 1:
        return kinds.pop()
    return "mixed" if kinds else "unknown"


# ---------------------------------------------------------------------------------------------
# output table


FZ_PLAUSIBLE = (100.0, 4000.0)
"""Plausible range [N] of the 90th-percentile vertical load of a TTC run (FSAE tires are tested
at about 50-350 lb, 220-1560 N): outside it the file's unit row is probably wrong (lb written
for N, or the reverse)."""


class TireDataWarning(UserWarning):
    """Tire data that loads but looks wrong (e.g. implausible loads for the stated unit)."""


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """Metadata of one loaded file (one TTC run)."""

    file: str
    tireid: str
    testid: str
    title: str
    run_type: str  # "cornering", "drive-brake" or "unknown"
    units: str  # "SI", "USCS" or "mixed"
    n_rows: int  # rows kept
    n_dropped: int  # rows dropped because a required channel was NaN
    slip_channel: str  # "SL" or "SR"
    fz_sign: float  # fz = fz_sign * FZ
    alpha_sign: float  # alpha = alpha_sign * SA
    slip_sign: float  # slip = slip_sign * SL
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["notes"] = list(self.notes)
        return d


@dataclasses.dataclass(frozen=True)
class TireData:
    """Tidy table of tire-test samples: one NumPy float64 column per quantity, SI units.

    Columns are listed in `COLUMNS` (module docstring: units and signs); `run` (int) indexes
    `runs`, the per-file metadata. `len(data)` is the number of samples.
    """

    fz: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    alpha: np.ndarray
    slip: np.ndarray
    camber: np.ndarray
    time: np.ndarray
    speed: np.ndarray
    omega: np.ndarray
    pressure: np.ndarray
    mx: np.ndarray
    mz: np.ndarray
    loaded_radius: np.ndarray
    effective_radius: np.ndarray
    temp_surface: np.ndarray
    run: np.ndarray
    runs: tuple[RunInfo, ...]

    def __len__(self) -> int:
        return int(self.fz.shape[0])

    def columns(self) -> dict[str, np.ndarray]:
        """The float columns and `run` as a dict of arrays."""
        d = {c: getattr(self, c) for c in COLUMNS}
        d["run"] = self.run
        return d

    def select(self, mask: np.ndarray) -> TireData:
        """Rows where `mask` is True (boolean array of length `len(self)`); runs kept."""
        mask = np.asarray(mask, dtype=bool)
        cols = {k: v[mask] for k, v in self.columns().items()}
        return TireData(**cols, runs=self.runs)

    def run_type(self) -> np.ndarray:
        """Per-row run type string ("cornering", "drive-brake", "unknown")."""
        types = np.array([r.run_type for r in self.runs] or ["unknown"], dtype=object)
        return types[self.run]

    def summary(self) -> dict:
        """JSON-able summary: sample count, per-run metadata."""
        return {"n_samples": len(self), "runs": [r.to_dict() for r in self.runs]}


def concat(tables: Sequence[TireData]) -> TireData:
    """Concatenate tables; run indices are renumbered."""
    if not tables:
        raise UserError("no tire data to concatenate")
    cols: dict[str, list[np.ndarray]] = {c: [] for c in (*COLUMNS, "run")}
    runs: list[RunInfo] = []
    for t in tables:
        for c in COLUMNS:
            cols[c].append(getattr(t, c))
        cols["run"].append(t.run + len(runs))
        runs.extend(t.runs)
    return TireData(**{k: np.concatenate(v) for k, v in cols.items()}, runs=tuple(runs))


# ---------------------------------------------------------------------------------------------
# readers


def _split_header(line: str) -> list[str]:
    return line.rstrip("\r\n").split("\t") if "\t" in line else line.split()


def _read_dat(path: Path) -> tuple[str, list[str], list[str], np.ndarray, dict]:
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except IsADirectoryError:
        raise UserError(f"{path}: is a directory, expected a .dat file") from None
    lines = text.splitlines()
    if not text.strip():
        raise UserError(f"{path}: file is empty; expected 3 header lines then data rows")
    if len(lines) < 3:
        raise UserError(
            f"{path}: only {len(lines)} line(s); expected 3 header lines (title, channel "
            "names, units) then data rows"
        )
    title = lines[0].strip()
    names = [n.strip() for n in _split_header(lines[1]) if n.strip()]
    units_raw = _split_header(lines[2])
    units = [u.strip() for u in units_raw]
    if "\t" not in lines[2]:
        units = _merge_unit_tokens(units)
    if "\t" in lines[2] and len(units) > len(names):  # trailing tabs
        units = units[: len(names)] if all(not u for u in units[len(names) :]) else units
    if not names:
        raise UserError(f"{path}: line 2 has no channel names")
    if len(units) != len(names):
        raise UserError(
            f"{path}: line 3 has {len(units)} units but line 2 has {len(names)} channel "
            "names; expected one unit per channel"
        )
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UserError(f"{path}: line 2 repeats channel name(s) {dup}")
    ncol = len(names)
    rows: list[list[str]] = []
    line_no: list[int] = []
    for i, line in enumerate(lines[3:], start=4):
        toks = line.split()
        if not toks:
            continue
        if len(toks) != ncol:
            last = i == len(lines) or all(not ln.strip() for ln in lines[i:])
            what = "truncated file" if last else "ragged row"
            raise UserError(
                f"{path}: line {i} has {len(toks)} values, expected {ncol} (one per channel "
                f"of line 2) ({what})"
            )
        rows.append(toks)
        line_no.append(i)
    if not rows:
        raise UserError(f"{path}: no data rows after the 3 header lines")
    try:
        data = np.array(rows, dtype=float)
    except ValueError:
        for toks, i in zip(rows, line_no, strict=True):
            for j, tok in enumerate(toks):
                try:
                    float(tok)
                except ValueError:
                    raise UserError(
                        f"{path}: line {i}, channel {names[j]}: non-numeric value {tok!r}; "
                        "expected a number"
                    ) from None
        raise  # pragma: no cover - np.array failed but every token parses
    meta = {"tireid": "", "testid": ""}
    return title, names, units, data, meta


def _merge_unit_tokens(tokens: list[str]) -> list[str]:
    """Whitespace-split units: rejoin 'deg C' / 'deg F' split into two tokens."""
    out: list[str] = []
    for t in tokens:
        if out and out[-1].lower() == "deg" and t.upper() in ("C", "F"):
            out[-1] = f"{out[-1]} {t}"
        else:
            out.append(t)
    return out


def _mat_str(x) -> str:
    if x is None:
        return ""
    if isinstance(x, str):
        return x.strip()
    arr = np.asarray(x)
    if arr.dtype.kind in ("U", "S"):
        return " ".join(str(s).strip() for s in arr.ravel())
    if arr.dtype == object:
        return " ".join(_mat_str(s) for s in arr.ravel())
    return str(arr.item()) if arr.size == 1 else ""


def _mat_str_list(x) -> list[str]:
    arr = np.asarray(x, dtype=object) if not isinstance(x, str) else np.array([x], dtype=object)
    if arr.dtype.kind in ("U", "S") and arr.ndim == 2:  # char matrix, one name per row
        return [str("".join(r)).strip() for r in arr]
    return [_mat_str(s) for s in arr.ravel()]


def _read_mat(path: Path) -> tuple[str, list[str], list[str], np.ndarray, dict]:
    import scipy.io

    try:
        raw = scipy.io.loadmat(
            str(path), squeeze_me=True, struct_as_record=False, chars_as_strings=True
        )
    except NotImplementedError:
        raise UserError(
            f"{path}: MATLAB v7.3 (HDF5) .mat files are not supported; re-save it in MATLAB "
            "with save(file, '-v7')"
        ) from None
    except Exception as exc:  # scipy raises ValueError/TypeError/OSError on bad files
        raise UserError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    vars_ = {k: v for k, v in raw.items() if not k.startswith("__")}
    if not vars_:
        raise UserError(f"{path}: .mat file is empty; expected one vector per channel")
    if "channel" not in vars_:
        raise UserError(
            f"{path}: no 'channel' variable (channel names and units); cannot tell SI from "
            "USCS units"
        )
    ch = vars_["channel"]
    try:
        if isinstance(ch, np.ndarray) and ch.dtype == object:  # struct array, one per channel
            names = [_mat_str(c.name) for c in ch.ravel()]
            units = [_mat_str(c.units) for c in ch.ravel()]
        else:
            names = _mat_str_list(ch.name)
            units = _mat_str_list(ch.units)
    except AttributeError:
        raise UserError(
            f"{path}: 'channel' must have fields 'name' and 'units' (one entry per channel)"
        ) from None
    if len(names) != len(units):
        raise UserError(
            f"{path}: 'channel' has {len(names)} names but {len(units)} units; expected one "
            "unit per channel"
        )
    cols = []
    n = None
    for name in names:
        if name not in vars_:
            raise UserError(f"{path}: channel {name} is listed in 'channel' but has no vector")
        try:
            v = np.asarray(vars_[name], dtype=float).ravel()
        except (TypeError, ValueError):
            raise UserError(
                f"{path}: channel {name}: non-numeric values; expected a numeric vector"
            ) from None
        if n is None:
            n = v.size
        elif v.size != n:
            raise UserError(
                f"{path}: channel {name} has {v.size} samples, expected {n} like channel "
                f"{names[0]} (truncated or ragged channels)"
            )
        cols.append(v)
    if not cols or n == 0:
        raise UserError(f"{path}: no samples in the channel vectors")
    data = np.stack(cols, axis=1)
    meta = {"tireid": _mat_str(vars_.get("tireid")), "testid": _mat_str(vars_.get("testid"))}
    title = _mat_str(vars_.get("title")) or meta["testid"]
    return title, names, units, data, meta


# ---------------------------------------------------------------------------------------------
# conversion


def _slope_sign(x: np.ndarray, y: np.ndarray, min_spread: float) -> float | None:
    """Sign of the least-squares slope of y on x, or None when x barely varies."""
    if x.size < 10 or np.std(x) < min_spread:
        return None
    xc = x - x.mean()
    s = float(np.dot(xc, y - y.mean()))
    if s == 0.0:
        return None
    return 1.0 if s > 0 else -1.0


def _detect_run_type(sa_deg: np.ndarray, slip: np.ndarray, loaded: np.ndarray) -> str:
    if loaded.sum() < 10:
        return "unknown"
    sa = sa_deg[loaded]
    sl = slip[loaded]
    sa_span = np.percentile(sa, 99) - np.percentile(sa, 1)
    sl_span = np.percentile(sl, 99) - np.percentile(sl, 1)
    if sl_span > 0.05:
        return "drive-brake"
    if sa_span > 4.0:
        return "cornering"
    return "unknown"


def _convert(
    path: Path, title: str, names: list[str], units: list[str], data: np.ndarray, meta: dict
) -> TireData:
    idx = {n: i for i, n in enumerate(names)}
    missing = [c for c in REQUIRED_CHANNELS if c not in idx]
    if "SL" not in idx and "SR" not in idx:
        missing.append("SL (or SR)")
    if missing:
        raise UserError(
            f"{path}: missing channel(s) {', '.join(missing)}; found {', '.join(names)}"
        )
    unit_of = dict(zip(names, units, strict=True))
    si: dict[str, np.ndarray] = {}
    for name in names:
        if name not in _CHANNELS:
            continue  # unknown extra channel: ignored
        scale, offset = _unit_factor(path, name, unit_of[name])
        si[name] = data[:, idx[name]] * scale + offset
    notes: list[str] = []
    slip_ch = "SL" if "SL" in idx else "SR"
    if slip_ch == "SR":
        notes.append("no SL channel: slip ratio taken from SR (effective radius)")

    required = [*REQUIRED_CHANNELS, slip_ch]
    bad = np.zeros(data.shape[0], dtype=bool)
    for c in required:
        bad |= ~np.isfinite(si[c])
    n_dropped = int(bad.sum())
    if n_dropped:
        notes.append(f"dropped {n_dropped} row(s) with NaN/Inf in {', '.join(required)}")
        si = {k: v[~bad] for k, v in si.items()}
    n = int((~bad).sum())
    if n == 0:
        raise UserError(f"{path}: every row has NaN/Inf in a required channel ({required})")

    fz_raw = si["FZ"]
    if np.median(fz_raw) > 0:
        fz_sign = 1.0
        notes.append("median FZ > 0: taken as z-up (compression positive), not negated")
    else:
        fz_sign = -1.0
    fz = fz_sign * fz_raw
    loaded = fz > max(50.0, 0.1 * float(np.percentile(fz, 90)))
    fz90 = float(np.percentile(fz, 90))
    if not FZ_PLAUSIBLE[0] <= fz90 <= FZ_PLAUSIBLE[1]:
        u = unit_of.get("FZ", "?")
        msg = (
            f"{path}: FZ looks implausible for a Formula Student tire test: its 90th "
            f"percentile is {fz90:.0f} N after reading the file's unit {u!r} (expected "
            f"{FZ_PLAUSIBLE[0]:.0f}-{FZ_PLAUSIBLE[1]:.0f} N); check the unit row of FZ"
        )
        notes.append("WARNING: " + msg)
        warnings.warn(msg, TireDataWarning, stacklevel=3)

    sa_deg = si["SA"] / _DEG
    fy = si["FY"]
    lin = loaded & (np.abs(sa_deg) < 3.0)
    s = _slope_sign(sa_deg[lin], fy[lin], 0.5)
    if s is None:
        s = _slope_sign(sa_deg[loaded], fy[loaded], 0.5)
    if s is None:
        alpha_sign = -1.0
        notes.append(
            "FY vs SA: too little SA variation to check; assumed TTC/SAE (FY = -C*SA), alpha = -SA"
        )
    else:
        alpha_sign = s
        notes.append(
            f"FY vs SA: slope {'positive' if s > 0 else 'negative'} "
            f"-> alpha = {'+' if s > 0 else '-'}SA"
        )

    slip_raw = si[slip_ch]
    lin_x = loaded & (np.abs(slip_raw) < 0.05) & (np.abs(sa_deg) < 1.0)
    sx = _slope_sign(slip_raw[lin_x], si["FX"][lin_x], 0.003)
    if sx is None:
        slip_sign = 1.0
    else:
        slip_sign = sx
        if sx < 0:
            notes.append(f"FX vs {slip_ch}: slope negative -> slip = -{slip_ch}")
    run_type = _detect_run_type(sa_deg, slip_sign * slip_raw, loaded)

    nan = np.full(n, np.nan)
    cols = {c: nan for c in COLUMNS}
    for ch, (_, col) in _CHANNELS.items():
        if col is not None and ch in si:
            cols[col] = si[ch]
    cols["fz"] = fz
    cols["fx"] = si["FX"]
    cols["fy"] = fy
    cols["alpha"] = alpha_sign * si["SA"]
    cols["slip"] = slip_sign * slip_raw
    info = RunInfo(
        file=str(path),
        tireid=meta.get("tireid", ""),
        testid=meta.get("testid", ""),
        title=title,
        run_type=run_type,
        units=unit_system(unit_of),
        n_rows=n,
        n_dropped=n_dropped,
        slip_channel=slip_ch,
        fz_sign=fz_sign,
        alpha_sign=alpha_sign,
        slip_sign=slip_sign,
        notes=tuple(notes),
    )
    cols = {k: np.asarray(v, dtype=float).copy() for k, v in cols.items()}
    return TireData(**cols, run=np.zeros(n, dtype=np.int32), runs=(info,))


_TIREID_RE = re.compile(r"\b([A-Z][A-Z0-9]{3,})[\s_-]*run\s*(\d+)", re.IGNORECASE)


def load_run(path: str | os.PathLike) -> TireData:
    """Load one Calspan/TTC run (`.dat` or `.mat`) into a `TireData` table (SI, TVS_SPEC 0).

    Raises `UserError` for a missing, empty or malformed file, naming the file and the line
    or channel at fault.
    """
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: file not found")
    if p.is_dir():
        raise UserError(f"{p}: is a directory, expected a .dat or .mat file")
    ext = p.suffix.lower()
    if ext == ".dat":
        title, names, units, data, meta = _read_dat(p)
        m = _TIREID_RE.search(title) or _TIREID_RE.search(p.stem)
        if m:
            meta["tireid"] = meta["tireid"] or m.group(1).upper()
            meta["testid"] = meta["testid"] or f"run{m.group(2)}"
    elif ext == ".mat":
        if p.stat().st_size == 0:
            raise UserError(f"{p}: file is empty; expected a MATLAB .mat file")
        title, names, units, data, meta = _read_mat(p)
    else:
        raise UserError(f"{p}: unknown file type {p.suffix!r}; expected .dat or .mat")
    return _convert(p, title, names, units, data, meta)


def load_runs(paths: Iterable[str | os.PathLike]) -> TireData:
    """Load several runs and concatenate them (`TireData.runs` keeps each file's metadata)."""
    paths = list(paths)
    if not paths:
        raise UserError("no tire data files given")
    return concat([load_run(p) for p in paths])
