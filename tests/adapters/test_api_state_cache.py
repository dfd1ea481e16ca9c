"""`GET /state` serialises each status once (`status_cache`): the answer is what the model
serialises for the status the client has now, never an older one, and its per-request keys
(`age_s`, `fresh`, `lease_holder`) are those of the request's time.

The oracle is the uncached path: `StateOut.model_validate` of the NaN-free status with the
per-request keys, serialised by the model (what FastAPI sent before the cache). The
statuses are real controller ticks (`real_statuses`).
"""

from __future__ import annotations

import json
import math
import threading

import pytest
from fastapi.testclient import TestClient

from cram_teleop.adapters.api import create_app
from cram_teleop.adapters.api.models import StateOut
from cram_teleop.control.lease import ControlLease
from cram_teleop.core.robot import load_robot
from real_statuses import tracking_statuses

TOKEN = "state-cache-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
T0 = 100.0  # [s] the fake clock's start; steps below are sums of binary fractions: exact


def web_status(status) -> dict:
    d = status.to_json()
    d["loop"] = {"rate_hz": 500.0, "period_error_p99_s": 1e-5, "overruns": 0}
    d["controller_connected"] = True
    return d


class SameDictPort:
    """A `ControllerPort` that, like `ControllerClient`, returns the same dict until a new
    status arrives (the case the cache serves from memory). Only what GET /state uses."""

    def __init__(self, clock) -> None:
        self._clock = clock
        self._status: dict | None = None
        self._listeners = []
        self._lock = threading.Lock()

    def publish(self, d: dict) -> None:
        with self._lock:
            self._status = d
        for fn in self._listeners:
            fn(d)

    @property
    def status(self) -> dict | None:
        with self._lock:
            return self._status

    def add_status_listener(self, fn) -> None:
        self._listeners.append(fn)


@pytest.fixture
def rig():
    now = [T0]
    port = SameDictPort(lambda: now[0])
    lease = ControlLease(idle_timeout_s=3.0)
    app = create_app(
        client=port, lease=lease, token=TOKEN, robot=load_robot(), clock=lambda: now[0]
    )
    with TestClient(app, base_url="http://127.0.0.1:8000") as api:
        yield api, port, lease, now


def expected_body(status: dict, age_s, fresh: bool, holder) -> bytes:
    """The uncached serialisation: the model of the NaN-free status and the request's keys."""

    def safe(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: safe(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [safe(x) for x in v]
        return v

    extra = {"age_s": age_s, "fresh": fresh, "lease_holder": holder}
    return (
        StateOut.model_validate({**safe(status), **extra}).model_dump_json(by_alias=True).encode()
    )


STATUSES = tracking_statuses()


def test_cached_state_equals_a_fresh_serialisation_and_follows_each_new_status(rig):
    api, port, _lease, now = rig
    first = web_status(STATUSES[0])  # holding, no target: NaN errors (null in JSON)
    first["error_position"] = float("nan")  # as a status could carry: must become null
    port.publish(first)
    now[0] = T0 + 0.25
    r = api.get("/api/v1/state", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.content == expected_body(first, 0.25, True, None)
    assert r.json()["error_position"] is None

    for k in (60, 120, len(STATUSES) - 1):  # tracking: another tick, other joints, a target
        d = web_status(STATUSES[k])
        now[0] += 0.125
        port.publish(d)  # the status clock stamps it: age 0 at once
        r = api.get("/api/v1/state", headers=AUTH)
        assert r.content == expected_body(d, 0.0, True, None)
        assert r.json()["tick"] == STATUSES[k].tick  # never the previous status's


def test_per_request_keys_change_while_the_status_stays_the_same(rig):
    api, port, lease, now = rig
    d = web_status(STATUSES[-1])
    port.publish(d)
    now[0] = T0 + 0.125
    a = api.get("/api/v1/state", headers=AUTH).json()
    now[0] = T0 + 0.75  # over FRESH_S (0.5 s) since the status: no longer fresh
    lease.acquire("alice", now[0], expiring=True)
    b = api.get("/api/v1/state", headers=AUTH)
    assert (a["age_s"], a["fresh"], a["lease_holder"]) == (0.125, True, None)
    assert b.content == expected_body(d, 0.75, False, "alice")
    assert {k: v for k, v in a.items() if k not in ("age_s", "fresh", "lease_holder")} == {
        k: v for k, v in b.json().items() if k not in ("age_s", "fresh", "lease_holder")
    }


def test_state_keys_keep_the_model_order(rig):
    api, port, _lease, _now = rig
    port.publish(web_status(STATUSES[-1]))
    body = api.get("/api/v1/state", headers=AUTH).json()
    keys = [f.alias or name for name, f in StateOut.model_fields.items()]
    assert list(body) == keys


def test_a_status_that_does_not_validate_is_a_503_not_a_cached_answer(rig):
    api, port, _lease, _now = rig
    good = web_status(STATUSES[-1])
    port.publish(good)
    assert api.get("/api/v1/state", headers=AUTH).status_code == 200
    bad = {**good, "tick": "not a number", "q_command": "nope"}
    port.publish(bad)
    r = api.get("/api/v1/state", headers=AUTH)
    assert r.status_code == 503 and "malformed status" in r.json()["detail"]
    port.publish(good)
    assert json.loads(api.get("/api/v1/state", headers=AUTH).content)["tick"] == good["tick"]
