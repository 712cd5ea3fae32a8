"""Faults in the live session: divergence, bad commands, a client gone mid-drag, a killed server."""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from serving import serve_command

from app.cmp.store import cmp_filename
from app.errors import DivergenceError
from app.loadtest import free_port
from app.robot import Robot
from app.server.protocol import SetHandleForce
from app.server.remote import SessionProcess
from app.server.runlog import RunStore
from app.server.session import LiveSession, log_columns
from app.server.state import ServerState

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture()
def session(robot, short_cmp, short_reference, tmp_path):  # type: ignore[no-untyped-def]
    s = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    yield s
    s.stop()


def test_a_diverging_simulation_is_caught_reset_and_logged(session: LiveSession, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    for _ in range(300):
        session.tick()
    real_step = session.plant.step
    calls = {"n": 0}

    def failing_step(tau):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 1:
            raise DivergenceError("injected: qacc is not finite")
        return real_step(tau)

    monkeypatch.setattr(session.plant, "step", failing_step)
    session.tick()
    assert any(e.kind == "divergence" for e in session.events_after(0))
    assert session.plant.t_s == 0.0  # reset to the start of the task
    np.testing.assert_allclose(session.plant.measure().q, session.reference.q_d[0], atol=1e-12)
    assert session.snapshot().sim_t_s == 0.0  # and the readers see it at once
    for _ in range(100):  # and it goes on
        session.tick()
    assert session.plant.t_s > 0.05


def test_bad_commands_are_reported_and_the_loop_goes_on(session: LiveSession) -> None:
    session.submit(SetHandleForce("c", "left", (float("nan"), 0.0, 0.0)))
    session.submit(SetHandleForce("c", "middle", (1.0, 0.0, 0.0)))
    for _ in range(5):
        session.tick()
    errors = [e for e in session.events_after(0) if e.kind == "command_error"]
    assert len(errors) == 2 and "finite" in errors[0].message and "arm" in errors[1].message
    assert not session.plant.push_force_n("left").any()
    session.submit(SetHandleForce("c", "left", (1e6, 0.0, 0.0)))  # huge: clamped, not refused
    session.tick()
    assert np.linalg.norm(session.plant.push_force_n("left")) == pytest.approx(60.0)


def test_a_client_gone_mid_drag_releases_its_force_within_100_ms(session: LiveSession) -> None:
    from app.server.scene import SceneServer

    state = ServerState(data_dir=Path("."), runs=session.runs, session=session, status="running")
    scene = SceneServer(state, "127.0.0.1", 0)  # the callbacks only; no viser server is started
    session.start()
    time.sleep(0.2)
    tcp = session.snapshot().tcp_m[0]
    scene.handles.on_update(11, "left", tcp + np.array([0.0, 0.1, 0.0]))
    deadline = time.monotonic() + 1.0
    while not session.snapshot().applied_n[0].any() and time.monotonic() < deadline:
        time.sleep(0.002)
    assert np.linalg.norm(session.snapshot().applied_n[0]) > 5.0
    t0 = time.monotonic()
    scene.handles.on_disconnect(11)
    while session.snapshot().applied_n[0].any():
        assert time.monotonic() - t0 < 0.1, "the force outlived the client by 100 ms"
        time.sleep(0.001)


def test_a_killed_server_leaves_a_readable_run_log(short_cmp, tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = tmp_path / "data"
    data.mkdir()
    short_cmp[0].save(data / cmp_filename(2.5, False))  # no learning at start-up
    port, viser_port = free_port(), free_port()
    cmd = serve_command(port, viser_port, data)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5.0)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if client.get("/api/health").json()["status"] == "running":
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        r = client.post("/api/runs/start", json={"decimation": 10})
        assert r.status_code == 200, r.text
        time.sleep(2.0)
        os.kill(proc.pid, signal.SIGKILL)  # no clean-up at all
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    store = RunStore(data / "runs")
    runs, broken = store.listing()
    assert broken == []
    assert len(runs) == 1
    rows = list(csv.reader(io.StringIO(store.complete_csv_bytes(runs[0]["run_id"]).decode())))
    assert rows[0] == log_columns(Robot())
    assert len(rows) - 1 >= 100  # 2 s at 100 rows/s, minus at most the last flush window
    assert all(len(r) == len(rows[0]) for r in rows)
    assert all(np.isfinite(float(v)) for v in rows[-1])


# -- the loop process (app.server.remote) ----------------------------------------------------------
@pytest.fixture(scope="module")
def remote(robot: Robot, short_cmp, tmp_path_factory: pytest.TempPathFactory) -> Iterator[SessionProcess]:  # type: ignore[no-untyped-def]
    """A supervised loop process on the short CMP (shared: it takes a few seconds to start)."""
    data = tmp_path_factory.mktemp("remote")
    path = data / cmp_filename(2.5, False)
    short_cmp[0].save(path)
    proc = SessionProcess(robot, path, RunStore(data / "runs"))
    proc.start()
    yield proc
    proc.stop()


def wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_300_events_from_the_loop_process_all_arrive_in_order(remote: SessionProcess) -> None:
    """The web side used to forward events by comparing lengths of a 200-long deque: after the 200th,
    nothing more arrived. Events are numbered now."""
    first = remote.events.last_seq
    for i in range(300):
        remote.submit(SetHandleForce(f"c{i}", "middle", (1.0, 0.0, 0.0)))  # refused: one event each
    assert wait_for(lambda: len(remote.events_after(first)) >= 300, 10.0)
    events = remote.events_after(first)
    assert [e.kind for e in events] == ["command_error"] * 300
    assert [e.seq for e in events] == list(range(first + 1, first + 301))
    assert remote.health().ready
