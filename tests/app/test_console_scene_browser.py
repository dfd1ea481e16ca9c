"""The operator console with its embedded 3D scene, in headless Chromium (software WebGL).

The scene is served from the same host as the console (another port: the same site). Its
software-rendered frames take 0.5 to 1.3 s each on a 2-core machine; in the console's
renderer process they blocked the console's one main thread, and the worker holding a jog
dropped it ("page silent"). The console's `Origin-Agent-Cluster: ?1` gives it a process of
its own: these tests check that the scene runs out of that process, that jogging does not
depend on the scene's render loop, that a click into the 3D view does not silently end
keyboard jogging, and that the header's STOP never moves. The effect of a jog is read
through `GET /api/v1/state` with the test's own client.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time

import numpy as np
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import expect

from cram_teleop.client import Client
from cram_teleop.testing import CramServer

pytestmark = pytest.mark.browser

STOPPED_WITHIN_S = 0.3
"""Release of a held key -> the commanded joints stop changing (a safety deadline)."""
JOG_SPEED_M_S = 0.05
HOLD_S = 3.0
DISTANCE_TOLERANCE = 0.10
"""The issue's acceptance band: 3 s at 0.05 m/s moves 150 mm +- 10 %."""
VIEWPORT = {"width": 1100, "height": 650}


@pytest.fixture(scope="module")
def scene_server():
    """`serve --with-drive-sim` with the viser scene (its own: the shared one is headless),
    with SCHED_FIFO as deployed: at normal priority beside a software-rendering Chromium
    (about 0.8 of the 2 cores) the 500 Hz loop fell to 350-440 Hz, and a jog, one nominal
    period per tick, ran 25-40 % short of its speed in wall-clock time."""
    with CramServer(headless=False, realtime=True) as server:
        yield server


@pytest.fixture(scope="module")
def console(browser, scene_server):
    """One console page with its scene loaded and rendering."""
    context = browser.new_context(viewport=VIEWPORT)
    pg = context.new_page()
    pg.set_default_timeout(30_000)
    expect.set_options(timeout=30_000)
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    # a page whose canvas does not come up (seen rarely on a loaded 2-core machine, while
    # another page renders in software) is loaded once more before giving up
    for attempt in (1, 2):
        pg.goto(f"{scene_server.url}/?token={scene_server.token}", wait_until="domcontentloaded")
        expect(pg.locator("#link")).to_have_text("online")
        expect(pg.locator("#scene")).to_be_visible()
        try:
            pg.frame_locator("#scene").locator("canvas[data-engine]").wait_for(state="visible")
            break
        except PlaywrightTimeout:
            if attempt == 2:
                raise
    expect(pg.locator("#tick")).not_to_have_text("–")
    try:
        yield pg
    finally:
        context.close()
    assert errors == [], errors


@pytest.fixture
def page(console, scene_server):
    """The console, focused, with the server enabled at its start pose and control free."""
    client = scene_server.reset()
    console.bring_to_front()
    console.locator("#frame").focus()
    console.locator("h1").click()  # the page (not the 3D view) has the keyboard
    yield console
    console.keyboard.up("s")
    client.release_lease()


def ee_position(client) -> np.ndarray:
    return np.array(client.state()["ee"]["position"])


def q_command(client) -> np.ndarray:
    return np.array(client.state()["q_command"])


def wait_still(client, timeout: float = 3.0) -> np.ndarray:
    """The commanded q once it no longer changes (two reads 0.15 s apart)."""
    deadline = time.monotonic() + timeout
    q = q_command(client)
    while time.monotonic() < deadline:
        time.sleep(0.15)
        q_next = q_command(client)
        if np.abs(q_next - q).max() < 1e-7:
            return q_next
        q = q_next
    return q


KEY_TIMES_JS = """() => {
  window.__keyTimes = {down: null, up: null};
  // capture phase on the window: before the console's own handlers, stamped with the wall
  // clock the test shares (Date.now() is this machine's clock)
  window.addEventListener("keydown", (e) => {
    if (e.code === "KeyS" && window.__keyTimes.down === null) window.__keyTimes.down = Date.now();
  }, true);
  window.addEventListener("keyup", (e) => {
    if (e.code === "KeyS") window.__keyTimes.up = Date.now();
  }, true);
}"""


class HoldLog:
    """The controller's statuses during a hold, read from the server's stream in a thread: a
    failed hold then says what the arm did (activity, conditions, speed), not only how far it
    went. It asserts nothing itself."""

    def __init__(self, server) -> None:
        self.rows: list[tuple[float, str, tuple, float]] = []
        self.loop: dict = {}  # the controller's loop statistics at the last status
        self._stop = threading.Event()
        self._client = server.client
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        with contextlib.suppress(Exception), self._client.open_stream(50.0) as stream:
            last_p = None
            for st in stream:
                p = np.array(st["ee"]["position"])
                v = 0.0 if last_p is None else float(np.linalg.norm(p - last_p[1]))
                dt = 0.0 if last_p is None else st["time"] - last_p[0]
                last_p = (st["time"], p)
                speed = v / dt if dt > 0 else 0.0
                self.rows.append((st["time"], st["activity"], tuple(st["conditions"]), speed))
                self.loop = st.get("loop") or {}
                if self._stop.is_set():
                    return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def summary(self) -> str:
        if not self.rows:
            return "no status streamed"
        jog = [r for r in self.rows if r[1] == "JOGGING"]
        conds = sorted({c for r in self.rows for c in r[2]})
        gaps = np.diff([r[0] for r in self.rows]) if len(self.rows) > 1 else np.zeros(1)
        speeds = [r[3] for r in jog[1:]]
        return (
            f"{len(self.rows)} statuses, {len(jog)} JOGGING over "
            f"{(jog[-1][0] - jog[0][0]) if jog else 0.0:.2f} s of controller time, "
            f"conditions {conds}, activities {sorted({r[1] for r in self.rows})}, "
            f"largest status gap {gaps.max():.3f} s, median tip speed while jogging "
            f"{1e3 * float(np.median(speeds)) if speeds else 0.0:.1f} mm/s, loop {self.loop}"
        )


