"""Import layering: each part of the project imports only the layers below it.

The layers, low to high, are written in docs/architecture.md ("Layers") and in :data:`LAYERS`.
Two kinds of check:

- **at run time**: importing one part alone, in a fresh interpreter, loads no module of a
  higher layer (a check over ``sys.modules``); the simulator package loads no torch,
  tensordict or torchrl; no module of the package loads the recipes;
- **in the source** (``ast``, every import statement, function-level ones included, which a
  run-time check cannot see until the function runs): no import points to a higher layer, the
  package never names ``torchrl_maf_recipes``, no recipe imports the CLI, and there is no
  import cycle between subpackages nor between the modules of one subpackage.

Known violations being removed by a later change would be listed in :data:`KNOWN_UPWARD` /
:data:`KNOWN_CYCLES` (none are left).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "torchrl_maf"
SOURCES = {
    "torchrl_maf": PKG,
    "storm_airspace": ROOT / "envs" / "storm_airspace",
    "torchrl_maf_recipes": ROOT / "recipes",
}

#: low to high; a module belongs to the layer of its longest listed prefix. A part may import
#: its own layer and those below, never a higher one.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("simulator", ("storm_airspace",)),
    # the package root and its leaf helpers: every subpackage imports the root first
    ("base", ("torchrl_maf", "torchrl_maf._version", "torchrl_maf._io", "torchrl_maf._text",
              "torchrl_maf.keys")),
    ("env", ("torchrl_maf.envs",)),
    ("parts", ("torchrl_maf.filters", "torchrl_maf.modules", "torchrl_maf.objectives")),
    ("planners", ("torchrl_maf.planners",)),
    # the policy file format: training writes it, evaluation reads it
    ("policies", ("torchrl_maf.policies",)),
    # evaluation owns the rollouts; training's periodic and final evaluations call it
    # BlueSky interop flies policies in another simulator: an evaluation of its own
    # (the package's __init__ imports nothing; its commands sit with the commands)
    ("evaluation", ("torchrl_maf.evaluation", "torchrl_maf.bluesky",
                    "torchrl_maf.bluesky.driver", "torchrl_maf.bluesky.crosscheck")),
    ("training", ("torchrl_maf.training", "torchrl_maf.algorithms")),
    ("commands", ("torchrl_maf.cli", "torchrl_maf.bench", "torchrl_maf.demo",
                  "torchrl_maf.plotting", "torchrl_maf.bluesky.export",
                  "torchrl_maf.bluesky.import_", "torchrl_maf.bluesky.fly",
                  "torchrl_maf_recipes")),
]  # fmt: skip
RANK = {prefix: i for i, (_, prefixes) in enumerate(LAYERS) for prefix in prefixes}
#: modules that must load no torch at all (the simulator, and ``import torchrl_maf`` stays light)
TORCH_FREE = ("storm_airspace", "torchrl_maf", "torchrl_maf._version", "torchrl_maf._io",
              "torchrl_maf._text", "torchrl_maf.keys")  # fmt: skip
TORCH_MODULES = ("torch", "tensordict", "torchrl")

#: the one sanctioned upward import: the package root's documented front door to the shipped
#: policies (``torchrl_maf.load_pretrained_policy`` / ``list_pretrained``), imported when called
ALLOWED_UPWARD = {("torchrl_maf", "torchrl_maf.policies")}
#: known violations being removed elsewhere: none left
KNOWN_UPWARD: dict[tuple[str, str], str] = {}
KNOWN_CYCLES: dict[frozenset, str] = {}


def rank(module: str) -> int | None:
    """The layer index of ``module`` (longest listed prefix), None for third-party modules."""
    parts = module.split(".")
    for i in range(len(parts), 0, -1):
        r = RANK.get(".".join(parts[:i]))
        if r is not None:
            return r
    return None


def layer_name(module: str) -> str:
    r = rank(module)
    return "third-party" if r is None else LAYERS[r][0]


# ---------------------------------------------------------------------------------------------
# the modules on disk and their import statements


def _module_name(path: Path) -> str:
    for top, folder in SOURCES.items():
        if path.is_relative_to(folder):
            rel = path.relative_to(folder).with_suffix("").parts
            parts = [top, *rel]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise AssertionError(path)


def _files(top: str) -> list[Path]:
    return sorted(p for p in SOURCES[top].rglob("*.py") if "conf" not in p.parts)


MODULES = {_module_name(p): p for top in SOURCES for p in _files(top)}


def _is_package(module: str) -> bool:
    return MODULES.get(module, Path()).name == "__init__.py"


def _type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imports(module: str) -> list[tuple[str, int, bool]]:
    """``(imported module, line, at function level)`` of every import statement of ``module``
    that names a module of the project; ``from P import x`` names ``P.x`` where that is a
    module, else ``P``. Imports under ``if TYPE_CHECKING:`` are left out (never executed)."""
    path = MODULES[module]
    package = module if _is_package(module) else module.rpartition(".")[0]
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking(child):
                continue
            func = in_function or isinstance(
                child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
            )
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")
                    base = base[: len(base) - (child.level - 1)]
                    target = ".".join(base + ([child.module] if child.module else []))
                else:
                    target = child.module or ""
                for a in child.names:
                    sub = f"{target}.{a.name}"
                    found.append((sub if sub in MODULES else target, child.lineno, in_function))
            visit(child, func)

    visit(ast.parse(path.read_text(), filename=str(path)), False)
    return [(m, line, f) for m, line, f in found if m.split(".")[0] in SOURCES]


# ---------------------------------------------------------------------------------------------
# at run time: each part imported alone, in a fresh interpreter

#: every subpackage and top-level module of the package, the simulator and the recipes
PARTS = sorted(
    {"storm_airspace", "torchrl_maf_recipes"}
    | {m for m in MODULES if m.startswith("torchrl_maf.") and m.count(".") == 1}
    | {"torchrl_maf"}
)


@pytest.fixture(scope="module")
def loaded() -> dict[str, list[str]]:
    """``part -> sorted(sys.modules)`` after ``import part`` alone (all parts in parallel)."""
    code = "import importlib, json, sys; importlib.import_module(sys.argv[1]); print(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    procs = {
        part: subprocess.Popen(
            [sys.executable, "-c", code, part],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=env,
        )
        for part in PARTS
    }
    out = {}
    for part, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"import {part} failed:\n{stderr[-2000:]}"
        out[part] = json.loads(stdout.strip().splitlines()[-1])
    return out


def test_the_layer_table_names_every_part():
    # a new subpackage must be placed in a layer (and in docs/architecture.md) before it lands
    unplaced = [p for p in PARTS if rank(p) is None]
    assert not unplaced, f"parts in no layer of LAYERS: {unplaced}"
    assert "torchrl_maf.envs" in PARTS and "torchrl_maf.evaluation" in PARTS  # the scan works


@pytest.mark.parametrize("part", PARTS)
def test_importing_a_part_loads_no_higher_layer(part, loaded):
    mine = rank(part)
    higher = sorted(m for m in loaded[part] if (rank(m) or 0) > mine)
    assert not higher, (
        f"import {part} ({layer_name(part)} layer) loads higher layers: "
        + ", ".join(f"{m} ({layer_name(m)})" for m in higher)
    )
    if part != "torchrl_maf_recipes":
        assert "torchrl_maf_recipes" not in loaded[part], f"import {part} loads the recipes"


@pytest.mark.parametrize("part", [p for p in TORCH_FREE if p in PARTS])
def test_light_parts_load_no_torch(part, loaded):
    heavy = sorted(m for m in loaded[part] if m.split(".")[0] in TORCH_MODULES)
    assert not heavy, f"import {part} loads {heavy[:5]}"


def test_the_simulator_loads_nothing_of_the_package(loaded):
    ours = [m for m in loaded["storm_airspace"] if m.split(".")[0] in ("torchrl_maf",)]
    assert not ours and "torch" not in loaded["storm_airspace"]


# ---------------------------------------------------------------------------------------------
# in the source: every import statement, function-level ones included


def _upward() -> dict[tuple[str, str], str]:
    """``(module, imported) -> "file:line"`` of every import that points to a higher layer."""
    found = {}
    for module in MODULES:
        for target, line, _ in imports(module):
            if (rank(target) or 0) > rank(module):
                where = f"{MODULES[module].relative_to(ROOT)}:{line}"
                found.setdefault((module, target), where)
    return found


def test_no_import_points_to_a_higher_layer():
    new = {k: v for k, v in _upward().items() if k not in ALLOWED_UPWARD | set(KNOWN_UPWARD)}
    assert not new, "imports of a higher layer (move the code, or the import): " + "; ".join(
        f"{w}: {a} ({layer_name(a)}) imports {b} ({layer_name(b)})" for (a, b), w in new.items()
    )


def test_the_scan_sees_function_level_imports():
    # the root's front door imports training inside a function: the scan must see it
    assert ("torchrl_maf", "torchrl_maf.policies") in _upward()
    assert any(f for _, _, f in imports("torchrl_maf"))


def test_the_package_never_imports_the_recipes():
    bad = [
        f"{MODULES[m].relative_to(ROOT)}:{line}"
        for m in MODULES
        if m.split(".")[0] == "torchrl_maf"
        for target, line, _ in imports(m)
        if target.split(".")[0] == "torchrl_maf_recipes"
    ]
    assert not bad, f"the library imports a recipe: {bad}"


def test_no_recipe_imports_the_cli():
    bad = [
        f"{MODULES[m].relative_to(ROOT)}:{line}"
        for m in MODULES
        if m.split(".")[0] == "torchrl_maf_recipes"
        for target, line, _ in imports(m)
        if target == "torchrl_maf.cli" or target.startswith("torchrl_maf.cli.")
    ]
    assert not bad, f"recipes import torchrl_maf.cli (use torchrl_maf_recipes._hydra): {bad}"


def _unit(module: str) -> str | None:
    """The subpackage or top-level module that ``module`` belongs to (None for the root)."""
    parts = module.split(".")
    if parts[0] != "torchrl_maf":
        return parts[0]
    return ".".join(parts[:2]) if len(parts) > 1 else None


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _all_cycles() -> list[frozenset[str]]:
    """Cycles between subpackages (the root left out: every part imports it as a parent), and
    between the modules of one subpackage (its ``__init__`` left out: it re-exports them)."""
    between: dict[str, set[str]] = {}
    inside: dict[str, set[str]] = {}
    for module in MODULES:
        for target, _, _ in imports(module):
            a, b = _unit(module), _unit(target)
            if a and b and a != b:
                between.setdefault(a, set()).add(b)
            elif a and a == b and module != a and target != a:
                inside.setdefault(module, set()).add(target)
    return _cycles(between) + _cycles(inside)


def test_no_import_cycles():
    new = [sorted(c) for c in _all_cycles() if c not in KNOWN_CYCLES]
    assert not new, f"import cycles (function-level imports included): {new}"


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c", "a"}, "c": set()}) == [frozenset({"a", "b"})]


def test_every_subpackage_is_packaged():
    # pyproject.toml lists packages by name: a new subpackage left out imports from a checkout
    # but is missing from a wheel
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    on_disk = {m for m in MODULES if _is_package(m)}
    assert not on_disk - listed, f"add to [tool.setuptools] packages: {sorted(on_disk - listed)}"
