"""The operator console in headless Chromium (Playwright), against a real server.

A simulated gamepad is injected with `page.add_init_script` (a stub of
`navigator.getGamepads` whose axes and buttons the test sets); the effect is checked through
`GET /api/v1/state` with the test's own client, never through the page.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from playwright.sync_api import expect, sync_playwright

from cram_teleop.testing import launch_chromium

pytestmark = pytest.mark.browser


GAMEPAD_STUB = """
window.__pad = { axes: [0, 0, 0, 0], buttons: new Array(17).fill(0) };
navigator.getGamepads = () => [{
  id: "Test pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
  timestamp: performance.now(), axes: window.__pad.axes.slice(),
  buttons: window.__pad.buttons.map((v) => ({ pressed: v > 0.5, touched: v > 0, value: v })),
}];
"""

STOPPED_WITHIN_S = 0.3


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as pw:
        b = launch_chromium(pw)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def console(browser, cram_server):
    """One console page for the module (loading a page costs seconds on a busy machine)."""
    context = browser.new_context()
    pg = context.new_page()
    pg.set_default_timeout(10_000)
    expect.set_options(timeout=10_000)
    pg.add_init_script(GAMEPAD_STUB)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.goto(f"{cram_server.url}/?token={cram_server.token}")
    # expect() polls without eval, which the console's CSP (script-src 'self') forbids
    expect(pg.locator("#link")).to_have_text("online")
    expect(pg.locator("#tick")).not_to_have_text("–")
    try:
        yield pg
    finally:
        context.close()
    assert errors == [], errors


@pytest.fixture
def page(console, cram_client):
    """The console with the pad and keys released, the server enabled and the lease free."""
    console.evaluate("window.__pad.axes.fill(0); window.__pad.buttons.fill(0)")
    cram_client.enable()  # in case starting the browser stalled the drive on a busy machine
    cram_client.release_lease()  # enabling took an expiring one: leave it to the page
    yield console
    console.evaluate("window.__pad.axes.fill(0); window.__pad.buttons.fill(0)")
    console.click("#release-lease")
    deadline = time.monotonic() + 3.0
    while cram_client.lease()["holder"] is not None and time.monotonic() < deadline:
        time.sleep(0.05)


def diagnose(page, client) -> str:
    """What the page and the server say, for assertion messages."""
    s = client.state()
    text = page.text_content("#message")
    return f"server {s['code']} enabled={s['enabled']} lease={s['lease_holder']}; page: {text!r}"


def q_command(client) -> np.ndarray:
    return np.array(client.state()["q_command"])


def ee_position(client) -> np.ndarray:
    return np.array(client.state()["ee"]["position"])


def assert_stops_within(client, t_release: float) -> None:
    """The commanded q no longer changes STOPPED_WITHIN_S after the release."""
    time.sleep(max(0.0, t_release + STOPPED_WITHIN_S - time.monotonic()))
    q_a = q_command(client)
    time.sleep(0.15)
    q_b = q_command(client)
    assert np.abs(q_b - q_a).max() < 1e-6, f"still moving: {np.abs(q_b - q_a).max():.2e}"


def test_console_page_shows_the_status_without_a_scene_when_headless(page, cram_client):
    assert page.text_content("#code") == cram_client.state()["code"]
    assert page.is_visible("#headless") and not page.is_visible("#scene")
    assert "token=" not in page.url  # the token is moved out of the address bar


def test_gamepad_enable_and_stick_move_the_arm_and_release_stops_it(page, cram_client):
    p0 = ee_position(cram_client)
    page.evaluate("window.__pad.axes[1] = -1.0")  # left stick pushed up: +x, enable not held
    time.sleep(0.3)
    assert np.abs(ee_position(cram_client) - p0).max() < 1e-4  # no deadman, no motion
    page.evaluate("window.__pad.buttons[4] = 1")  # hold LB (enable)
    time.sleep(0.6)
    p1 = ee_position(cram_client)
    assert p1[0] - p0[0] > 0.01, diagnose(page, cram_client)  # moved along +x
    page.evaluate("window.__pad.buttons[4] = 0")  # release enable, stick still pushed
    assert_stops_within(cram_client, time.monotonic())


def test_keyboard_hold_moves_the_arm_and_release_stops_it(page, cram_client):
    p0 = ee_position(cram_client)
    page.keyboard.down("q")  # +z while held
    time.sleep(0.6)
    p1 = ee_position(cram_client)
    page.keyboard.up("q")
    t_release = time.monotonic()
    assert p1[2] - p0[2] > 0.01, diagnose(page, cram_client)
    assert_stops_within(cram_client, t_release)


def test_losing_focus_stops_a_held_key(page, cram_client):
    page.keyboard.down("w")
    time.sleep(0.3)
    page.evaluate("window.dispatchEvent(new Event('blur'))")
    t_blur = time.monotonic()
    assert_stops_within(cram_client, t_blur)
    page.keyboard.up("w")


def test_stop_button_latches_estop(page, cram_client):
    page.click("#stop")
    deadline = time.monotonic() + 3.0
    while cram_client.state()["code"] != "ESTOP" and time.monotonic() < deadline:
        time.sleep(0.05)
    state = cram_client.state()
    assert state["code"] == "ESTOP" and state["stop_latched"] is True
    expect(page.locator("#code")).to_have_text("ESTOP")
    time.sleep(0.5)
    assert cram_client.state()["stop_latched"] is True  # latched: stays stopped
