"""What every parameter is, derived from the one place it is stated: its field (`tvsjax._param`).

A parameter class declares each leaf with `param(default, unit, lo=…, hi=…, plausible=…)`.
From those declarations this module derives:

- `leaf_specs(tree)`: every declared leaf of a (nested) parameter tree with its dotted name
  (as `tvsjax.params` spells it), its `Spec` and its current value;
- `check_tree(tree, where)`: the eager check of concrete values (finite, inside the hard range,
  strictly increasing where required, inside the plausible range unless widened), raising a
  `UserError` that names the key, the value with its unit, the range and the fix;
- `spec_for(tree, name)` / `unit_of(tree, name)`: the `Spec` / unit of one dotted name;
- `reference_markdown(sections)`: the generated reference of the job keys (unit, range,
  plausible range, default, source) for the documentation.

Plausible ranges catch unit and typing mistakes (296 000 for a mass in kg); they are wider than
any Formula Student car needs. An expert widens one explicitly: `check_tree(..., widen={"mass":
(0, 1e6)})` (in a job file: the `[ranges]` table, see `tvsjax.config`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from tvsjax._param import Leaf, Spec, check_tree, check_value, leaf_specs, spec_for, unit_of

__all__ = ["Leaf", "Spec", "check_tree", "check_value", "leaf_specs", "reference_markdown",
           "spec_for", "unit_of"]  # fmt: skip


def reference_markdown(sections: Mapping[str, Any]) -> str:
    """A Markdown table per section ({"car": PlantParams(), …}) of every declared key: name,
    unit, allowed range, plausible range, default value, meaning and source."""
    out = []
    for section, tree in sections.items():
        out.append(f"### [{section}]\n")
        out.append("| key | unit | allowed | plausible | default | meaning | source |")
        out.append("|---|---|---|---|---|---|---|")
        for leaf in leaf_specs(tree):
            s = leaf.spec
            plaus = "" if s.plausible is None else f"[{s.plausible[0]:g}, {s.plausible[1]:g}]"
            v = np.asarray(leaf.value, dtype=float)
            default = f"{v.item():g}" if v.ndim == 0 else str(v.tolist())
            out.append(
                f"| `{section}.{leaf.name}` | {s.unit} | {s.hard_range()} | {plaus} | "
                f"{default} | {s.doc} | {s.source} |"
            )
        out.append("")
    return "\n".join(out)
