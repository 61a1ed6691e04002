"""Package hygiene: one namespace, documented public API, no PyTorch, pxr only in usd_io."""

from __future__ import annotations

import ast
import inspect
import pathlib

import pytest

import warpcage
import warpcage.guidance
import warpcage.usd_io

ROOT = pathlib.Path(__file__).resolve().parents[1]
PUBLIC = (
    [(warpcage, name) for name in warpcage.__all__]
    + [(warpcage.usd_io, name) for name in warpcage.usd_io.__all__]
    + [(warpcage.guidance, name) for name in warpcage.guidance.__all__]
)


@pytest.mark.parametrize("module, name", PUBLIC, ids=[f"{m.__name__}.{n}" for m, n in PUBLIC])
def test_public_names_are_documented_and_typed(module, name):
    obj = getattr(module, name)
    if not (inspect.isfunction(obj) or inspect.isclass(obj)):
        return  # constants
    assert inspect.getdoc(obj), f"{module.__name__}.{name} has no docstring"
    functions = (
        [obj]
        if inspect.isfunction(obj)
        else [
            member
            for attr, member in vars(obj).items()
            if inspect.isfunction(member)
            and (not attr.startswith("_") or (attr == "__init__" and member.__name__ == "__init__"))  # not Protocol's
        ]
    )
    for function in functions:
        if function.__name__ != "__init__":
            assert inspect.getdoc(function), f"{module.__name__}.{name}.{function.__name__} has no docstring"
        signature = inspect.signature(function)
        untyped = [
            p
            for p in signature.parameters.values()
            if p.name not in ("self", "cls")
            and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
            and p.annotation is inspect.Parameter.empty
        ]
        assert not untyped, f"{module.__name__}.{name}.{function.__name__}: untyped {[p.name for p in untyped]}"


def _imports(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_stack_boundaries():
    sources = [
        p
        for folder in ("warpcage", "kernels", "usd_io", "examples", "tests", "bench")
        for p in (ROOT / folder).rglob("*.py")
    ]
    assert sources
    for path in sources:
        imported = _imports(path)
        assert "torch" not in imported or path.parent.name == "bench", f"{path} imports torch"
        if "pxr" in imported and path.parent.name != "tests":  # tests may build USD fixtures directly
            assert path.parent.name == "usd_io", f"{path} imports pxr outside usd_io"


def test_kernels_hold_warp_code_only():
    for path in (ROOT / "kernels").glob("*.py"):
        imported = _imports(path)
        allowed = {"warp", "warpcage", "__future__", "typing"}  # typing: Any, for Warp's generic kernels
        assert imported <= allowed, f"{path} imports {imported - allowed}"


def test_one_namespace():
    """Everything installs under ``warpcage``: no generic top-level ``kernels`` or ``usd_io`` package."""
    import importlib.metadata

    import warpcage.kernels

    assert warpcage.kernels.__name__ == "warpcage.kernels" and warpcage.usd_io.__name__ == "warpcage.usd_io"
    top_level = importlib.metadata.distribution("warpcage").read_text("top_level.txt")
    assert top_level is None or top_level.split() == ["warpcage"]
