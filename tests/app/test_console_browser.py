"""The operator console in headless Chromium (Playwright), against a real server.

A simulated gamepad is injected with `page.add_init_script` (a stub of
`navigator.getGamepads` whose axes and buttons the test sets); the effect is checked through
`GET /api/v1/state` with the test's own client, never through the page.
"""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from playwright.sync_api import expect

from cram_teleop.client import Client
from cram_teleop.core import measures
from cram_teleop.core.ik import IKParams, block_index
from cram_teleop.core.robot import load_robot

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
ROBOT = load_robot()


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
    console.click("#release-control")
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
    # The page shows the stream's newest status, up to one stream period behind the server
    # (a previous test's move may still be settling): compare until both agree.
    deadline = time.monotonic() + 10.0
    shown = server = None
    while time.monotonic() < deadline:
        server = cram_client.state()["code"]
        shown = page.text_content("#code")
        if shown == server:
            break
        time.sleep(0.1)
    assert shown == server, f"the page shows {shown}, the server says {server}"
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
    """A key held when the window loses focus (no keyup ever comes) stops the arm.

    First the held key must be moving the arm (the commanded q still changing just before
    the blur); then, with the key still down, the blur alone must stop it. Catches a console
    that ignores `blur` (the jog would be refreshed for as long as the key is down), and, by
    the first check, a test that passes because the key never moved anything.
    """
    q0 = q_command(cram_client)
    page.keyboard.down("w")  # +y while held
    try:
        deadline = time.monotonic() + 5.0
        while np.abs(q_command(cram_client) - q0).max() < 1e-3 and time.monotonic() < deadline:
            time.sleep(0.05)
        q_a = q_command(cram_client)
        assert np.abs(q_a - q0).max() >= 1e-3, diagnose(page, cram_client)
        time.sleep(0.1)
        q_b = q_command(cram_client)
        assert np.abs(q_b - q_a).max() > 1e-6, "the held key no longer moves the arm"
        page.evaluate("window.dispatchEvent(new Event('blur'))")
        t_blur = time.monotonic()
        assert_stops_within(cram_client, t_blur)
    finally:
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


def test_a_jog_refused_because_another_client_has_control_says_so(page, cram_server, cram_client):
    with Client(cram_server.url, cram_server.token, client_id="other-operator") as other:
        other.take_lease()
        expect(page.locator("#lease")).to_have_text("control: other-operator")
        p0 = ee_position(cram_client)
        page.keyboard.down("w")
        try:
            jog = page.locator("#jogging")
            expect(jog).to_have_text("jog refused: control held by other-operator")
            expect(jog).not_to_have_class("jogging active")
            time.sleep(0.3)
            assert jog.text_content() != "jogging"  # it stays the truth while held
        finally:
            page.keyboard.up("w")
        assert np.abs(ee_position(cram_client) - p0).max() < 1e-4  # and nothing moved
        expect(page.locator("#jogging")).to_have_text("idle")
        other.release_lease()
    # with control free, the same key jogs and the page says so
    page.keyboard.down("w")
    try:
        expect(page.locator("#jogging")).to_have_text("jogging")
    finally:
        page.keyboard.up("w")


BADGE_LOG = """() => {
  const el = document.getElementById("code");
  window.__codeLog = [];
  if (window.__codeObserver) window.__codeObserver.disconnect();
  window.__codeObserver = new MutationObserver(() => window.__codeLog.push(
    [performance.now(), el.textContent, el.className, el.title]));
  window.__codeObserver.observe(el, {childList: true, characterData: true, subtree: true,
                                     attributes: true, attributeFilter: ["class", "title"]});
  window.__releasedAt = null;
  if (!window.__onKeyUp) {
    window.__onKeyUp = (e) => {
      if (window.__releasedAt === null) window.__releasedAt = e.timeStamp;
    };
    window.addEventListener("keyup", window.__onKeyUp, true);
  }
}"""
"""Record every rendering of the status badge (time [ms] of the page, text, class, title) and
the time of the next key release (`window.__releasedAt`)."""

IDLE_WITHIN_S = 2.0
"""Release -> the badge reads IDLE: the braking lasts under 0.1 s (docs/api.md) and the state
stream pushes at 20 Hz; the rest is room for a loaded machine. The bound only separates a
passing braking phase from a code that stays."""
STAYS_S = 1.0


def badge_log(page) -> list[tuple[float, str, str, str]]:
    return [tuple(entry) for entry in page.evaluate("window.__codeLog")]


