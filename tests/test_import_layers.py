"""Imports only go down (docs/architecture.md): every module's imports, lazy ones included, follow
the table of allowed package dependencies, and the table itself has no cycle."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

import adageovln

SRC = Path(adageovln.__file__).parent
BASE = {"errors", "constants", "config"}
# package (or top-level module) -> the packages it may import; `adageovln` itself (__version__) is free
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "constants": set(),
    "config": {"errors"},
    "checkpoints": {"errors"},
    "compute": {"errors"},
    "memory": BASE,
    "fusion": BASE,
    "data": BASE,
    "geometry": BASE | {"memory"},
    "envs": BASE | {"data"},
    "policy": BASE | {"checkpoints", "compute", "memory", "geometry", "fusion"},
    "info": BASE | {"compute", "geometry"},
    "serving": BASE | {"checkpoints", "memory", "geometry", "fusion", "policy"},
    "evaluation": BASE | {"checkpoints", "compute", "memory", "geometry", "fusion", "policy", "data", "envs", "info"},
    "training": BASE | {"checkpoints", "compute", "memory", "geometry", "fusion", "policy", "data", "envs", "info",
                        "evaluation"},
}
ALLOWED["cli"] = set(ALLOWED)  # the command may call every library


def unit_of(module: str) -> str | None:
    """`adageovln.evaluation.runner` -> `evaluation`; `adageovln` -> None (the version only)."""
    parts = module.split(".")
    return parts[1] if parts[0] == "adageovln" and len(parts) > 1 else None


def imported_units(source: str, module: str, is_package: bool = False) -> set[tuple[str, int]]:
    """(unit, line) of every `adageovln` import in `source` (module-level and lazy), relative ones resolved."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1]) if node.level else ""
            names = [".".join(p for p in (base, node.module or "") if p)]
        else:
            continue
        for name in names:
            unit = unit_of(name) if name.split(".")[0] == "adageovln" else None
            if unit is not None:
                found.add((unit, node.lineno))
    return found


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of `module` that the table does not allow, as 'module:line -> unit'."""
    own = unit_of(module)
    return [f"{module}:{line} -> {unit}" for unit, line in sorted(imported_units(source, module, is_package))
            if unit != own and unit not in ALLOWED.get(own, set())]


def modules():
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC.parent).with_suffix("").parts
        is_package = parts[-1] == "__init__"
        yield ".".join(parts[:-1] if is_package else parts), path, is_package


def test_every_package_is_in_the_table():
    units = {unit_of(m) for m, _, _ in modules()} - {None}
    assert units == set(ALLOWED), f"add to (or drop from) ALLOWED: {sorted(units ^ set(ALLOWED))}"


def test_the_table_has_no_cycle_and_gives_the_documented_order():
    order = list(graphlib.TopologicalSorter(ALLOWED).static_order())  # raises CycleError on a cycle
    assert set(order) == set(ALLOWED)
    documented = (SRC.parents[1] / "docs" / "architecture.md").read_text(encoding="utf-8")
    first = {unit: documented.index(f"`{unit}`") for unit in ALLOWED}  # each package's first mention
    for unit, deps in ALLOWED.items():  # the document lists every package after what it imports
        for dep in deps:
            assert first[dep] < first[unit], f"docs/architecture.md: list `{dep}` before `{unit}`, which imports it"


def test_no_module_imports_upward():
    bad = [edge for module, path, is_package in modules()
           for edge in upward_imports(path.read_text(encoding="utf-8"), module, is_package)]
    assert not bad, "imports against docs/architecture.md's order:\n" + "\n".join(bad)


@pytest.mark.parametrize(("module", "source"), [
    ("adageovln.data.episodes", "def f():\n    from adageovln.training import sft\n"),
    ("adageovln.memory.budgets", "import adageovln.geometry.stream\n"),
    ("adageovln.envs.world.env", "from ...evaluation import metrics\n"),
    ("adageovln.serving.server", "if True:\n    from adageovln.evaluation.rollouts import rollout\n"),
])
def test_an_upward_import_is_reported_lazy_and_relative_ones_included(module, source):
    (edge,) = upward_imports(source, module)
    assert edge.startswith(f"{module}:")


def test_downward_and_own_package_imports_pass():
    assert upward_imports("from adageovln.envs.measures import EpisodeMeasures\nimport adageovln\n",
                          "adageovln.evaluation.metrics") == []
    assert upward_imports("from . import store\nfrom .budgets import BudgetProfile\n", "adageovln.memory", True) == []
