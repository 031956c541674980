"""The documentation in docs/ (issue 13, item 6): complete lists, no dangling links, and the
`jax.grad` example runs."""

from __future__ import annotations

import pathlib
import re

import pytest

from tvsjax.kpis import KPI_APPLIES, KPI_NAMES
from tvsjax.manoeuvres import BUILDERS
from tvsjax.simulate import Status

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def test_every_manoeuvre_kind_and_its_kpis_are_listed():
    text = (DOCS / "manoeuvres.md").read_text()
    rows = {m[1]: m[0] for m in re.finditer(r"^\| `(\w+)` \|.*$", text, flags=re.M)}
    assert set(rows) == set(BUILDERS)
    for kind, row in rows.items():  # the KPI column agrees with kpis.KPI_APPLIES
        listed = set(row.rsplit("|", 2)[1].replace(",", " ").split())
        expect = {k for k, kinds in KPI_APPLIES.items() if kinds is not None and kind in kinds}
        assert listed == expect, kind
    common = {k for k in KPI_NAMES if KPI_APPLIES.get(k) is None}
    assert all(f"`{k}`" in text for k in common)


def test_every_status_flag_is_explained():
    text = (DOCS / "outputs.md").read_text()
    for f in ["OK", *(f.name for f in Status if f.value)]:
        assert f"| {f} |" in text, f


def test_no_link_points_to_a_missing_file():
    for md in [ROOT / "README.md", *DOCS.glob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)\)", md.read_text()):
            if "://" in target:
                continue
            assert (md.parent / target).exists(), (md.name, target)
    assert "TVS_SPEC.md`" not in (ROOT / "README.md").read_text()  # not in the repository


@pytest.mark.slow
def test_the_grad_example_runs(capsys):
    code = re.search(r"```python\n(.*?)```", (DOCS / "grad.md").read_text(), flags=re.S)[1]
    exec(compile(code, "docs/grad.md", "exec"), {})
    out = capsys.readouterr().out
    assert "d yaw_rms / d P =" in out and "nan" not in out
