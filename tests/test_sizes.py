"""The size targets of the code base: a module a reader can hold, a function a reader can see.

No module over 600 lines outside the simulator's numba kernels, no function over 80 lines
(``def`` to its end, docstring included) outside the kernels and the recipes. A part that
grows past them is split by job, as docs/architecture.md describes.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("torchrl_maf", "envs", "recipes")
#: compiled kernels: long loops written out for numba, exempt from both targets
KERNELS = {"_kernels.py", "_scenario_kernels.py", "_fmt_star_kernels.py"}
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _sources():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name not in KERNELS:
                yield path


def test_no_module_is_over_600_lines():
    long = {
        str(p.relative_to(ROOT)): n
        for p in _sources()
        if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_function_outside_the_recipes_is_over_80_lines():
    long = {}
    for path in _sources():
        if path.parts[len(ROOT.parts)] == "recipes":
            continue  # a recipe reads top to bottom, the way TorchRL's own do
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(ROOT)}:{node.name}"] = n
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"


def test_the_scan_sees_the_code_base():
    # a scan that found nothing would pass the two tests above by mistake
    names = {p.name for p in _sources()}
    assert {"sim.py", "protocol.py", "train.py", "config.py"} <= names
    assert len(list(_sources())) > 100
