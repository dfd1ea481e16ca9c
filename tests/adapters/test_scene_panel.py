"""The gauges read the status code as a `StatusCode` and the damping as a `DampingMeasure`.

The expected colours and hints are the ones docs/scene.md promises the operator, written
here by hand (red for a stop, the drive's or the controller's loss; orange for a condition;
blue while tracking; green when converged; grey when idle).
"""

from __future__ import annotations

import re

import pytest

from cram_teleop.adapters.scene import panel
from cram_teleop.control.controller import StatusCode
from cram_teleop.core.ik import DampingMeasure

RED, ORANGE, BLUE, GREEN, GREY = "#e03131", "#f08c00", "#1971c2", "#2f9e44", "#868e96"
BADGE = {
    "ESTOP": RED,
    "DRIVE_LOST": RED,
    "DRIVE_FAULT": RED,
    "CONTROLLER_LOST": RED,
    "COLLISION_STOP": RED,  # the guard held: the arm did not do what was asked
    "INVALID_INPUT": ORANGE,
    "NEAR_COLLISION": ORANGE,
    "HALTED_STALE_INPUT": ORANGE,
    "JOINT_LIMIT": ORANGE,
    "NEAR_SINGULAR": ORANGE,
    "UNREACHABLE": ORANGE,
    "TRACKING": BLUE,
    "CONVERGED": GREEN,
    "IDLE": GREY,
}
SCALES = panel.GaugeScales(0.27, 0.25, 0.02, 0.1, "harmonic_isotropy")
MEASURES = {"harmonic_isotropy": 0.5, "whim": 0.5, "lci": 0.5, "isotropy": 0.5}


def badge(text: str) -> tuple[str, str]:
    """(background colour, text) of the status-code badge."""
    m = re.search(
        r'background:(#[0-9a-f]{6});color:white[^>]*data-testid="status-code">([^<]*)<', text
    )
    assert m is not None, text
    return m.group(1), m.group(2)


def status(code, **changes) -> dict:
    return {"code": code, "drive_connected": True, **changes}


def test_the_table_covers_every_controller_code():
    assert {c.value for c in StatusCode} | {"CONTROLLER_LOST"} == set(BADGE)


@pytest.mark.parametrize("code", sorted(BADGE))
def test_each_code_has_its_badge_colour_whether_it_comes_as_text_or_as_the_enum(code):
    assert badge(panel.gauges_html(status(code), MEASURES, SCALES)) == (BADGE[code], code)
    if code in StatusCode.__members__:
        typed = panel.gauges_html(status(StatusCode(code)), MEASURES, SCALES)
        assert badge(typed) == (BADGE[code], code)


def test_an_unknown_code_is_shown_grey_as_it_came():
    assert badge(panel.gauges_html(status("NEW_CODE"), MEASURES, SCALES)) == (GREY, "NEW_CODE")


@pytest.mark.parametrize(
    ("code", "connected", "hint"),
    [
        ("ESTOP", True, "press Enable to clear it"),
        ("DRIVE_LOST", True, "the drive is back: press Enable"),
        ("DRIVE_LOST", False, None),
        ("CONTROLLER_LOST", False, "no status from the controller"),
        ("TRACKING", True, None),
        ("IDLE", True, None),
    ],
)
def test_the_hint_says_when_enable_is_needed(code, connected, hint):
    text = panel.gauges_html(status(code, drive_connected=connected), MEASURES, SCALES)
    if hint is None:
        assert "press Enable" not in text and "no status from the controller" not in text
    else:
        assert hint in text


@pytest.mark.parametrize("damping", ["harmonic_isotropy", "whim", "lci", "isotropy"])
def test_the_measure_driving_the_damping_is_marked_and_only_it(damping):
    labels = {
        "harmonic_isotropy": "harmonic isotropy",
        "whim": "WHIM",
        "lci": "LCI",
        "isotropy": "Δ isotropy",
    }
    for given in (damping, DampingMeasure(damping)):
        scales = panel.GaugeScales(0.27, 0.25, 0.02, 0.1, given)
        text = panel.gauges_html(status("IDLE"), MEASURES, scales)
        assert text.count("◀ damping") == 1
        assert f"{labels[damping]} ◀ damping" in text
