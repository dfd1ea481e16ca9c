"""The viser scene without a browser: exposure, bad input, the control lease, what is drawn.

Most tests drive a real `SceneServer` (real viser, real websockets) against an in-memory port
(`scene_fake_port`) with raw websocket clients (`scene_raw_client`); the INVALID_INPUT test
uses the real controller and drive processes (`scene_rig`).
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
import viser._messages as vmsg

from cram_teleop.adapters.scene import (
    HOME_Q,
    PRESETS,
    STRAIGHT_Q,
    ScenePortBusy,
    SceneServer,
    panel,
    source_of,
)
from cram_teleop.adapters.scene.scene_view import (
    DRAW_DEADBAND,
    ELLIPSOID_DISPLAY_S,
    ELLIPSOID_MIN_RADIUS_M,
)
from cram_teleop.adapters.scene.server import SCENE_RATE_HZ
from cram_teleop.control.lease import ControlLease
from cram_teleop.core import measures
from cram_teleop.core.ellipsoid import velocity_ellipsoid
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import CramError
from cram_teleop.testing import free_port

NAN = math.nan


def wait_until(pred, timeout: float = 3.0, period: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())


@pytest.fixture
def scene_lease() -> ControlLease:
    return ControlLease(idle_timeout_s=0.5)


@pytest.fixture
def scene(scene_fake_port, scene_lease):
    port = scene_fake_port
    port.push(port.make_status(HOME_Q))
    s = SceneServer(port, scene_lease, load_robot(), port=free_port())
    s.start()
    yield s
    s.stop()


def connected(scene, scene_raw_client, count: int = 1):
    clients = [scene_raw_client(scene.port) for _ in range(count)]
    assert scene.wait_clients(count, 10)
    for c in clients:
        c.owner()  # its gizmo exists
    return clients


def client_id(raw) -> int:
    return int(raw.owner())


# --- exposure -------------------------------------------------------------------------------


def test_binds_127_0_0_1_by_default_on_the_port_asked(scene):
    assert scene.server.get_host() == "127.0.0.1"
    assert scene.port == scene._requested_port
    assert scene.url == f"http://127.0.0.1:{scene.port}"


def test_a_busy_port_fails_with_a_clear_error_instead_of_taking_the_next(scene_fake_port):
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        busy = blocker.getsockname()[1]
        s = SceneServer(scene_fake_port, ControlLease(), load_robot(), port=busy)
        with pytest.raises(ScenePortBusy, match=str(busy)) as info:
            s.start()
        assert isinstance(info.value, CramError)
        with pytest.raises(CramError):
            _ = s.port  # never started: no server left behind on the next port


def test_the_share_url_tunnel_is_refused_even_when_a_client_asks(scene, scene_raw_client):
    (raw,) = connected(scene, scene_raw_client)
    raw.send(vmsg.ShareUrlRequest())
    time.sleep(0.3)
    assert scene.server.request_share_url() is None
    assert scene.server._share_tunnel is None


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "wxyz", "what"),
    [
        ((NAN, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), "non-finite"),
        ((0.0, math.inf, 1.0), (1.0, 0.0, 0.0, 0.0), "non-finite"),
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0), "norm"),
        ((0.0, 0.0, 1.0), (2.0, 0.0, 0.0, 0.0), "norm"),
        ((0.0, 0.0, 1.0), (NAN, 0.0, 0.0, 0.0), "non-finite"),
    ],
)
def test_a_bad_gizmo_update_is_reported_and_sends_no_target(
    scene, scene_fake_port, scene_raw_client, position, wxyz, what
):
    (raw,) = connected(scene, scene_raw_client)
    raw.gizmo("update", position, wxyz)
    rejected = scene_fake_port.wait_call("report_rejected")
    assert rejected is not None and what in rejected[1]
    assert rejected[2] == source_of(client_id(raw))
    time.sleep(0.2)
    assert scene_fake_port.of("send_target") == []
    # and its gizmo snaps back to a finite pose (the target, here the commanded pose)
    ee = scene_fake_port.status["ee"]
    assert wait_until(
        lambda: np.allclose(scene.gizmo_pose(client_id(raw))[0], ee["position"], atol=1e-9)
    )


def test_a_good_gizmo_update_sends_a_copy_of_the_pose(scene, scene_fake_port, scene_raw_client):
    (raw,) = connected(scene, scene_raw_client)
    raw.gizmo("update", (0.1, 0.2, 1.3), (0.0, 1.0, 0.0, 0.0))
    call = scene_fake_port.wait_call("send_target")
    assert call is not None
    pose, source = call[1], call[2]
    assert pose == {"position": [0.1, 0.2, 1.3], "wxyz": [0.0, 1.0, 0.0, 0.0]}
    assert source == source_of(client_id(raw))
    pose["position"][0] = 99.0  # the port's copy is not viser's state
    assert scene.gizmo_pose(client_id(raw))[0][0] != 99.0


# --- the control lease -------------------------------------------------------------------------


def test_a_second_client_cannot_move_the_target_while_the_first_drags(
    scene, scene_fake_port, scene_lease, scene_raw_client
):
    a, b = connected(scene, scene_raw_client, 2)
    ida, idb = client_id(a), client_id(b)
    a.gizmo("start")
    a.gizmo("update", (0.1, 0.1, 1.2))
    assert scene_fake_port.wait_call("send_target", lambda c: c[2] == source_of(ida))
    assert scene_lease.holder(time.monotonic()) == source_of(ida)
    target = {"position": [0.1, 0.1, 1.2], "wxyz": [1.0, 0.0, 0.0, 0.0]}
    scene_fake_port.push(scene_fake_port.make_status(HOME_Q, target=target, source=source_of(ida)))

    b.gizmo("start")
    b.gizmo("update", (-0.5, 0.0, 0.3))
    b.gizmo("end")
    time.sleep(0.3)
    assert [c for c in scene_fake_port.of("send_target") if c[2] == source_of(idb)] == []
    assert scene_lease.holder(time.monotonic()) == source_of(ida)
    # b's gizmo snaps back to the target
    assert wait_until(lambda: np.allclose(scene.gizmo_pose(idb)[0], target["position"]))
    # b's buttons are ignored too, except STOP
    b.gui(scene._inputs.home_button, True)
    b.gui(scene._inputs.stop_button, True)
    assert scene_fake_port.wait_call("stop", lambda c: c[1] == source_of(idb))
    assert [c for c in scene_fake_port.of("send_target") if c[2] == source_of(idb)] == []
    # the panel says who holds it
    assert wait_until(lambda: source_of(ida) in scene._inputs.lease_md.content)


def test_the_lease_lapses_after_the_drag_ends_then_another_client_may_drag(
    scene, scene_fake_port, scene_lease, scene_raw_client
):
    a, b = connected(scene, scene_raw_client, 2)
    ida, idb = client_id(a), client_id(b)
    a.gizmo("start")
    a.gizmo("update", (0.1, 0.1, 1.2))
    a.gizmo("end")
    # after the drag end the lease lapses by itself, idle_timeout_s later
    assert wait_until(lambda: getattr(scene_lease.info(time.monotonic()), "expires_at", None))
    assert scene_lease.holder(time.monotonic()) == source_of(ida)
    assert wait_until(lambda: scene_lease.holder(time.monotonic()) is None, 2.0)
    b.gizmo("start")
    b.gizmo("update", (0.2, 0.1, 1.2))
    assert scene_fake_port.wait_call("send_target", lambda c: c[2] == source_of(idb))


def test_take_control_holds_the_lease_until_release(
    scene, scene_fake_port, scene_lease, scene_raw_client
):
    a, b = connected(scene, scene_raw_client, 2)
    ida, idb = client_id(a), client_id(b)
    a.gui(scene._inputs.take_button, True)
    assert wait_until(lambda: scene_lease.holder(time.monotonic()) == source_of(ida))
    assert scene_lease.info(time.monotonic()).expires_at is None
    b.gui(scene._inputs.take_button, True)
    b.gui(scene._inputs.enable_button, True)
    time.sleep(0.3)
    assert scene_lease.holder(time.monotonic()) == source_of(ida)
    assert scene_fake_port.of("enable") == []
    a.gui(scene._inputs.release_button, True)
    assert wait_until(lambda: scene_lease.holder(time.monotonic()) is None)
    b.gui(scene._inputs.enable_button, True)
    assert scene_fake_port.wait_call("enable", lambda c: c[1] == source_of(idb))


def test_disconnecting_while_dragging_holds_the_current_pose_and_frees_the_lease(
    scene, scene_fake_port, scene_lease, scene_raw_client
):
    (a,) = connected(scene, scene_raw_client)
    ida = client_id(a)
    a.gizmo("start")
    a.gizmo("update", (0.3, 0.1, 1.2))
    assert scene_fake_port.wait_call("send_target", lambda c: c[1]["position"][0] == 0.3)
    moving = scene_fake_port.make_status(
        HOME_Q, target={"position": [0.3, 0.1, 1.2], "wxyz": [1.0, 0.0, 0.0, 0.0]}
    )
    scene_fake_port.push(moving)
    a.close()
    held = scene_fake_port.wait_call(
        "send_target", lambda c: c[1]["position"] == moving["ee"]["position"]
    )
    assert held is not None and held[2] == source_of(ida)
    assert wait_until(lambda: scene_lease.holder(time.monotonic()) is None)
    assert scene.client_ids() == []


def test_buttons_send_targets_presets_from_forward_kinematics(
    scene, scene_fake_port, scene_raw_client
):
    (a,) = connected(scene, scene_raw_client)
    robot = load_robot()
    a.gui(scene._inputs.presets_group, "Straight (singular)")
    call = scene_fake_port.wait_call("send_target")
    T = robot.fk(np.array(PRESETS["Straight (singular)"]))
    np.testing.assert_allclose(call[1]["position"], T[:3, 3], atol=1e-12)
    assert PRESETS["Straight (singular)"] == STRAIGHT_Q == (0.65,) + (0.0,) * 11
    a.gui(scene._inputs.here_button, True)
    ee = scene_fake_port.status["ee"]
    assert scene_fake_port.wait_call("send_target", lambda c: c[1]["position"] == ee["position"])


# --- settings -------------------------------------------------------------------------------------


def test_settings_go_through_configure_and_non_finite_values_are_refused(
    scene, scene_fake_port, scene_raw_client
):
    (a,) = connected(scene, scene_raw_client)
    src = source_of(client_id(a))
    a.gui(scene._tuning.fields["lambda_max"].handle, 0.05)
    assert scene_fake_port.wait_call("configure", lambda c: c[1] == {"lambda_max": 0.05})
    a.gui(scene._tuning.fields["dead_zone"].handle, 30.0)
    call = scene_fake_port.wait_call("configure", lambda c: "dead_zone" in c[1])
    assert call[1]["dead_zone"] == pytest.approx(math.radians(30.0)) and call[2] == src
    a.gui(scene._tuning.fields["damping"].handle, "whim")
    assert scene_fake_port.wait_call("configure", lambda c: c[1] == {"damping": "whim"})
    a.gui(scene._tuning.shortcuts["peg_in_hole"].button, True)
    assert scene_fake_port.wait_call("configure", lambda c: c[1] == {"W": [1.0, 1.0, 10.0]})
    a.gui(scene._tuning.fields["threshold"].handle, NAN)
    rejected = scene_fake_port.wait_call("report_rejected")
    assert rejected is not None and "threshold" in rejected[1]
    assert not [c for c in scene_fake_port.of("configure") if "threshold" in c[1]]
    # the panel is re-synced to the controller's configuration afterwards
    assert wait_until(
        lambda: scene._tuning.fields["lambda_max"].handle.value == pytest.approx(0.02), 3.0
    )


def test_a_non_holder_cannot_change_settings_and_its_change_is_reverted(
    scene, scene_fake_port, scene_lease, scene_raw_client
):
    a, b = connected(scene, scene_raw_client, 2)
    a.gui(scene._inputs.take_button, True)
    assert wait_until(lambda: scene_lease.holder(time.monotonic()) == source_of(client_id(a)))
    b.gui(scene._tuning.fields["null_space_rate"].handle, 3.0)
    time.sleep(0.2)
    assert scene_fake_port.of("configure") == []
    assert wait_until(
        lambda: scene._tuning.fields["null_space_rate"].handle.value == pytest.approx(0.5), 3.0
    )


# --- what is drawn ------------------------------------------------------------------------------


def test_the_ellipsoid_follows_the_commanded_configuration(
    scene, scene_fake_port, scene_raw_client
):
    connected(scene, scene_raw_client)  # frames are drawn while someone watches
    robot = load_robot()
    q = np.array(PRESETS["Side"])
    scene_fake_port.push(scene_fake_port.make_status(q))
    _, J = robot.kinematics(q)
    e = velocity_ellipsoid(measures.jacobian_block(J, robot.is_revolute))
    want = np.maximum(e.radii * ELLIPSOID_DISPLAY_S, ELLIPSOID_MIN_RADIUS_M)
    # the scene sends a scale again only when it moved by more than DRAW_DEADBAND, so the
    # drawn radii are within it of the exact ones (the SVD's own error, ~1e-16 m, is far below)
    assert wait_until(
        lambda: np.max(np.abs(np.subtract(scene._view.ell_velocity.scale, want))) <= DRAW_DEADBAND
    )
    assert wait_until(lambda: not scene._view.ell_short.visible)  # Δ_H = 0.21 > 1.5 H_0


def test_the_short_axis_shows_at_the_straight_singular_start(
    scene, scene_fake_port, scene_raw_client
):
    connected(scene, scene_raw_client)  # frames are drawn while someone watches
    scene_fake_port.push(scene_fake_port.make_status(STRAIGHT_Q))
    assert wait_until(lambda: scene._view.ell_short.visible)
    assert tuple(scene._view.ell_short.color) == (224, 49, 49)  # Δ_H = 0 <= H_0: red
    # the short axis of the straight arm is along z (the arm's own axis)
    R = viser_rotation(scene._view.ell_frame.wxyz)
    assert abs(abs(R[:, 0] @ np.array([0.0, 0.0, 1.0])) - 1.0) < 1e-6


def viser_rotation(wxyz) -> np.ndarray:
    from cram_teleop.core.transforms import wxyz_to_matrix

    return wxyz_to_matrix(wxyz)


def test_the_ghost_shows_the_measured_configuration_and_turns_red_when_the_drive_is_lost(
    scene, scene_fake_port, scene_raw_client
):
    connected(scene, scene_raw_client)
    q = np.array(HOME_Q)
    qm = q.copy()
    qm[2] -= 0.3  # the drive lags
    scene_fake_port.push(scene_fake_port.make_status(q, q_measured=qm))
    robot = load_robot()
    want = robot.frame_poses(qm, ["link_12"])["link_12"][:3, 3]
    ghost, solid = scene._view.ghost_layer, scene._view.command_layer
    assert wait_until(lambda: ghost._last_q is not None and np.allclose(ghost._last_q, qm))
    np.testing.assert_allclose(ghost.link_position("link_12"), want, atol=1e-12)
    assert np.linalg.norm(ghost.link_position("link_12") - solid.link_position("link_12")) > 0.1
    # the instances drawn: the ghost's spheres sit at the measured link origins
    spheres = ghost._batches["sphere"]["handle"]
    assert np.min(np.linalg.norm(np.asarray(spheres.batched_positions) - want, axis=1)) < 1e-6
    scene_fake_port.push(scene_fake_port.make_status(q, q_measured=qm, drive_connected=False))
    assert wait_until(lambda: np.all(np.asarray(spheres.batched_colors) == (255, 90, 90)))


def test_scene_frames_come_from_the_scene_thread_never_faster_than_its_rate(
    scene, scene_fake_port, scene_raw_client
):
    """Frames run in the scene's own thread, paced by its absolute schedule, only when watched.

    The schedule: frame k waits for `next_t`, then `next_t += period`, reset to `now` when it
    fell behind by more than a period. So the next deadline is never earlier than one period
    before the last frame's time, and any k + 1 consecutive frames span at least
    (k - 2) periods, however late some of them were (a loaded machine makes frames late, never
    early). Catches a scene drawing from the caller's (bus) thread, frames while nobody
    watches, and a loop that runs faster than `rate_hz` (a burst, a shortened period). How
    close to 30 Hz it keeps up is a speed: `bench/bench_rates.py` measures it.
    """
    import threading

    seen: list[tuple[float, threading.Thread]] = []
    drawn_by: set[threading.Thread] = set()
    frame, draw = scene._frame, scene._draw

    def recording_frame(now: float) -> None:
        seen.append((now, threading.current_thread()))
        frame(now)

    def recording_draw(st: dict, now: float) -> None:
        drawn_by.add(threading.current_thread())
        draw(st, now)

    scene._frame, scene._draw = recording_frame, recording_draw  # looked up on every call
    f0 = scene.frames
    assert wait_until(lambda: len(seen) >= 10)
    assert scene.frames == f0  # nobody watches: ticks, but no scene work
    connected(scene, scene_raw_client)
    # a status listener call (a bus thread) only stores: it draws nothing itself
    n_seen = len(seen)
    for _ in range(1000):
        scene._on_status(scene_fake_port.status)
    assert threading.current_thread() not in {t for _, t in seen} | drawn_by
    f1 = scene.frames
    assert wait_until(lambda: scene.frames >= f1 + 20 and len(seen) >= n_seen + 40)
    times = np.array([now for now, _ in seen])
    assert {t for _, t in seen} == drawn_by == {scene._thread}
    assert scene._thread is not threading.current_thread()
    period = 1.0 / SCENE_RATE_HZ  # the fixture's rate
    slack = 1e-3  # Event.wait may wake a little before its timeout [s]
    for k in (2, 5, 10, 30):
        spans = times[k:] - times[:-k]
        assert spans.min() >= (k - 2) * period - slack, (k, spans.min())


def test_gauges_show_values_bars_and_the_status_code(scene_fake_port):
    st = scene_fake_port.make_status(
        HOME_Q, code="NEAR_SINGULAR", error_position=0.0123, error_rotation=math.radians(2.0)
    )
    scales = panel.GaugeScales(0.27, 0.25, 0.02, 0.1, "harmonic_isotropy")
    text = panel.gauges_html(st, st["measures"], scales)
    assert "NEAR_SINGULAR" in text and "drive connected" in text
    assert "12.30" in text and "2.00" in text  # mm and degrees
    assert "500.0 / 500" in text
    lost = panel.gauges_html(dict(st, drive_connected=False), None, scales)
    assert "drive LOST" in lost


def test_joint_limit_bars_are_in_mm_and_degrees_and_red_near_a_limit():
    robot = load_robot()
    lim = robot.limits
    q = np.array(HOME_Q)
    q[0] = 1.29  # 10 mm from the top of the rail
    q[5] = math.radians(88.0)
    text = panel.joint_limits_html(q, lim.q_min, lim.q_max, robot.is_revolute)
    assert "1290.0 mm (margin   10.0 mm)" in text
    assert "+88.0° (margin   2.0°)" in text
    assert text.count(panel.BAD) == 2


# --- with the real controller -----------------------------------------------------------------


def test_raw_client_bad_gizmo_updates_change_no_command_and_show_invalid_input(
    scene_rig, scene_raw_client
):
    """Non-finite position and zero quaternion: INVALID_INPUT in the controller's status,
    and the motor commands on the bus stay exactly what they were."""
    import threading

    from cram_teleop.adapters.bus import JointBus

    client = scene_rig.client
    scene_rig.enable()
    commands: list[np.ndarray] = []
    lock = threading.Lock()

    def on_command(cmd) -> None:
        with lock:
            commands.append(np.array(cmd.position))

    bus = JointBus(scene_rig.session, "cram", 12)
    bus.on_command(on_command)
    s = SceneServer(client, ControlLease(), load_robot(), port=free_port())
    s.start()
    try:
        (raw,) = connected(s, scene_raw_client)
        idle = client.wait_status(lambda st: st["target"] is None and st["mode"] == "HOLD", 10)
        assert idle is not None
        assert wait_until(lambda: len(commands) > 10, 5)
        with lock:
            q0 = commands[-1].copy()
            commands.clear()
        rejected0 = idle["rejected"]

        raw.gizmo("update", (NAN, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0))
        st = client.wait_status(
            lambda st: st["rejected"] > rejected0 and st["code"] == "INVALID_INPUT", 5
        )
        assert st is not None and "non-finite" in st["last_rejection"]
        time.sleep(0.06)  # the scene reports at most 20 rejections a second per client
        raw.gizmo("update", (0.0, 0.1, 1.5), (0.0, 0.0, 0.0, 0.0))
        st = client.wait_status(
            lambda st: st["rejected"] > rejected0 + 1 and st["code"] == "INVALID_INPUT", 5
        )
        assert st is not None and "norm" in st["last_rejection"]
        time.sleep(0.3)
        with lock:
            seen = list(commands)
        assert len(seen) > 10
        assert all(np.array_equal(c, q0) for c in seen), "a command changed"
        now = client.status
        assert now["target"] is None and now["mode"] == "HOLD"

        # the same path with a valid pose does reach the controller
        good = now["ee"]["position"]
        raw.gizmo("update", (good[0], good[1], good[2] - 0.01), now["ee"]["wxyz"])
        st = client.wait_status(lambda st: st["target"] is not None, 5)
        assert st is not None and st["source"] == source_of(client_id(raw))
    finally:
        s.stop()
        bus.close()
