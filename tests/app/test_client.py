"""`cram_teleop.client.Client` and the `cram_server` fixture, used the way a user would.

Only the public client and the fixture: no httpx, no app internals.
"""

from __future__ import annotations

import csv
import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.client import (
    Activity,
    AuthError,
    Client,
    ConnectionFailed,
    LeaseConflict,
    Mode,
    NotEnabled,
    StatusCode,
    StatusView,
    StreamError,
    ValidationFailed,
)
from cram_teleop.errors import CramError
from cram_teleop.testing import CramServer, free_port

pytestmark = pytest.mark.slow


def nearby(home: dict, dx: float, dy: float, dz: float) -> dict:
    position = np.array(home["position"]) + np.array([dx, dy, dz])
    return {"position": position.tolist(), "wxyz": home["wxyz"]}


def test_fixture_gives_a_running_server_with_url_token_and_client(cram_server):
    assert cram_server.url.startswith("http://127.0.0.1:")
    assert cram_server.token
    health = cram_server.client.health()
    assert health["controller"] is True and health["drive_connected"] is True


def test_a_test_server_writes_nothing_into_the_working_directory(tmp_path, monkeypatch):
    """The fixture's server (`CramServer` with the fixture's default options) does not record,
    whatever the environment says; asked to, it records where it is told.

    Run from an empty working directory, with CRAM_RECORD=true in the environment: after a
    move and a stop the directory is still empty (no ./data). Catches the helper leaving the
    decision to `serve`'s default (record into ./data), as it did when it dropped every CRAM_*
    variable, CRAM_RECORD=false included.
    """
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CRAM_RECORD", "true")
    with CramServer() as server:
        assert server.data_dir is None
        server.client.move_to(server.home, timeout=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    recordings = tmp_path / "elsewhere"
    with CramServer(record=True, data_dir=recordings) as server:
        assert server.data_dir == recordings
        server.client.move_to(server.home, timeout=10)
    assert [p.suffix for p in recordings.iterdir()] == [".mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere"]


def test_state_reports_joints_pose_and_measures(cram_client):
    s = cram_client.state()
    assert len(s["q_command"]) == 12 and s["enabled"] is True
    assert set(s["ee"]) == {"position", "wxyz"}
    assert 0.0 < s["measures"]["whim"] <= 1.0
    assert s["loop"]["rate_hz"] > 100


def test_status_is_the_state_typed_by_the_status_type(cram_client):
    """`status()` is the state as a `StatusView`: the code a `StatusCode` member, nested
    objects as views, the same values as the dict. The two reads are compared when they are
    of the same controller tick: the code can change between two reads (a clean-clone run
    read CONVERGED, then TRACKING), so reads of different ticks prove nothing."""
    for _ in range(100):  # statuses come at 100 Hz: two reads a few ms apart often share one
        state = cram_client.state()
        view = cram_client.status()
        if view.tick == state["tick"]:
            break
    else:
        raise AssertionError("no two reads of the same tick in 100 tries")
    assert isinstance(view, StatusView)
    assert isinstance(view.code, StatusCode) and isinstance(view.mode, Mode)
    assert view.code == state["code"] and view.enabled is state["enabled"]
    assert len(view.ee.position) == 3 and view.loop.rate_hz > 100
    with cram_client.open_stream(rate=50) as stream:
        assert isinstance(stream.next_status().activity, Activity)
        assert isinstance(stream.latest_status().code, StatusCode)


def test_the_client_s_status_types_are_the_controller_s():
    from cram_teleop.control import status, status_view

    assert StatusCode is status.StatusCode and Activity is status.Activity
    assert Mode is status.Mode and StatusView is status_view.StatusView


def test_move_to_waits_until_reached(cram_client, cram_server):
    result = cram_client.move_to(nearby(cram_server.home, 0.0, 0.02, -0.01), timeout=5)
    assert result["reached"] is True
    assert result["error_position"] <= 5e-4


def test_move_to_accepts_a_position_wxyz_pair_without_waiting(cram_client, cram_server):
    target = nearby(cram_server.home, 0.01, 0.0, 0.0)
    result = cram_client.move_to((target["position"], target["wxyz"]), wait=False)
    assert result["reached"] is None and result["reason"] == "not_waited"


def test_jog_moves_the_end_effector_along_x(cram_client):
    x0 = cram_client.state()["ee"]["position"][0]
    for _ in range(5):  # hold-to-run: refresh the jog faster than its duration
        cram_client.jog(linear=[0.05, 0, 0], duration=0.2)
        time.sleep(0.1)
    time.sleep(0.3)
    x1 = cram_client.state()["ee"]["position"][0]
    assert x1 - x0 > 0.01


def test_jog_joints_moves_one_joint(cram_client):
    q0 = cram_client.state()["q_command"][5]
    for _ in range(3):
        cram_client.jog_joints({5: 0.3}, duration=0.2)
        time.sleep(0.1)
    time.sleep(0.3)
    assert cram_client.state()["q_command"][5] - q0 > 0.03


def test_stop_latches_and_enable_clears(cram_client, cram_server):
    assert cram_client.stop()["code"] == "ESTOP"
    assert cram_client.state()["stop_latched"] is True
    with pytest.raises(NotEnabled, match="enable"):
        cram_client.move_to(cram_server.home, wait=False)
    assert cram_client.enable()["enabled"] is True


def test_configure_returns_the_new_config_and_refuses_invalid_values(cram_client):
    old = cram_client.config()["threshold"]
    try:
        assert cram_client.configure(threshold=0.12)["threshold"] == 0.12
        with pytest.raises(ValidationFailed) as info:
            cram_client.configure(threshold=1.5)
        assert info.value.status_code == 422
        assert info.value.issues[0]["loc"][-1] == "threshold"
    finally:
        cram_client.configure(threshold=old)


def test_config_view_is_the_config_typed_by_the_table_of_tunables(cram_client):
    """Every row of the table is a field, with the flat config's value, in the row's type."""
    from dataclasses import fields

    from cram_teleop.control.tunables import tunables

    flat = cram_client.config()
    view = cram_client.config_view()
    rows = {t.name: t for t in tunables()}
    assert [f.name for f in fields(view) if f.name != "extra"] == list(rows)
    for name, t in rows.items():
        got, want = getattr(view, name), flat.get(name)
        if t.kind == "choice":
            assert isinstance(got, t.choices) and got.value == want, name
        elif t.kind in ("weights", "per_joint"):
            assert np.array_equal(np.array(got, dtype=float), np.array(want, dtype=float)), name
        else:
            assert isinstance(got, float) and got == want, name
    assert dict(view.extra) == {k: v for k, v in flat.items() if k not in rows}
    assert {f.name: f.metadata["unit"] for f in fields(view) if f.name in rows} == {
        name: t.unit for name, t in rows.items()
    }


def test_lease_conflict_names_the_holder(cram_client, cram_server):
    other = Client(cram_server.url, cram_server.token, client_id="other-user")
    try:
        assert cram_client.take_lease()["yours"] is True
        with pytest.raises(LeaseConflict) as info:
            other.move_to(cram_server.home, wait=False)
        assert info.value.holder == "api"
        assert other.stop()["code"] == "ESTOP"  # stopping never needs the lease
        cram_client.enable()
    finally:
        cram_client.release_lease()
        other.close()
    assert cram_client.lease()["holder"] is None


def test_wrong_token_raises_auth_error(cram_server):
    with Client(cram_server.url, "not-the-token") as bad, pytest.raises(AuthError) as info:
        bad.state()
    assert info.value.status_code == 401


def test_stream_yields_states_at_the_requested_rate(cram_client):
    """States in order, one per 50 ms at 20 Hz, the period read from the controller's clock.

    Each pushed state carries the newest status, and the controller publishes one every
    1 / status_rate_hz (10 ms) of its own clock (`time`): two states pushed 50 ms apart are
    4, 5 or 6 status periods apart (quantisation, plus the bus's jitter). A late push moves
    only its own two intervals, so the median interval is 50 ms within one status period;
    a stream at another rate moves it by 10 ms or more. Catches states out of order and a
    stream that ignores `rate`. How steadily it keeps 20 Hz is a speed: `bench/bench_rates.py`.
    """
    rate_hz = 20.0
    status_period = 0.01  # the fixture's server publishes statuses at serve's default 100 Hz
    with cram_client.open_stream(rate=rate_hz) as stream:
        assert stream.hello["rate_hz"] == rate_hz
        states = [stream.next_state() for _ in range(21)]
    ticks = [s["tick"] for s in states]
    times = np.array([s["time"] for s in states])
    assert ticks == sorted(ticks) and np.all(np.diff(times) >= 0)
    median = float(np.median(np.diff(times)))
    assert abs(median - 1.0 / rate_hz) <= status_period + 1e-6, f"median {median * 1e3:.1f} ms"


def test_stream_twist_moves_and_stops_when_released(cram_client):
    with cram_client.open_stream(rate=50) as stream:
        z0 = stream.next_state()["ee"]["position"][2]
        for _ in range(8):
            stream.twist(linear=[0, 0, -0.05])
            time.sleep(0.05)
        stream.twist()  # zero: release
        time.sleep(0.3)
        q_a = np.array(cram_client.state()["q_command"])
        time.sleep(0.15)
        q_b = np.array(cram_client.state()["q_command"])
        z1 = stream.latest_state()["ee"]["position"][2]
    assert z0 - z1 > 0.01
    assert np.abs(q_b - q_a).max() < 1e-6


def test_stream_with_wrong_token_raises_stream_error(cram_server):
    with Client(cram_server.url, "not-the-token") as bad, pytest.raises(StreamError, match="401"):
        bad.open_stream()


def test_unreachable_server_raises_connection_failed():
    closed = f"http://127.0.0.1:{free_port()}"
    with Client(closed, "token", timeout=2) as client, pytest.raises(ConnectionFailed):
        client.health()


def test_client_errors_are_cram_errors():
    for cls in (AuthError, LeaseConflict, NotEnabled, ValidationFailed, StreamError):
        assert issubclass(cls, CramError)
    with pytest.raises(CramError, match="http"):
        Client("127.0.0.1:8000", "t")


def _example(name: str):
    path = Path(__file__).resolve().parents[2] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"example_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_inspection_sweep_example_reaches_every_point(cram_client, cram_server, capsys):
    sweep = _example("inspection_sweep")
    args = ["--url", cram_server.url, f"--token={cram_server.token}", "--rows", "2", "--cols", "1"]
    assert sweep.main([*args, "--step", "0.01", "--timeout", "4"]) == 0
    out = capsys.readouterr().out
    assert out.count("True") == 2


def test_log_measures_example_writes_a_csv_row_per_state(cram_client, cram_server, tmp_path):
    log = _example("log_measures")
    out = tmp_path / "m.csv"
    args = ["--url", cram_server.url, f"--token={cram_server.token}", "--out", str(out)]
    assert log.main([*args, "--rate", "50", "--seconds", "0.5"]) == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 10
    assert 0.0 < float(rows[-1]["whim"]) <= 1.0 and rows[-1]["code"]
