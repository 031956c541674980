"""JSON and TOML exports: the same values under PER's names and under tvsjax's field names.

`export_document` is the structured form (format, version, provenance, `parameters` under
PER's names in startup.m's shapes, `controller` under tvsjax's dotted `ControllerParams`
names, `meta` with size, unit, description and source fields per PER name); `to_json` and
`to_toml` write it, `controller_from_export` reads it back and checks that both tables agree.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from tvsjax._errors import UserError
from tvsjax.controller import ControllerParams
from tvsjax.export._format import size
from tvsjax.export.names import (
    PER_NAMES,
    SECTION_TVSJAX_ONLY,
    controller_from_per,
    controller_from_result,
    controller_settings,
    controller_table,
    per_values,
    with_settings,
)

EXPORT_FORMAT = "tvsjax-controller-export"
EXPORT_VERSION = 1


def export_document(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> dict[str, Any]:
    """The structured export (JSON/TOML): format, version, provenance, and the same values
    twice: `parameters` under PER's names (startup.m shapes) and `controller` under tvsjax's
    dotted `ControllerParams` names (the result.json form, plus `period`); `settings` the
    static string settings (`names.SETTINGS`: allocation_mode, power_row, yaw_form). `meta`
    gives per PER name its size, unit, description and tvsjax field(s);
    `baseline_controller` (if given) the values tuning started from."""
    vals = per_values(cp)
    doc: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "provenance": dict(provenance),
        "parameters": vals,
        "controller": controller_table(cp),
        "settings": controller_settings(cp),
        "meta": {
            e.name: {
                "size": size(vals[e.name]),
                "unit": e.unit,
                "description": e.description,
                "tvsjax": list(e.sources),
                "tvsjax_only": e.section == SECTION_TVSJAX_ONLY,
            }
            for e in PER_NAMES
        },
    }
    if baseline is not None:
        doc["baseline_controller"] = controller_table(baseline)
    return doc


def to_json(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> str:
    """`export_document` as indented JSON (floats written with repr: exact)."""
    doc = export_document(cp, provenance, baseline=baseline)
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_drop_none(v) for v in obj]
    return obj


def to_toml(
    cp: ControllerParams, provenance: Mapping[str, Any], *, baseline: ControllerParams | None = None
) -> str:
    """`export_document` as TOML (tomli_w). TOML has no null: provenance entries that are
    None (e.g. `git_commit` outside a git checkout) are left out."""
    import tomli_w

    doc = _drop_none(export_document(cp, provenance, baseline=baseline))
    head = (
        "# PER22 torque vectoring controller parameters, exported by tvsjax (`tvsjax export`).\n"
        "# [parameters]: PER's startup.m names; [controller]: tvsjax ControllerParams names.\n"
    )
    return head + tomli_w.dumps(doc)


def controller_from_export(doc: Mapping[str, Any], *, source: str = "export") -> ControllerParams:
    """`ControllerParams` from a parsed JSON/TOML export; `parameters` and `controller` must
    agree (a hand edit of only one of them is ambiguous and raises `UserError`)."""
    if doc.get("format") != EXPORT_FORMAT or doc.get("version") != EXPORT_VERSION:
        raise UserError(f"{source}: not a {EXPORT_FORMAT} version {EXPORT_VERSION} document")
    cp = controller_from_result(doc, "controller", source=source)
    cp_per = controller_from_per(doc.get("parameters") or {}, source=f"{source}: parameters")
    a, b = controller_table(cp), controller_table(cp_per)
    diff = [k for k in a if a[k] != b[k]]
    if diff:
        raise UserError(f"{source}: 'parameters' and 'controller' disagree on {diff}")
    settings = doc.get("settings", {})
    if not isinstance(settings, Mapping):
        raise UserError(f"{source}: 'settings' must be a table of static controller settings")
    return with_settings(cp, settings, source=f"{source}: settings")
