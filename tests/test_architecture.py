"""The package's layering, checked from the source (issue 9): every module belongs to one layer,
imports run only downwards (or within a layer), there are no import cycles, no module uses
another module's private names, and a file over 600 lines says at its top why it is long.

The layers, lowest first (README, "Architecture"):

0. foundation: `_errors`, `_io`, `_numerics`, `_param` (parameter fields with their unit and
   range), `_version`, `_progress`, `_programs` (compiled programs kept between processes),
   `_host` (the cores this process may use), `devices` (a batch split over the local devices), and
   `rundir` (the one run-directory protocol, used by the studies that write resumable runs and
   by the application);
1. the car and its controller (PER's block diagram, one file per box) and the closed loop;
2. tire data (`tiredata/`);
3. schema: job and parameter validation (`config/`, `schema`);
4. studies: simulation jobs, tuning, sweeps, criteria, estimators' studies, export;
5. application: run directories, figures, reports (`app/`, `plots`);
6. the command line (`cli/`, `__main__`).

The facade `tvsjax/__init__.py` re-exports across layers and is imported by no module.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "tvsjax"

LAYERS: dict[int, tuple[str, ...]] = {
    0: ("_errors", "_io", "_numerics", "_param", "_version", "_progress", "_programs", "_host",
        "rundir", "devices"),
    1: (
        "steering", "kinematics", "tire", "surface", "motor", "dynamics", "integrators",
        "controller", "allocator", "allocation", "traction", "estimation", "driver",
        "manoeuvres", "circuits", "simulate", "kpis", "params", "validity",
    ),
    2: ("tiredata",),
    3: ("config", "schema"),
    4: ("batch", "tune", "tuning", "sweep", "criteria", "export", "studies", "envelope"),
    5: ("app", "plots", "report"),
    6: ("cli", "__main__"),
}  # fmt: skip


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


MODULES = _modules()


def layer_of(mod: str) -> int | None:
    if mod == "tvsjax":
        return None
    top = mod.split(".")[1]
    for layer, names in LAYERS.items():
        if top in names:
            return layer
    return None


class _Imports(ast.NodeVisitor):
    """tvsjax imports of one module (outside `if TYPE_CHECKING:` blocks), with the private
    names it takes from other modules."""

    def __init__(self, mod: str, is_pkg: bool):
        self.mod = mod
        self.package = mod if is_pkg else mod.rpartition(".")[0]
        self.edges: set[str] = set()
        self.private: list[str] = []
        self.aliases: dict[str, str] = {}

    def visit_If(self, node: ast.If) -> None:
        test = node.test
        if (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
            isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
        ):
            for n in node.orelse:
                self.visit(n)
            return
        self.generic_visit(node)

    def _target(self, name: str) -> str | None:
        while name and name not in MODULES:
            name = name.rpartition(".")[0]
        return name or None

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            if a.name.startswith("tvsjax"):
                t = self._target(a.name)
                if t:
                    self.edges.add(t)
                    self.aliases[a.asname or a.name] = t

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package.split(".")
            base = base[: len(base) - node.level + 1]
            src = ".".join(base + ([node.module] if node.module else []))
        else:
            src = node.module or ""
        if not src.startswith("tvsjax"):
            return
        for a in node.names:
            sub = f"{src}.{a.name}"
            if sub in MODULES:  # `from tvsjax import tire`: the submodule
                self.edges.add(sub)
                self.aliases[a.asname or a.name] = sub
                continue
            t = self._target(src)
            if t:
                self.edges.add(t)
                if a.name.startswith("_") and not a.name.startswith("__") and t != self.mod:
                    self.private.append(f"from {src} import {a.name}")

    def visit_Attribute(self, node: ast.Attribute) -> None:
        if (
            isinstance(node.value, ast.Name)
            and node.value.id in self.aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            self.private.append(f"{node.value.id}.{node.attr}")
        self.generic_visit(node)


def _scan(mod: str) -> _Imports:
    path = MODULES[mod]
    v = _Imports(mod, path.name == "__init__.py")
    v.visit(ast.parse(path.read_text(encoding="utf-8")))
    return v


SCANS = {m: _scan(m) for m in MODULES}


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if m != "tvsjax" and layer_of(m) is None]
    assert not missing, f"assign these modules to a layer in LAYERS (and README): {missing}"


def test_imports_run_only_downwards():
    bad = []
    for m, scan in SCANS.items():
        if m == "tvsjax":
            continue
        for t in scan.edges:
            if t == "tvsjax":
                bad.append(f"{m} imports the facade tvsjax/__init__")
                continue
            lm, lt = layer_of(m), layer_of(t)
            if lm is not None and lt is not None and lt > lm:
                bad.append(f"{m} (layer {lm}) imports {t} (layer {lt})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycles():
    graph = {m: {t for t in s.edges if t != m and t != "tvsjax"} for m, s in SCANS.items()}
    # a package's __init__ re-exporting its own submodules is not a cycle of design
    for m in graph:
        graph[m] = {t for t in graph[m] if not t.startswith(m + ".")}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for t in sorted(graph.get(n, ())):
            if state.get(t) == 1:
                cycles.append([*stack[stack.index(t) :], t] if t in stack else [n, t])
            elif t not in state:
                visit(t, [*stack, t])
        state[n] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_private_names_across_modules():
    bad = [f"{m}: {p}" for m, s in SCANS.items() for p in s.private]
    assert not bad, "make these names public or keep them in their module:\n" + "\n".join(bad)


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_long_files_say_why(mod):
    path = MODULES[mod]
    text = path.read_text(encoding="utf-8")
    n = text.count("\n")
    if n <= 600:
        return
    doc = ast.get_docstring(ast.parse(text)) or ""
    assert "Why this file is long:" in doc, (
        f"{path.relative_to(PKG.parent)} has {n} lines: split it by concern, or say at its top "
        "'Why this file is long: …'"
    )


def test_the_layering_test_sees_violations(tmp_path):
    """The checks above can fail: a core module importing the CLI is caught."""
    v = _Imports("tvsjax.tire", False)
    v.visit(ast.parse("from tvsjax.cli import main\nfrom tvsjax.config.job import _parse\n"))
    assert "tvsjax.cli" in v.edges and layer_of("tvsjax.cli") > layer_of("tvsjax.tire")
    assert v.private == ["from tvsjax.config.job import _parse"]
