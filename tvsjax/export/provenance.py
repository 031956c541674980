"""Where an export comes from: a finished tuning run's `result.json` and its provenance block.

`load_result` reads and checks `RUN_DIR/result.json` (`{"format": "tvsjax-tune-result",
"version": 1, "finished": true, "controller": {...}, "baseline_controller": {...},
"provenance": {...}, "objective": {...}, "verdict": {...}}`, written by `tvsjax tune`);
`provenance_from_result` makes the provenance every export format carries (package version,
git commit, config hash, date, objectives, validation verdict, source run, export date) and
`provenance_lines` its human-readable form for comments.
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tvsjax._errors import UserError

RESULT_FORMAT = "tvsjax-tune-result"
RESULT_VERSION = 1


def load_result(run_dir: str | os.PathLike) -> dict:
    """Read and check `RUN_DIR/result.json` of a finished tuning run.

    Raises `UserError` for a missing directory, an unfinished run (no `result.json`, or
    `finished` false), another file format or version, or a bad `controller` table.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise UserError(f"{run_dir}: no such run directory")
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a directory (expected a tvsjax tune run directory)")
    path = run_dir / "result.json"
    resume = (
        f"resume it with `tvsjax tune [JOB.toml] --out {run_dir} --resume` (the job it was "
        "started with), then export"
    )
    if not path.is_file():
        if any(run_dir.iterdir()):
            found = "checkpoint.json" if (run_dir / "checkpoint.json").exists() else "no result"
            raise UserError(f"{run_dir}: run not finished (no result.json; {found}); {resume}")
        raise UserError(f"{run_dir}: empty directory, not a tvsjax tune run (no result.json)")
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != RESULT_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise UserError(f"{path}: not a tvsjax tuning result (format {got!r}, expected "
                        f"{RESULT_FORMAT!r})")  # fmt: skip
    if doc.get("version") != RESULT_VERSION:
        raise UserError(
            f"{path}: result format version {doc.get('version')!r} is not supported by this "
            f"tvsjax (expected {RESULT_VERSION}); export it with the tvsjax that wrote it"
        )
    if doc.get("finished") is not True:
        raise UserError(f"{path}: run not finished; {resume}")
    for key in ("controller", "provenance", "objective", "verdict"):
        if not isinstance(doc.get(key), dict):
            raise UserError(f"{path}: missing or invalid {key!r} object")
    return doc


def provenance_from_result(result: Mapping[str, Any], run_dir: str | os.PathLike | None = None):
    """The provenance block every export carries: the run's provenance, objective and verdict,
    the source run directory and the export's own tvsjax version and date."""
    from tvsjax._version import __version__

    prov = dict(result.get("provenance", {}))
    out = {
        "package_version": prov.get("package_version"),
        "git_commit": prov.get("git_commit"),
        "config_hash": prov.get("config_hash"),
        "date": prov.get("date"),
        "objective": dict(result.get("objective", {})),
        "verdict": dict(result.get("verdict", {})),
    }
    if run_dir is not None:
        out["run_dir"] = str(Path(run_dir).resolve())
    out["exported_by"] = f"tvsjax {__version__}"
    out["export_date"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return out


def provenance_lines(prov: Mapping[str, Any]) -> list[str]:
    """Human-readable provenance, one `label: value` per line (MATLAB and C comments)."""
    obj = prov.get("objective") or {}
    ver = prov.get("verdict") or {}
    passed = ver.get("passed")
    verdict = "PASSED" if passed is True else "FAILED" if passed is False else "unknown"
    rows = [
        ("package version", prov.get("package_version")),
        ("git commit", prov.get("git_commit") or "unknown (not a git checkout)"),
        ("config hash", prov.get("config_hash")),
        ("tuning date", prov.get("date")),
        ("objective, training", obj.get("train")),
        ("objective, held-out", obj.get("heldout")),
        ("held-out, exact allocator, baseline", obj.get("baseline_heldout_exact")),
        ("held-out, exact allocator, tuned", obj.get("tuned_heldout_exact")),
        ("validation verdict", f"{verdict}: {ver.get('message', '')}".rstrip(": ")),
        ("source run", prov.get("run_dir")),
        ("exported by", prov.get("exported_by")),
        ("export date", prov.get("export_date")),
    ]
    width = max(len(k) for k, _ in rows)
    lines = []
    for k, v in rows:
        if v is None:
            continue
        text = " ".join(str(v).split())  # one line, whatever the message held
        lines.append(f"{k + ':':<{width + 1}} {text}")
    return lines
