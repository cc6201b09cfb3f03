"""The layering of docs/architecture.md, read from the code's own imports.

world_models -> causal (the structure type only); planners -> world_models (never causal);
envs -> world_models (never planners); nothing in the library imports recipes, benchmarks or
Hydra. Of the top-level modules, checks.py (the boundary checks) sits below every subpackage and
imports none; procedure.py sits above them all. One concern per file: none over 500 lines.
"""
import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_cady"
SUBPACKAGES = ("world_models", "causal", "planners", "envs")
ALLOWED = {  # subpackage -> the subpackages (and, for causal, the modules) it may import
    "causal": set(),
    "world_models": {"causal.structure"},
    "planners": {"world_models"},
    "envs": {"world_models"},
}


def internal_imports(path: Path) -> set[str]:
    """``subpackage[.module]`` names of torchrl_cady that ``path`` imports."""
    tree, here = ast.parse(path.read_text()), path.relative_to(PACKAGE).parts[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this file's package
                base = list(here[: len(here) - node.level + 1]) + (node.module.split(".") if node.module else [])
            elif node.module and node.module.startswith("torchrl_cady"):
                base = node.module.split(".")[1:]
            else:
                continue
            found.add(".".join(base[:2]))
        elif isinstance(node, ast.Import):
            found |= {".".join(a.name.split(".")[1:3]) for a in node.names if a.name.startswith("torchrl_cady.")}
    return {name for name in found if name}


@pytest.mark.parametrize("subpackage", SUBPACKAGES)
def test_layering(subpackage):
    for path in sorted((PACKAGE / subpackage).rglob("*.py")):  # a task package's modules too
        for name in internal_imports(path):
            target = name.split(".")[0]
            if target in (subpackage, "checks"):
                continue
            allowed = ALLOWED[subpackage]
            assert target in allowed or name in allowed, f"{path.relative_to(PACKAGE)} imports torchrl_cady.{name}"


def test_checks_import_nothing_of_the_library():
    assert internal_imports(PACKAGE / "checks.py") == set()


def test_planners_know_no_model_internals():
    for path in (PACKAGE / "planners").rglob("*.py"):
        code = re.sub(r'"""(.*?)"""', "", path.read_text(), flags=re.S)  # docstrings may name them
        code = "\n".join(line.split("#")[0] for line in code.splitlines())
        assert not re.search(r"structure|presample_masks|needs_noise|Causal|rollout_step", code), path.name


def test_library_never_imports_hydra_recipes_or_benchmarks():
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(hydra|omegaconf|recipes|benchmarks|utils_cady_mbrl)\b", text, re.M), path


def test_no_library_file_is_over_500_lines():
    sizes = {path.relative_to(PACKAGE): len(path.read_text().splitlines()) for path in PACKAGE.rglob("*.py")}
    assert {path: n for path, n in sizes.items() if n > 500} == {}
