"""The structure docs/ARCHITECTURE.md promises: every import (lazy ones inside functions
too) goes from a package to a package of a strictly lower layer, so there is no circle and no
arrow back up; and no function of the packages runs over 120 lines without saying why."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: Lowest first; a package may import only packages of lower layers.
LAYERS: list[tuple[str, ...]] = [
    ("scenes",),                                   # data model and the I/O every layer needs
    ("planning", "ingest", "costmaps"),            # planner contract, flights in, cost maps
    ("baselines", "registration", "vlm", "eval"),  # the planners, registration, the evaluator
    ("synthetic",),                                # the sample-world simulator
    ("pipeline",),                                 # the run, the report, the CLI
]
LAYER = {pkg: i for i, names in enumerate(LAYERS) for pkg in names}


def imports_of(pkg: str) -> list[tuple[str, str, int]]:
    """(module file, imported top-level package, line) of every toolkit import in ``pkg``."""
    out = []
    for path in sorted((REPO / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level
                     else [])
            out += [(str(path.relative_to(REPO)), n.split(".")[0], node.lineno) for n in names
                    if n.split(".")[0] in LAYER]
    return out


def test_every_package_is_in_a_layer() -> None:
    found = {p.parent.name for p in REPO.glob("*/__init__.py")} - {"tests", "benchmarks"}
    assert found == set(LAYER), found ^ set(LAYER)


def test_imports_only_go_down() -> None:
    bad = [f"{f}:{line} imports {dst} (layer {LAYER[dst]}) from layer {LAYER[pkg]}"
           for pkg in LAYER for f, dst, line in imports_of(pkg)
           if dst != pkg and LAYER[dst] >= LAYER[pkg]]
    assert not bad, "\n".join(bad)


def test_the_check_sees_real_imports() -> None:
    """The parser finds lazy imports inside functions (the pipeline imports most lazily)."""
    pairs = {(dst, f) for f, dst, _ in imports_of("pipeline")}
    assert ("baselines", "pipeline/run.py") in pairs and ("synthetic", "pipeline/run.py") in pairs
    assert {dst for _, dst, _ in imports_of("scenes")} <= {"scenes"}


MAX_FUNCTION_LINES = 120


def test_no_long_function_without_a_stated_reason() -> None:
    """A function of the packages over 120 lines (def to last line) says why in its docstring
    ("Long because ..."); state machines are small classes instead (docs/ARCHITECTURE.md)."""
    long = []
    for pkg in LAYER:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1  # type: ignore[operator]
                    if n > MAX_FUNCTION_LINES and "Long because" not in (ast.get_docstring(node) or ""):
                        long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "\n".join(long)
