"""The viser scene in headless Chromium (Playwright), against the real controller and drive.

What an operator does with a mouse: the page renders the robot, dragging the gizmo moves the
end effector, STOP latches ESTOP, and a second browser cannot move the target while the
first holds the control lease. Everything is checked through the controller's status.

One browser process and one page serve the first three tests (a page load costs seconds of
software WebGL); the lease test opens a second page in its own context.

The pages load the scene with viser's own `fixedDpr=0.5` (`PAGE_QUERY`): a quarter of the
pixels to shade in software, where two browsers shared the machine's 2 cores with the
controller and the drive (the lease test took 125 s on a slow CI machine). What is checked
(clicks, drags, the canvas changing, the ellipsoid's share of the view) does not depend on
the resolution: screen points are CSS pixels, canvas reads are compared as fractions.
"""

from __future__ import annotations

import base64
import io
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import sync_playwright

from cram_teleop.adapters.scene import PRESETS, SceneServer, panel, source_of
from cram_teleop.adapters.scene.inputs import GIZMO_SCALE_M
from cram_teleop.control.config import LAMBDA_MAX_M2
from cram_teleop.control.lease import ControlLease
from cram_teleop.core.ik import IKParams
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import wxyz_to_matrix
from cram_teleop.testing import CHROMIUM, free_port, launch_chromium

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1000, "height": 560}
PAGE_QUERY = "?fixedDpr=0.5"
"""viser's fixed device-pixel ratio for the test pages (see the module doc)."""
PAGE_TIMEOUT_S = 30.0


def wait_until(pred, timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())


@pytest.fixture(scope="module")
def scene_live(scene_rig):
    """A SceneServer on the real controller, with its own lease (1 s idle timeout)."""
    lease = ControlLease(idle_timeout_s=1.0)
    scene = SceneServer(scene_rig.client, lease, load_robot(), port=free_port())
    scene.start()
    yield SimpleNamespace(scene=scene, lease=lease, client=scene_rig.client, rig=scene_rig)
    scene.stop()


@pytest.fixture(scope="module")
def scene_playwright():
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: install it (make chromium)")
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def scene_chromium(scene_playwright):
    browser = launch_chromium(scene_playwright)
    try:
        yield browser
    finally:
        browser.close()


def open_page(browser, scene: SceneServer):
    """A new page (own context) on the scene; returns (context, page, its viser client id).

    Loaded means the WebGL canvas and the GUI panel are both visible. If they do not come up
    in time (seen rarely on the 2-core CI machine, while
    another page renders in software), the page is loaded once more before giving up.
    """
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    for attempt in (1, 2):
        before = set(scene.client_ids())
        page.goto(f"{scene.url}/{PAGE_QUERY}", timeout=PAGE_TIMEOUT_S * 1000)
        try:
            page.locator("canvas[data-engine]").wait_for(
                state="visible", timeout=PAGE_TIMEOUT_S * 1000
            )
            # The panel arrives in its own messages after the canvas, and its first render
            # queues behind software WebGL: on a loaded machine it took over 10 s once, and a
            # test's first click then timed out. The page is loaded when both are there.
            page.get_by_role("button", name="STOP", exact=True).wait_for(
                state="visible", timeout=PAGE_TIMEOUT_S * 1000
            )
            break
        except PlaywrightTimeout:
            if attempt == 2:
                raise
    assert wait_until(lambda: set(scene.client_ids()) - before, PAGE_TIMEOUT_S), "no client"
    (cid,) = set(scene.client_ids()) - before
    return context, page, cid


@pytest.fixture(scope="module")
def scene_page(scene_chromium, scene_live):
    context, page, cid = open_page(scene_chromium, scene_live.scene)
    yield page, cid
    context.close()


@pytest.fixture(autouse=True)
def scene_reset(scene_live):
    """Each test starts enabled, idle, with nobody holding the lease."""
    live = scene_live
    info = live.lease.info(time.monotonic())
    if info is not None:
        live.lease.release(info.holder, time.monotonic())
    live.rig.enable()
    yield
    info = live.lease.info(time.monotonic())
    if info is not None:
        live.lease.release(info.holder, time.monotonic())


