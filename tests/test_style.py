"""The style rule that a reader of the code relies on: every public function, method and class
of the product (stages/, pipeline/, scripts/) has a docstring, and every public function and
method has type hints on its parameters and its return."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("stages", "pipeline", "scripts")


def _public_definitions(body: list[ast.stmt], owner: str = "") -> list[tuple[str, ast.AST]]:
    """Module- and class-level definitions whose names do not start with an underscore (nested
    functions are a function's own business)."""
    found = []
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
            found.append((f"{owner}{node.name}", node))
        if isinstance(node, ast.ClassDef):
            found += _public_definitions(node.body, f"{owner}{node.name}.")
    return found


def _faults(node: ast.AST) -> list[str]:
    """What a definition lacks: its docstring, and for a function the annotations."""
    faults = [] if ast.get_docstring(node) else ["docstring"]
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
        args = node.args
        named = [a for a in args.posonlyargs + args.args + args.kwonlyargs if a.arg not in ("self", "cls")]
        named += [a for a in (args.vararg, args.kwarg) if a is not None]
        faults += [f"annotation of {a.arg}" for a in named if a.annotation is None]
        if node.returns is None and node.name != "__init__":
            faults.append("return annotation")
    return faults


def _product_files() -> list[Path]:
    return sorted(p for root in PRODUCT for p in (ROOT / root).rglob("*.py"))


@pytest.mark.parametrize("path", _product_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_public_definitions_have_docstrings_and_type_hints(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    missing = {f"{name} (line {node.lineno})": faults for name, node in _public_definitions(tree.body)
               if (faults := _faults(node))}
    assert not missing, f"{path.relative_to(ROOT)}: {missing}"
