"""Export a finished tuning run into files: choose formats, render everything, then write.

`FORMATS` are the text formats (`all` = these four); `mat` (a MATLAB `.mat` file) is binary and
asked for by name. Everything is checked and rendered before anything is written; each file is
written atomically; an existing file is replaced only with `force` (the one overwrite policy
of every tvsjax command).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tvsjax._errors import UserError
from tvsjax._io import write_text
from tvsjax.controller import ControllerParams
from tvsjax.export.c_header import to_c_header
from tvsjax.export.matlab import to_matlab, write_mat
from tvsjax.export.names import controller_from_result, with_settings
from tvsjax.export.provenance import load_result, provenance_from_result
from tvsjax.export.structured import to_json, to_toml

FORMATS = ("matlab", "c", "json", "toml")
"""The text formats; `"all"` means these four."""
BINARY_FORMATS = ("mat",)
"""Formats asked for by name only (binary files)."""
DEFAULT_FILENAMES = {
    "matlab": "startup_tvsjax.m",
    "c": "tvs_params.h",
    "json": "tvs_params.json",
    "toml": "tvs_params.toml",
}
BINARY_FILENAMES = {"mat": "tvs_params.mat"}


def render(
    fmt: str,
    cp: ControllerParams,
    provenance: Mapping[str, Any],
    *,
    baseline: ControllerParams | None = None,
    c_type: str = "double",
    matlab_plain: bool = False,
) -> str:
    """Text of one format (`FORMATS`); `c_type` "float" for the float C header,
    `matlab_plain` for plain double assignments instead of `Simulink.Parameter`."""
    if fmt == "matlab":
        return to_matlab(cp, provenance, baseline=baseline, plain=matlab_plain)
    if fmt == "c":
        return to_c_header(cp, provenance, baseline=baseline, ctype=c_type)
    if fmt == "json":
        return to_json(cp, provenance, baseline=baseline)
    if fmt == "toml":
        return to_toml(cp, provenance, baseline=baseline)
    raise UserError(
        f"unknown export format {fmt!r}; choose one of {list(FORMATS + BINARY_FORMATS)} or 'all'"
    )


def _formats(formats: str | Sequence[str]) -> list[str]:
    if isinstance(formats, str):
        fmts = list(FORMATS) if formats == "all" else [formats]
    else:
        fmts = list(dict.fromkeys(formats))
    for f in fmts:
        if f not in FORMATS + BINARY_FORMATS:
            raise UserError(
                f"unknown export format {f!r}; choose one of {list(FORMATS + BINARY_FORMATS)} "
                "or 'all'"
            )
    if not fmts:
        raise UserError("no export format given")
    return fmts


def _filename(fmt: str) -> str:
    return DEFAULT_FILENAMES.get(fmt) or BINARY_FILENAMES[fmt]


def export_run(
    run_dir: str | os.PathLike,
    formats: str | Sequence[str] = "all",
    out: str | os.PathLike | None = None,
    *,
    require_passed: bool = False,
    force: bool = False,
    c_type: str = "double",
    matlab_plain: bool = False,
) -> list[Path]:
    """Export a finished tuning run; returns the files written.

    `require_passed`: refuse (`UserError`) a run whose validation verdict did not pass; by
    default such a run is exported and its files say FAILED in their provenance.

    `formats`: one of `FORMATS` or `BINARY_FORMATS`, "all" (the text formats), or a list.
    `out`: for one format a file name (or an existing directory to write the default name
    into); for several, a directory. Default: `RUN_DIR/export/` with `DEFAULT_FILENAMES`.
    An existing file is refused unless `force`. Everything is checked and rendered before
    anything is written; each file is written atomically. `c_type`, `matlab_plain`: see
    `render`.
    """
    fmts = _formats(formats)
    result = load_result(run_dir)
    if require_passed and result["verdict"].get("passed") is not True:
        raise UserError(
            f"{run_dir}: validation verdict did not pass ({result['verdict'].get('message', '')})"
            "; not exported (drop --strict to export it anyway)"
        )
    cp = controller_from_result(result, "controller")
    static = result.get("controller_static")
    if isinstance(static, Mapping):  # the tuned controller's static settings (tuning/report)
        cp = with_settings(cp, static, source="result.json: controller_static")
    baseline = None
    if isinstance(result.get("baseline_controller"), Mapping):
        baseline = controller_from_result(result, "baseline_controller")
    prov = provenance_from_result(result, run_dir)
    texts = {
        f: render(f, cp, prov, baseline=baseline, c_type=c_type, matlab_plain=matlab_plain)
        for f in fmts
        if f in FORMATS
    }

    run_dir = Path(run_dir)
    if out is None:
        paths = {f: run_dir / "export" / _filename(f) for f in fmts}
    else:
        out = Path(out)
        if len(fmts) == 1 and not out.is_dir():
            paths = {fmts[0]: out}
        else:
            if out.exists() and not out.is_dir():
                raise UserError(f"--out {out}: exists and is not a directory (several formats)")
            paths = {f: out / _filename(f) for f in fmts}
    for p in paths.values():
        if p.exists() and p.is_dir():
            raise UserError(f"{p}: is a directory")
        if p.parent.exists() and not p.parent.is_dir():
            raise UserError(f"{p.parent}: not a directory")
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing and not force:
        raise UserError(f"{', '.join(existing)}: exists; pass --force to replace it")
    for f, p in paths.items():
        if f in texts:
            write_text(p, texts[f])
        else:
            write_mat(p, cp, prov)
    return list(paths.values())