# --- helpers ----------------------------------------------------------------------------------


def aim_camera(scene: SceneServer, cid: int, look_at, offset=(0.0, -1.0, 0.15)):
    """Point one browser's camera at `look_at` from `look_at + offset`; the reported camera."""
    camera = scene.server.get_clients()[cid].camera
    look_at = np.asarray(look_at, dtype=float)
    position = look_at + np.asarray(offset)
    camera.up_direction = (0.0, 0.0, 1.0)
    camera.position = position
    camera.look_at = look_at
    # the browser echoes its camera back; wait for that report
    assert wait_until(
        lambda: (
            np.allclose(camera.position, position, atol=1e-3)
            and np.allclose(camera.look_at, look_at, atol=1e-3)
        ),
        10,
    )
    time.sleep(0.5)
    return camera


def project(camera, box: dict, point) -> np.ndarray:
    """Page pixel (x, y) of a world point, for a camera (OpenCV: +z forward, fov vertical)
    drawing into the canvas at `box` (CSS pixels; the drawing buffer may be smaller)."""
    R = wxyz_to_matrix(camera.wxyz)
    p = R.T @ (np.asarray(point, dtype=float) - np.asarray(camera.position))
    f = 0.5 * box["height"] / np.tan(0.5 * camera.fov)
    return np.array(
        [
            box["x"] + 0.5 * box["width"] + f * p[0] / p[2],
            box["y"] + 0.5 * box["height"] + f * p[1] / p[2],
        ]
    )


def drag_gizmo_arrow(page, scene: SceneServer, cid: int, pixels: float = 50.0) -> np.ndarray:
    """Drag this browser's gizmo by an arrow with the mouse; returns the world axis dragged.

    Tries the arrows from the longest-looking on screen down, until the scene has received
    the drag (start + updates) from this browser: under load the page may still be drawing
    the previous camera when the first press lands.
    """
    position, wxyz = scene.gizmo_pose(cid)
    # look a little to the right of the gizmo: the panel floats over the canvas's right side
    camera = aim_camera(scene, cid, position + np.array([0.3, 0.0, 0.0]))
    wait_canvas_settled(page)
    R = wxyz_to_matrix(wxyz)
    box = page.locator("canvas[data-engine]").bounding_box()
    origin_px = project(camera, box, position)
    tips = [project(camera, box, position + R[:, k] * GIZMO_SCALE_M) for k in range(3)]
    order = sorted(range(3), key=lambda k: -np.linalg.norm(tips[k] - origin_px))
    for k in order * 2:
        tip = tips[k]
        direction = (tip - origin_px) / np.linalg.norm(tip - origin_px)
        grab = origin_px + 0.55 * (tip - origin_px)
        if not (on_canvas(page, grab) and on_canvas(page, grab + direction * pixels)):
            continue  # under the panel
        before = scene.gizmo_events[cid]
        # few events: each one waits for the page, and a busy software-WebGL page is slow
        page.mouse.move(*grab)
        page.mouse.down()
        for i in range(1, 4):
            page.mouse.move(*(grab + direction * pixels * i / 3))
        page.mouse.up()
        if wait_until(lambda b=before: scene.gizmo_events[cid] >= b + 3, 3.0):
            return R[:, k]
    raise AssertionError("no drag reached the scene")


def on_canvas(page, xy) -> bool:
    """Whether the page point (x, y) hits the 3D canvas (not the panel over it)."""
    return page.evaluate(
        "([x, y]) => !!document.elementFromPoint(x, y)?.matches('canvas[data-engine]')",
        [float(xy[0]), float(xy[1])],
    )


def wait_canvas_settled(page, timeout: float = 8.0) -> None:
    """Wait until two canvas reads 0.3 s apart agree (the page has drawn the current view)."""
    deadline = time.monotonic() + timeout
    last = canvas_image(page)
    while time.monotonic() < deadline:
        time.sleep(0.3)
        now = canvas_image(page)
        if changed_fraction(last, now) < 0.0005:
            return
        last = now