def test_a_normal_key_release_reads_idle_and_never_a_fault(page, cram_client):
    """Issue 12, item 4: after every normal key release the status stayed HALTED_STALE_INPUT.

    The key must first really jog the arm (activity JOGGING, the commanded q changing); after
    the release the badge reads IDLE, styled as no warning or fault, with activity HOLDING and
    no INPUT_STALE in its title, within IDLE_WITHIN_S, and every rendering over the next
    STAYS_S says the same, as does the server's state sampled over that second. No rendering
    from the release on is styled as a fault.
    """
    q0 = q_command(cram_client)
    page.keyboard.down("q")  # +z while held
    try:
        deadline = time.monotonic() + 5.0
        while np.abs(q_command(cram_client) - q0).max() < 1e-3 and time.monotonic() < deadline:
            time.sleep(0.05)
        state = cram_client.state()
        assert state["activity"] == "JOGGING", diagnose(page, cram_client)
        assert np.abs(np.array(state["q_command"]) - q0).max() >= 1e-3
        page.evaluate(BADGE_LOG)
    finally:
        page.keyboard.up("q")
    badge = page.locator("#code")
    expect(badge).to_have_text("IDLE", timeout=IDLE_WITHIN_S * 1e3)
    # the server's state, sampled for STAYS_S
    end = time.monotonic() + STAYS_S
    while time.monotonic() < end:
        s = cram_client.state()
        assert (s["code"], s["activity"]) == ("IDLE", "HOLDING"), s["code"]
        assert "INPUT_STALE" not in s["conditions"], s["conditions"]
        time.sleep(0.05)
    # the page's renderings, until they cover STAYS_S from the first IDLE one (20 a second)
    released_at = page.evaluate("window.__releasedAt")
    deadline = time.monotonic() + 5.0
    while True:
        log = [entry for entry in badge_log(page) if entry[0] >= released_at]
        first_idle = next(i for i, entry in enumerate(log) if entry[1] == "IDLE")
        after = log[first_idle:]
        if after[-1][0] - after[0][0] >= STAYS_S * 1e3 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert after[-1][0] - after[0][0] >= STAYS_S * 1e3, f"the badge was not re-rendered: {log}"
    faults = [entry for entry in log if "bad" in entry[2].split()]
    assert faults == [], f"a normal release rendered as a fault: {faults}"
    for t, text, cls, title in after:
        assert text == "IDLE" and cls.split() == ["badge", "ok"], (t, text, cls, log)
        assert title.split(" · ")[0] == "HOLDING" and "INPUT_STALE" not in title, title


def test_converged_is_shown_while_near_singular_holds(page, cram_client):
    """Issue 12, item 5: NEAR_SINGULAR hid CONVERGED, so a finished move did not look done.

    With the damping threshold H_0 raised to its largest value (1), the start pose counts as
    near-singular (its Delta_H, computed here with the controller's own Robot, is below 1). A
    1 cm move there must settle: the badge then reads CONVERGED, styled as no warning, and its
    title lists NEAR_SINGULAR alongside, as the state's `conditions` do.
    """
    threshold0 = cram_client.config()["threshold"]
    state = cram_client.state()
    params = IKParams()  # rows and columns of the measure: the defaults, not configurable
    J_base = ROBOT.kinematics(np.array(state["q_command"])).J_base
    block = J_base[block_index(ROBOT.is_revolute, params.rows, params.cols)]
    assert measures.harmonic_isotropy(block) < 1.0  # the start pose counts once H_0 = 1
    target = {
        "position": (np.array(state["ee"]["position"]) + np.array([0.01, 0.0, 0.0])).tolist(),
        "wxyz": state["ee"]["wxyz"],
    }
    try:
        cram_client.configure(threshold=1.0)
        result = cram_client.move_to(target, timeout=20.0)
        assert result["reached"] is True, result
        badge = page.locator("#code")
        expect(badge).to_have_text("CONVERGED")
        expect(badge).to_have_attribute("title", re.compile(r"^CONVERGED\b.*\bNEAR_SINGULAR\b"))
        expect(badge).to_have_class("badge ok")
        s = cram_client.state()
        assert (s["code"], s["activity"]) == ("CONVERGED", "CONVERGED"), s["code"]
        assert "NEAR_SINGULAR" in s["conditions"], s["conditions"]
    finally:
        cram_client.configure(threshold=threshold0)
        cram_client.release_lease()
