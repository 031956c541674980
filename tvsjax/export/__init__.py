r"""Export a tuned controller into the controller's own configuration (TVS_SPEC 9).

PER's controller reads its constants from a MATLAB script, `startup.m`, run before the Simulink
model is simulated or generated to C. `to_matlab` writes the same names in the same form, so each
line replaces the corresponding line of the team's script: the gains `P`, `I`, `T` as plain
assignments, every other constant as `name = Simulink.Parameter(value);`, each with a comment
`% description [size][unit]` (`plain=True`: plain doubles). `to_c_header` (double, or float
with length macros), `to_json`, `to_toml` and `write_mat` (.mat) write the same values for C
code and for tools; every format carries a provenance block (package version, git commit,
config hash, date, training/held-out objective, validation verdict).

The package, one concern per module:

- `names`: the table `PER_NAMES` of PER's names and their `ControllerParams` fields
  (`s = [s_f s_r]`, `l = [l_f l_r]`, `motor_limit_torque = [-T_max T_max]`,
  `motor_limit_power` and `motor_efficiency` as four equal values, `A1` = `tire.kx_coef[0]`
  …; names `startup.m` does not have are `TVSJAX_ONLY`; `gearbox_efficiency` is written with
  PER's value but is no tvsjax parameter), `per_values` / `controller_from_per` between a
  controller and PER-named values, `controller_from_result` / `controller_table` for the
  dotted-name form of `result.json`;
- `provenance`: `load_result` (a finished `tvsjax tune` run) and the provenance block;
- `matlab`: `to_matlab`, the strict `read_matlab` and the tolerant `read_startup` for a team's
  real `startup.m`, `.mat` files (`write_mat`, `read_mat`);
- `c_header`: `to_c_header`, `read_c_header`;
- `structured`: JSON/TOML documents and `controller_from_export`;
- `diff`: `diff_values` / `format_diff`, what an export changes in a team's file;
- `writing`: `render` and `export_run` (formats, file names, the `force` overwrite policy).

Numbers are written with Python's `repr` of the float64 value (shortest decimal that parses
back to the same double), so every format parses back to exactly the same numbers (the float
C header: to the float32 values). Controllers are built in float64 (`jax.enable_x64` around
construction only) so that a value stored in float64 is exported unchanged even when JAX runs
in float32.
"""

from tvsjax.export.c_header import C_PREFIX, C_TYPES, float_literal, read_c_header, to_c_header
from tvsjax.export.diff import DiffRow, diff_values, format_diff
from tvsjax.export.matlab import (
    MAT_PROVENANCE,
    MatlabFile,
    read_mat,
    read_matlab,
    read_startup,
    source_text,
    to_mat_dict,
    to_matlab,
    write_mat,
)
from tvsjax.export.names import (
    BY_NAME,
    PER_NAMES,
    PERIOD,
    SECTION_TVSJAX_ONLY,
    SETTINGS,
    TVSJAX_ONLY,
    VARIABLE_LENGTH,
    PerName,
    check_splines,
    controller_from_per,
    controller_from_result,
    controller_settings,
    controller_table,
    float64_controller,
    is_numeric,
    missing_names,
    per_values,
    set_value,
    settings_line,
    with_period,
    with_settings,
)
from tvsjax.export.provenance import (
    RESULT_FORMAT,
    RESULT_VERSION,
    load_result,
    provenance_from_result,
    provenance_lines,
)
from tvsjax.export.structured import (
    EXPORT_FORMAT,
    EXPORT_VERSION,
    controller_from_export,
    export_document,
    to_json,
    to_toml,
)
from tvsjax.export.writing import (
    BINARY_FILENAMES,
    BINARY_FORMATS,
    DEFAULT_FILENAMES,
    FORMATS,
    export_run,
    render,
)

# The names these had when export was one module (tests and notebooks use them).
_float64_controller = float64_controller
_set = set_value
_BY_NAME = BY_NAME

__all__ = [
    "BINARY_FILENAMES",
    "BINARY_FORMATS",
    "BY_NAME",
    "C_PREFIX",
    "C_TYPES",
    "DEFAULT_FILENAMES",
    "EXPORT_FORMAT",
    "EXPORT_VERSION",
    "FORMATS",
    "MAT_PROVENANCE",
    "PERIOD",
    "PER_NAMES",
    "RESULT_FORMAT",
    "RESULT_VERSION",
    "SECTION_TVSJAX_ONLY",
    "TVSJAX_ONLY",
    "VARIABLE_LENGTH",
    "DiffRow",
    "MatlabFile",
    "PerName",
    "check_splines",
    "controller_from_export",
    "controller_from_per",
    "controller_from_result",
    "controller_settings",
    "controller_table",
    "diff_values",
    "export_document",
    "export_run",
    "float64_controller",
    "float_literal",
    "format_diff",
    "is_numeric",
    "load_result",
    "missing_names",
    "per_values",
    "provenance_from_result",
    "provenance_lines",
    "read_c_header",
    "read_mat",
    "read_matlab",
    "read_startup",
    "render",
    "set_value",
    "source_text",
    "to_c_header",
    "to_json",
    "to_mat_dict",
    "to_matlab",
    "to_toml",
    "with_period",
    "with_settings",
    "settings_line",
    "SETTINGS",
    "write_mat",
]