_GRAB_CANVAS = """() => {
  const canvas = [...document.querySelectorAll("canvas")].find((c) => c.dataset.engine);
  return canvas ? canvas.toDataURL("image/png") : null;
}"""


def canvas_image(page) -> np.ndarray:
    """What the WebGL canvas last rendered (viser keeps the drawing buffer), as RGB (h, w, 3).

    Read back in the page rather than with a Playwright screenshot, which waits for a
    compositor frame and stalls when software WebGL shares two cores with other work.
    """
    url = page.evaluate(_GRAB_CANVAS)
    assert url, "no three.js canvas in the page"
    png = base64.b64decode(url.split(",", 1)[1])
    rgba = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"), dtype=np.float64)
    alpha = rgba[..., 3:] / 255.0  # the canvas is transparent where nothing is drawn
    rgb = rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)  # as the page shows it, on white
    return rgb.round().astype(np.int16)


def click(page, locator) -> None:
    """A real mouse click at the element's centre (no wait for animation frames)."""
    locator.wait_for(state="visible", timeout=10_000)
    box = locator.bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)


# --- the tests ----------------------------------------------------------------------------------


def arrived(s: dict) -> bool:
    """At the target within 1 mm and 0.5° (the code may say NEAR_SINGULAR there)."""
    ep, er = s.get("error_position"), s.get("error_rotation")
    return s["target"] is not None and ep is not None and ep < 1e-3 and er < 0.0087


def go_to(live, pose: dict, timeout: float = 25.0) -> dict:
    """Send a target and wait until the arm is there (re-enabling if the drive dropped out)."""
    client = live.client
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        live.rig.enable()
        client.send_target(pose, "test")
        st = client.wait_status(
            lambda s: arrived(s) or not s["enabled"], max(0.1, deadline - time.monotonic())
        )
        if st is not None and arrived(st):
            return st
    raise AssertionError(f"did not converge on {pose}; last status {client.status}")


def changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels that differ visibly (viser may lower the canvas resolution when
    rendering is slow, so b is first resampled to a's size)."""
    if b.shape != a.shape:
        img = Image.fromarray(b.astype(np.uint8)).resize((a.shape[1], a.shape[0]))
        b = np.asarray(img, dtype=np.int16)
    return float((np.abs(a - b).max(axis=2) > 30).mean())


def canvas_changes(page, reference: np.ndarray, timeout: float = 10.0) -> float:
    """Poll the canvas until it differs visibly from `reference`; the changed fraction.

    The scene renders on demand, and a frame of software WebGL can take a while."""
    deadline = time.monotonic() + timeout
    frac = 0.0
    while time.monotonic() < deadline:
        frac = changed_fraction(reference, canvas_image(page))
        if frac > 0.002:
            break
        time.sleep(0.2)
    return frac


def test_the_page_loads_and_the_canvas_renders_the_robot_and_changes_when_it_moves(
    scene_live, scene_page
):
    page, cid = scene_page
    scene = scene_live.scene
    aim_camera(scene, cid, (-0.3, 0.2, 0.9), offset=(1.6, -1.6, 0.6))
    wait_canvas_settled(page)
    shown = canvas_image(page)
    white = np.full_like(shown, 255)
    assert changed_fraction(shown, white) > 0.02, "the canvas is blank"
    # the robot is part of the picture: hiding the commanded layer changes it, and back
    scene._view.command_layer.set_visible(False)
    try:
        assert canvas_changes(page, shown) > 0.002, "the robot is not drawn"
        wait_canvas_settled(page)
        hidden = canvas_image(page)
    finally:
        scene._view.command_layer.set_visible(True)
    assert canvas_changes(page, hidden) > 0.002, "the robot did not come back"
    wait_canvas_settled(page)
    before = canvas_image(page)

    go_to(scene_live, scene._presets["Side"])
    assert canvas_changes(page, before) > 0.005, "the picture did not change as the robot moved"


def test_dragging_the_gizmo_with_the_mouse_moves_the_end_effector(scene_live, scene_page):
    page, cid = scene_page
    scene, client = scene_live.scene, scene_live.client
    start = go_to(scene_live, client.status["ee"])  # hold where it is: a target to drag
    ee0 = np.array(start["ee"]["position"])
    target0 = np.array(start["target"]["position"])
    # the gizmo sits on the target
    assert wait_until(lambda: np.allclose(scene.gizmo_pose(cid)[0], target0, atol=1e-6), 5)

    axis = drag_gizmo_arrow(page, scene, cid)

    me = source_of(cid)
    moved = client.wait_status(
        lambda s: (
            s["source"] == me
            and s["target"] is not None
            and (np.array(s["target"]["position"]) - ee0) @ axis > 0.03
        ),
        10,
    )
    assert moved is not None, f"the drag did not set a target: {client.status}"
    # the end effector follows: it moves along the dragged axis
    followed = client.wait_status(lambda s: (np.array(s["ee"]["position"]) - ee0) @ axis > 0.03, 15)
    assert followed is not None, f"the end effector did not move: {client.status}"


def test_the_stop_button_latches_estop(scene_live, scene_page):
    page, _ = scene_page
    client = scene_live.client
    click(page, page.get_by_role("button", name="STOP", exact=True))
    st = client.wait_status(lambda s: s["code"] == "ESTOP" and s["stop_latched"], 5)
    assert st is not None
    time.sleep(0.3)
    assert client.status["stop_latched"] and not client.status["enabled"]  # latched


def test_a_second_browser_cannot_move_the_target_while_the_first_holds_the_lease(
    scene_live, scene_page, scene_playwright
):
    page_a, cid_a = scene_page
    scene, client, lease = scene_live.scene, scene_live.client, scene_live.lease
    click(page_a, page_a.get_by_role("button", name="Take control", exact=True))
    assert wait_until(lambda: lease.holder(time.monotonic()) == source_of(cid_a), 5)

    # A second browser, not just a second context: each has its own (software) GPU process,
    # so b's WebGL canvas does not queue behind a's rendering; and it is a second operator.
    browser_b = launch_chromium(scene_playwright)
    context_b, page_b, cid_b = open_page(browser_b, scene)
    seen: list[dict] = []  # every status from here on (the listener only appends)
    client.add_status_listener(seen.append)
    try:
        holder_text = f"held by {source_of(cid_a)}"
        page_b.get_by_text(holder_text).first.wait_for(timeout=20_000)
        # a target to protect (set after b's page load, which can starve the drive of CPU)
        before = go_to(scene_live, client.status["ee"])
        target0 = np.array(before["target"]["position"])
        assert wait_until(lambda: np.allclose(scene.gizmo_pose(cid_b)[0], target0, atol=1e-4), 5), (
            f"b's gizmo is not on the target: {scene.gizmo_pose(cid_b)[0]} vs {target0}"
        )

        ignored0 = scene.ignored_updates[cid_b]
        drag_gizmo_arrow(page_b, scene, cid_b)
        assert scene.ignored_updates[cid_b] > ignored0, "b's drag did not arrive"

        time.sleep(1.0)
        window = [st for st in list(seen) if st["tick"] >= before["tick"]]
        assert window, "no status arrived during the drag"
        assert all(st["source"] != source_of(cid_b) for st in window)
        # The target stays put. Under CI load the drive can be judged lost for a moment,
        # which clears the target by design (docs/safety.md): a status without a target must
        # come at or after a DRIVE_LOST or ESTOP one.
        dropout = None
        for st in window:
            if st["code"] in ("DRIVE_LOST", "ESTOP"):
                dropout = dropout or st["code"]
            if st["target"] is None:
                codes = sorted({w["code"] for w in window})
                assert dropout, f"target cleared at tick {st['tick']} with no dropout: {codes}"
            else:
                np.testing.assert_allclose(st["target"]["position"], target0, atol=1e-9)
        assert lease.holder(time.monotonic()) == source_of(cid_a)

        # and b's gizmo is back on the target (on the arm, if a drive dropout cleared it)
        def gizmo_home() -> bool:
            st = client.status
            home = target0 if st["target"] is not None else st["ee"]["position"]
            return np.allclose(scene.gizmo_pose(cid_b)[0], home, atol=1e-4)

        assert wait_until(gizmo_home, 3)
    finally:
        client.remove_status_listener(seen.append)
        context_b.close()
        browser_b.close()
    assert set(PRESETS) >= {"Reach", "Side"}


def lambda_max_in_force(client) -> float:
    cfg = client.get_config(2.0)
    assert cfg is not None, "the controller did not answer the configuration query"
    return float(cfg["ik"]["lambda_max"])


def test_settings_are_explained_at_the_field_confirmed_and_asked_about(scene_live, scene_page):
    page, _ = scene_page
    client = scene_live.client
    default = IKParams().lambda_max
    assert lambda_max_in_force(client) == pytest.approx(default)
    click(page, page.get_by_role("tab", name="Tuning"))
    field = page.get_by_label("λ_max [m²]")
    try:
        # refused: said at the field, in the operator's words, with the valid range
        field.fill("-1")
        refusal = page.get_by_text("maximum damping λ_max = -1 m² refused")
        refusal.wait_for(timeout=10_000)
        text = refusal.text_content()
        assert f"Valid: 0 to {LAMBDA_MAX_M2:g}" in text and "IKParams" not in text
        assert wait_until(lambda: float(field.input_value()) == pytest.approx(default), 5)
        assert lambda_max_in_force(client) == pytest.approx(default)  # nothing was applied

        # suspicious (25x the default, though valid): asked, not applied until confirmed
        field.fill("0.5")
        page.get_by_text("is 25× the default").wait_for(timeout=10_000)
        assert not refusal.is_visible()  # the old rejection is gone from the field
        time.sleep(0.5)
        assert lambda_max_in_force(client) == pytest.approx(default)
        click(page, page.get_by_role("button", name="Apply anyway", exact=True))
        page.get_by_text("maximum damping λ_max set to 0.5 m²").wait_for(timeout=10_000)
        assert lambda_max_in_force(client) == pytest.approx(0.5)

        # an ordinary change is applied at once and confirmed
        field.fill("0.03")
        page.get_by_text("maximum damping λ_max set to 0.03 m²").wait_for(timeout=10_000)
        assert lambda_max_in_force(client) == pytest.approx(0.03)
    finally:
        client.configure({"lambda_max": default}, "test")


def test_an_old_rejection_clears_from_the_control_tab(scene_live, scene_page):
    page, _ = scene_page
    client = scene_live.client
    click(page, page.get_by_role("tab", name="Control"))
    client.report_rejected("a test input refused", "test")
    line = page.get_by_text("last: a test input refused")
    line.wait_for(timeout=10_000)
    line.wait_for(state="hidden", timeout=(panel.FEEDBACK_SHOW_S + 10.0) * 1000)


def test_the_velocity_ellipsoid_is_visible_at_the_default_zoom(scene_live, scene_page):
    page, cid = scene_page
    scene = scene_live.scene
    go_to(scene_live, scene._home)  # the well-conditioned start pose
    initial = scene.server.initial_camera
    look_at = np.asarray(initial.look_at, dtype=float)
    aim_camera(scene, cid, look_at, offset=np.asarray(initial.position, dtype=float) - look_at)
    wait_canvas_settled(page)
    shown = canvas_image(page)
    scene._view.ell_velocity.visible = False
    try:
        assert canvas_changes(page, shown) > 0.0
        wait_canvas_settled(page)
        hidden = canvas_image(page)
    finally:
        scene._view.ell_velocity.visible = True
    # the ellipsoid's footprint on the canvas: it spans at least a tenth of the view's height
    # (at the default zoom a 0.1 m ellipsoid, 2.6 m away, spans about a twentieth)
    ys, xs = np.nonzero(np.abs(shown - hidden).max(axis=2) > 30)
    assert ys.size, "the ellipsoid is not drawn"
    extent_px = max(np.ptp(ys), np.ptp(xs))
    assert extent_px >= 0.1 * shown.shape[0], f"spans {extent_px} px of {shown.shape[0]}"