def test_the_scene_renders_out_of_the_console_process(console, browser, scene_server):
    """Chromium lists a frame rendered in another process than its page as a target of type
    "iframe" of its own; a frame in its page's process is no target."""
    viser_url = scene_server.client.info()["viser_url"]
    cdp = browser.new_browser_cdp_session()
    try:
        targets = cdp.send("Target.getTargets")["targetInfos"]
    finally:
        cdp.detach()
    frames = [t["url"] for t in targets if t["type"] == "iframe"]
    assert any(url.startswith(viser_url.rstrip("/")) for url in frames), (viser_url, targets)


def test_holding_a_key_for_3_s_moves_150_mm_with_the_scene_rendering(page, scene_server):
    """The hold and the release are timed where the operator's keys arrive: at the page.

    Playwright returns from a key event only once the busy page has taken it, which on a
    loaded machine can be a few hundred ms after the call; the test's own clock around the
    call would charge that to the product. The page stamps both events (`KEY_TIMES_JS`), and
    the 0.3 s stop deadline and the 150 mm run from those stamps: what they cover is the
    console's path (page, worker, WebSocket, server, bus, controller) and the braking.
    """
    client = scene_server.client
    assert page.input_value("#linear-scale") == f"{JOG_SPEED_M_S:g}"
    wait_still(client)
    p0 = ee_position(client)
    page.evaluate(KEY_TIMES_JS)
    seen = HoldLog(scene_server)  # what the controller did during the hold, for the message
    page.keyboard.down("s")  # -x while held
    down_s = page.evaluate("() => window.__keyTimes.down") / 1e3
    time.sleep(max(0.0, down_s + HOLD_S - time.time()))
    page.keyboard.up("s")
    up_s = page.evaluate("() => window.__keyTimes.up") / 1e3
    t0, t1 = down_s, up_s
    # release: motion stops within the deadline
    time.sleep(max(0.0, up_s + STOPPED_WITHIN_S - time.time()))
    q_a = q_command(client)
    time.sleep(0.15)
    q_b = q_command(client)
    p1 = ee_position(client)
    seen.close()
    assert np.abs(q_b - q_a).max() < 1e-6, (
        f"still moving: {np.abs(q_b - q_a).max():.2e}; {seen.summary()}"
    )
    expected = JOG_SPEED_M_S * (t1 - t0)
    moved = p0[0] - p1[0]
    halted = page.text_content("#message")
    assert abs(moved - expected) <= DISTANCE_TOLERANCE * expected, (
        f"moved {moved * 1e3:.1f} mm in {t1 - t0:.2f} s, expected {expected * 1e3:.1f} mm "
        f"+- 10 %; page says {halted!r}; {seen.summary()}"
    )
    assert np.abs(p1[1:] - p0[1:]).max() < 0.1 * expected  # along x only


def test_a_click_in_the_3d_view_says_plainly_that_keys_no_longer_jog(page, scene_server):
    client = scene_server.client
    banner = page.locator("#keys-paused")
    expect(banner).to_be_hidden()
    box = page.locator("#scene").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.6)
    expect(banner).to_be_visible()
    expect(banner).to_contain_text("Keyboard jog paused")
    # the keys now go to the 3D view: no jog, and the page does not claim one
    wait_still(client)
    p0 = ee_position(client)
    page.keyboard.down("s")
    time.sleep(0.5)
    page.keyboard.up("s")
    assert np.abs(ee_position(client) - p0).max() < 1e-4
    expect(page.locator("#jogging")).to_have_text("idle")
    # one click on the banner gives the keyboard back to the jog
    banner.click()
    expect(banner).to_be_hidden()
    page.keyboard.down("s")
    time.sleep(0.5)
    page.keyboard.up("s")
    assert p0[0] - ee_position(client)[0] > 0.01


def test_stop_does_not_move_when_the_control_line_gets_long(page, scene_server):
    stop = page.locator("#stop")
    before = stop.bounding_box()
    long_name = "operator-" + "x" * 55  # the longest client id the API accepts (64)
    with Client(scene_server.url, scene_server.token, client_id=long_name) as other:
        other.take_lease()
        expect(page.locator("#lease")).to_have_attribute(
            "title", f"who has control (the lease): {long_name}"
        )
        after = stop.bounding_box()
        other.release_lease()
    assert after == before, f"STOP moved from {before} to {after}"


def test_one_vocabulary_for_control_in_the_console_and_the_scene(page):
    header = page.locator("header").inner_text()
    for word in ("Take control", "Release control", "Enable", "STOP"):
        assert word in header
    assert not re.search(r"\blease\b", header, re.IGNORECASE)  # one name: "control"
    scene = page.frame_locator("#scene")
    for word in ("Take control", "Release control", "Enable", "STOP"):
        expect(scene.get_by_role("button", name=word, exact=True)).to_have_count(1)
