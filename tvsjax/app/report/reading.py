"""Reading run directories: which command wrote one, JSON files, CSV time series, references."""

from __future__ import annotations

import csv
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tvsjax._errors import UserError


def load_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None


def detect(run_dir: str | os.PathLike) -> str:
    """Which command wrote `run_dir`: "simulate", "tune", "sweep" or "sensitivity", from the
    `kind` of its `tvsjax.rundir` manifest, or (run directories written before the manifest)
    by its files."""
    from tvsjax.rundir import read_manifest

    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"{d}: no such run directory")
    manifest = read_manifest(d)  # tvsjax.rundir: every job's manifest.json names its kind
    if manifest is not None:
        kind = manifest.get("kind")
        if kind in ("simulate", "tune", "sweep", "sensitivity"):
            return kind
        raise UserError(f"{d}: a {kind!r} run; tvsjax report reads simulate, tune, sweep "
                        "and sensitivity runs")  # fmt: skip
    summary = load_json(d / "summary.json")
    if (
        (d / "result.json").is_file()
        or (d / "checkpoint.json").is_file()
        or (isinstance(summary, dict) and "tuned_parameters" in summary)
    ):
        return "tune"
    if (d / "manifest.json").is_file() or (isinstance(summary, dict) and "spec_hash" in summary):
        return "sweep"
    if isinstance(summary, dict) and "runs" in summary and "allocations" in summary:
        return "simulate"
    if (d / "sensitivities.json").is_file():
        return "sensitivity"
    raise UserError(
        f"{d}: not a tvsjax run directory (expected summary.json of 'tvsjax simulate', "
        "result.json/checkpoint.json of 'tvsjax tune', manifest.json of 'tvsjax sweep' or "
        "sensitivities.json of 'tvsjax sensitivity')"
    )


class CsvTrace:
    """One run's time series read back from `timeseries/<name>.csv` (written by `tvsjax
    simulate`): every column as an attribute (float arrays), per-wheel columns `<f>_fl` …
    `<f>_rr` joined into `<f>` of shape (n, 4), like `tvsjax.kpis.Trace`. A unit in the header
    (`t [s]`, `t (s)`) is dropped from the name; an angle written in degrees (`<f>_deg`) also
    gives `<f>` in rad when the file has no `<f>`."""

    def __init__(self, path: str | os.PathLike):
        with open(path, encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        if len(rows) < 2:
            raise UserError(f"{path}: no data rows")
        head = [re.sub(r"\s*[\[(][^\])]*[\])]\s*$", "", h.strip()) for h in rows[0]]
        data = np.asarray(rows[1:], dtype=float).reshape(len(rows) - 1, len(head))
        cols = {h: data[:, j] for j, h in enumerate(head)}
        for h in list(cols):
            m = re.fullmatch(r"(.+)_deg((?:_(?:fl|fr|rl|rr))?)", h)
            if m and f"{m[1]}{m[2]}" not in cols:
                cols[f"{m[1]}{m[2]}"] = np.deg2rad(cols[h])
        self.columns = head
        wheel = {}
        for h, v in cols.items():
            m = re.fullmatch(r"(.+)_(fl|fr|rl|rr)", h)
            if m:
                wheel.setdefault(m[1], {})[m[2]] = v
            else:
                setattr(self, h, v)
        for f, parts in wheel.items():
            if len(parts) == 4:
                setattr(self, f, np.stack([parts[s] for s in ("fl", "fr", "rl", "rr")], axis=1))
            else:
                for s, v in parts.items():
                    setattr(self, f"{f}_{s}", v)

    def has(self, *names: str) -> bool:
        return all(hasattr(self, n) for n in names)


def reference_path(kind: str, args: Mapping[str, Any]):
    """The manoeuvre's reference path (x, y) [m] when its driver follows one, else None."""
    from tvsjax import manoeuvres

    try:
        man = manoeuvres.from_spec(kind, **dict(args))
    except (UserError, TypeError, ValueError):
        return None
    if float(np.asarray(man.path_w)) < 0.5:
        return None
    return np.asarray(man.path_x), np.asarray(man.path_y)
