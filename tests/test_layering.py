"""The layering rule of STYLE.md, checked on the import statements (AST), not by convention."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "server" / "cram_teleop"
ADAPTER_LIBS = {"zenoh", "viser", "fastapi", "starlette", "uvicorn", "mcap", "httpx"}
CORE_FORBIDDEN = ADAPTER_LIBS | {"threading", "socket", "asyncio", "logging", "os", "time"}


def imports_of(path: Path) -> set[str]:
    """Fully qualified module names a file imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts[: len(parts) - node.level]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{alias.name}" for alias in node.names)
    return out


def modules(layer: str) -> list[Path]:
    return sorted((PKG / layer).rglob("*.py"))


def top(names: set[str]) -> set[str]:
    return {n.split(".")[0] for n in names}


@pytest.mark.parametrize("path", modules("core"), ids=lambda p: p.name)
def test_core_imports_no_outside_world(path):
    names = imports_of(path)
    assert not (top(names) & CORE_FORBIDDEN), f"{path.name} imports {top(names) & CORE_FORBIDDEN}"
    inner = {
        n
        for n in names
        if n.startswith(("cram_teleop.control", "cram_teleop.adapters", "cram_teleop.app"))
    }
    assert not inner, f"core module {path.name} imports outer layers: {inner}"


@pytest.mark.parametrize("path", modules("control"), ids=lambda p: p.name)
def test_control_imports_only_core(path):
    names = imports_of(path)
    assert not (top(names) & ADAPTER_LIBS), f"{path.name} imports {top(names) & ADAPTER_LIBS}"
    inner = {n for n in names if n.startswith(("cram_teleop.adapters", "cram_teleop.app"))}
    assert not inner, f"control module {path.name} imports {inner}"


@pytest.mark.parametrize("path", modules("adapters"), ids=lambda p: p.name)
def test_each_adapter_wraps_one_library(path):
    names = imports_of(path)
    libs = top(names) & ADAPTER_LIBS - {"starlette", "uvicorn"}  # part of the FastAPI stack
    assert len(libs) <= 1, f"{path.name} wraps several libraries: {libs}"
    assert not {n for n in names if n.startswith("cram_teleop.app")}, f"{path.name} imports app"


def test_importing_the_package_has_no_side_effects():
    code = (
        "import sys, threading; import cram_teleop, cram_teleop.cli; "
        "heavy = {'pinocchio', 'zenoh', 'viser', 'fastapi'} & set(sys.modules); "
        "assert not heavy, heavy; assert threading.active_count() == 1"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
