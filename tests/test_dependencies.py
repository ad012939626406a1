"""Every third-party module the project imports is a declared dependency.

A fresh venv installed as the README says must run every code path: a green run on a machine
that happened to have scipy once hid a missing dependency. This test reads every import
statement (module level and inside functions) of the installed packages, the recipes and the
tests, and checks each third-party top-level module against the distribution's requirements.
"""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = {
    "torchrl_maf": ROOT / "torchrl_maf",
    "storm_airspace": ROOT / "envs" / "storm_airspace",
    "torchrl_maf_recipes": ROOT / "recipes",
    "tests": ROOT / "tests",
    "experiments": ROOT / "experiments",
}
OWN = {
    "torchrl_maf", "storm_airspace", "torchrl_maf_recipes", "tests", "conftest", "_common",
    "fingerprint",
}  # fmt: skip
#: modules of the optional extras, by the distribution that provides them: a venv without the
#: extra does not have them installed, so only their declaration can be checked
OPTIONAL = {"bluesky": "bluesky-simulator", "ray": "ray", "wandb": "wandb"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


def _declared() -> set[str]:
    """Normalised names of the project's requirements, base and every extra."""
    reqs = md.requires("torchrl-maf") or []
    return {_norm(re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0]) for r in reqs}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def test_scanner_sees_known_imports():
    # the scan must find what is there, or the main test below passes on nothing
    # the FMT* roadmap imports scipy inside a function: function-level imports must be seen too
    roadmap = ROOT / "torchrl_maf" / "planners" / "_fmt_star_roadmap.py"
    assert {"numpy", "scipy"} <= _imports(roadmap)
    assert "torch" in set().union(*(_imports(p) for p in (ROOT / "torchrl_maf").rglob("*.py")))


@pytest.mark.parametrize("where", sorted(SOURCES))
def test_every_import_is_a_declared_dependency(where):
    try:
        dists = md.packages_distributions()
        declared = _declared()
    except md.PackageNotFoundError:
        pytest.fail("torchrl-maf is not installed: run the README's install command first")
    files = sorted(SOURCES[where].rglob("*.py"))
    assert files, f"no Python files under {SOURCES[where]}"
    missing = {}
    for path in files:
        for mod in _imports(path):
            if mod in sys.stdlib_module_names or mod in OWN or mod == "__future__":
                continue
            if (path.parent / f"{mod}.py").is_file():
                continue  # a script's sibling module (experiments/ imports its neighbours)
            owners = {_norm(d) for d in dists.get(mod, [])}
            if not owners and OPTIONAL.get(mod) in declared:
                continue  # an extra that is declared but not installed here
            if not owners:
                missing.setdefault(mod, []).append(f"{path.relative_to(ROOT)} (not installed)")
            elif not owners & declared:
                missing.setdefault(mod, []).append(
                    f"{path.relative_to(ROOT)} (from {sorted(owners)})"
                )
    assert not missing, (
        "imports that are not declared in pyproject.toml (dependencies or an extra): "
        + "; ".join(f"{m}: {', '.join(w[:2])}" for m, w in sorted(missing.items()))
    )
