"""The layering rule, checked on the import statements (AST), not by convention.

Dependencies point inward only: app -> adapters -> control -> core.

* core: kinematics, measures, the IK step; no outside world (adapter libraries, threads,
  sockets, clocks, logging, env vars) and no outer layer.
* control: the controller and its loop; core only, no adapter.
* adapters: one outside library each; never app.
* research (offline analysis: scripted sessions, the damping comparison, the paper's figures)
  sits beside app, above control: it runs the real controller and loop in simulated time, so it
  may use core and control; from adapters only the session recorder (`adapters.recorder`), so
  that a simulated session is written in the very format the live app records and replays. It
  opens no bus, server or scene (no zenoh, viser, FastAPI, uvicorn, httpx), and never uses app.
  Nothing in core, control or adapters uses research.
* app: wiring and lifetime; it may use every layer (and its libraries), so the rule for app is
  the other way round: nothing outside app uses it, except the command line (`cli.py`, which
  only names app modules to run) and the test helpers (`testing.py`).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "server" / "cram_teleop"
ADAPTER_LIBS = {"zenoh", "viser", "fastapi", "starlette", "uvicorn", "mcap", "httpx", "google"}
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


RESEARCH_ADAPTERS = {"cram_teleop.adapters.recorder"}
"""The only adapter research may use: the session file format."""


@pytest.mark.parametrize("path", modules("research"), ids=lambda p: p.name)
def test_research_uses_core_control_and_the_recorder_only(path):
    names = imports_of(path)
    assert not (top(names) & ADAPTER_LIBS), f"{path.name} imports {top(names) & ADAPTER_LIBS}"
    assert not {n for n in names if n.startswith("cram_teleop.app")}, f"{path.name} imports app"
    adapters = {
        n
        for n in names
        if n.startswith("cram_teleop.adapters")
        and not any(n == a or n.startswith(a + ".") for a in RESEARCH_ADAPTERS)
    }
    assert not adapters, f"research module {path.name} uses adapters {adapters}"


def _package_modules() -> list[Path]:
    return sorted(PKG.rglob("*.py"))


@pytest.mark.parametrize(
    "path",
    [p for p in _package_modules() if p.parts[len(PKG.parts)] in ("core", "control", "adapters")],
    ids=lambda p: str(p.relative_to(PKG)),
)
def test_no_inner_layer_uses_research(path):
    research = {n for n in imports_of(path) if n.startswith("cram_teleop.research")}
    assert not research, f"{path.relative_to(PKG)} uses research: {research}"


APP_USERS = {PKG / "cli.py", PKG / "testing.py"}
"""Outside app, only the command line and the test helpers name app modules."""


@pytest.mark.parametrize(
    "path",
    [p for p in _package_modules() if "app" not in p.relative_to(PKG).parts[:1]],
    ids=lambda p: str(p.relative_to(PKG)),
)
def test_nothing_outside_app_uses_app(path):
    names = imports_of(path) | _named_modules(path)
    app = {n for n in names if n.startswith("cram_teleop.app")}
    if path in APP_USERS:
        return
    assert not app, f"{path.relative_to(PKG)} uses app: {app}"


def _named_modules(path: Path) -> set[str]:
    """Modules named in string constants (the command line imports its commands by name)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant)
        and isinstance(n.value, str)
        and n.value.startswith("cram_teleop.")
    }


def test_the_layer_checks_see_every_layer():
    """Each layer's test has modules to check, and the layers cover the package."""
    for layer in ("core", "control", "adapters", "research", "app"):
        assert modules(layer), layer
    layers = {
        p.relative_to(PKG).parts[0] for p in _package_modules() if len(p.relative_to(PKG).parts) > 1
    }
    assert layers == {"core", "control", "adapters", "research", "app"}, layers


def test_importing_the_package_has_no_side_effects():
    code = (
        "import sys, threading; import cram_teleop, cram_teleop.cli; "
        "heavy = {'pinocchio', 'zenoh', 'viser', 'fastapi'} & set(sys.modules); "
        "assert not heavy, heavy; assert threading.active_count() == 1"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
