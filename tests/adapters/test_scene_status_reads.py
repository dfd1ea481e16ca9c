"""The scene reads statuses only through their typed view (`control.status_view`).

No module of `adapters/scene` looks a status key up by string (``st["ee"]``,
``status.get("lambda")``): a key renamed or added in `Status` then reaches every read, and
a read of a key that does not exist fails at once (AttributeError) instead of reading None.
A status from a controller of another version (keys missing, a code it does not know) and
one marked CONTROLLER_LOST by the port draw without an error.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.adapters import scene
from cram_teleop.adapters.scene import panel
from cram_teleop.control.ports import controller_gone
from cram_teleop.control.status import POSE, Shape
from cram_teleop.control.status_view import status_view, status_view_fields
from cram_teleop.core.configurations import cram_configurations

SCENE_DIR = Path(scene.__file__).parent
SCALES = panel.GaugeScales(0.27, 0.25, 0.02, 0.1, "harmonic_isotropy")


def status_keys() -> set[str]:
    """Every key of a status as the web side has it, nested ones too, except those of a
    pose (the port's own pose dicts, e.g. the presets, have them)."""
    pose_keys = {f.key for f in POSE.fields}
    keys = set()
    for f in status_view_fields():
        keys.add(f.key)
        if isinstance(f.json, Shape):
            keys |= {g.key for g in f.json.fields} - pose_keys
    return keys


def string_lookups(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, key) of every ``x["key"]`` and ``x.get("key", ...)`` in a module."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript):
            key = node.slice
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "get"
            and node.args
        ):
            key = node.args[0]
        else:
            continue
        if isinstance(key, ast.Constant) and isinstance(key.value, str):
            found.append((node.lineno, key.value))
    return found


def test_the_guard_sees_a_string_lookup_of_a_status_key():
    code = 'a = st["ee"]["position"]\nb = status.get("lambda")\nc = m.get("hmmi", 0)\n'
    hits = [key for _, key in string_lookups(ast.parse(code)) if key in status_keys()]
    assert sorted(hits) == ["ee", "hmmi", "lambda"]


@pytest.mark.parametrize("path", sorted(SCENE_DIR.glob("*.py")), ids=lambda p: p.name)
def test_no_scene_module_reads_a_status_key_by_string(path):
    keys = status_keys()
    hits = [(line, k) for line, k in string_lookups(ast.parse(path.read_text())) if k in keys]
    assert hits == [], f"{path.name}: read through status_view instead: {hits}"


def test_a_status_of_another_version_draws_the_gauges_without_an_error(scene_fake_port):
    full = scene_fake_port.make_status(np.asarray(cram_configurations().q("home")))
    partial = {k: v for k, v in full.items() if k not in ("measures", "loop", "ee")}
    for st, shown in (({}, "?"), ({"code": "NEW_CODE"}, "NEW_CODE"), (partial, "IDLE")):
        text = panel.gauges_html(status_view(st), None, SCALES)
        assert re.search(f'data-testid="status-code">{re.escape(shown)}<', text), text
    gone = panel.gauges_html(status_view(controller_gone(full)), full["measures"], SCALES)
    assert re.search('data-testid="status-code">CONTROLLER_LOST<', gone)
    assert "no status from the controller" in gone
