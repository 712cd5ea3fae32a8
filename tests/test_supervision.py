"""The supervisor watches the loop's own ticks: a loop thread that stops is restarted, a failed loop is
recovered by one request, health's tick age is the loop's word, and a start is never left half done."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from inprocess import tick_until_answered
from serving import HANG_S, came_true

import app.server.remote as remote_module
from app.cmp.store import cmp_filename
from app.robot import Robot
from app.server import STATIC_DIR
from app.server.api import create_app
from app.server.protocol import START_DEADLINE_S, CancelStart, PlayTrajectory, StartRecording
from app.server.remote import SessionProcess
from app.server.runlog import RunRecorder, RunStore
from app.server.session import ROLLED_BACK, LiveSession
from app.server.state import ServerState

DIE_ONCE = "loop-thread-dies-once"


def child_whose_loop_thread_dies(spec: Any, commands: Any, out: Any, beat: Any, gate: Any) -> None:
    """The loop process, except that (once, while a marker file exists) its loop thread returns after
    500 ticks: the process lives on and keeps publishing, the loop does not tick."""
    marker = Path(spec.runs_folder).parent / DIE_ONCE
    if marker.exists():
        marker.unlink()
        real_run = LiveSession._run

        def run_then_end(self: LiveSession) -> None:
            stop_at = self.stats.ticks + 500
            original = self._stop.is_set
            self._stop.is_set = lambda: original() or self.stats.ticks >= stop_at  # type: ignore[method-assign]
            real_run(self)

        LiveSession._run = run_then_end  # type: ignore[method-assign]
    remote_module._child(spec, commands, out, beat, gate)


def supervised(robot: Robot, short_cmp: Any, folder: Path, gate: Any = None) -> SessionProcess:
    path = folder / cmp_filename(2.5, False)
    short_cmp[0].save(path)
    return SessionProcess(robot, path, RunStore(folder / "runs"), gate=gate)


GATE_REACHED = "gate-reached"


class NotingGate:
    """A child's gate that leaves a marker file once the child waits at it (it has imported, built its
    robot and loaded the CMP by then)."""

    def __init__(self, gate: Any, marker: Path) -> None:
        self.gate, self.marker = gate, marker

    def wait(self, timeout_s: float) -> bool:
        self.marker.touch()
        return bool(self.gate.wait(timeout_s))


def child_noting_its_gate(spec: Any, commands: Any, out: Any, beat: Any, gate: Any) -> None:
    remote_module._child(spec, commands, out, beat, NotingGate(gate, Path(spec.runs_folder).parent / GATE_REACHED))


@pytest.mark.slow
def test_a_child_launched_behind_its_gate_builds_no_rig_until_the_gate_opens(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """serve launches the loop process while the law still compiles (app.server.app.run_session): the child
    loads what it can and waits, and ticks once the gate opens."""
    monkeypatch.setattr(remote_module, "_child", child_noting_its_gate)  # spawned by reference
    gate = mp.get_context("spawn").Event()
    proc = supervised(robot, short_cmp, tmp_path, gate)
    proc.launch()
    try:
        assert came_true(lambda: (tmp_path / GATE_REACHED).exists()), "the child never reached its gate"
        # a window in which a child that ignored its gate would tick (a busy machine can only hide that)
        assert not came_true(lambda: proc._beat.ticks > 0, 2.0), "the child ticked behind a closed gate"
        assert not proc.health().ready and proc.pid is not None
        gate.set()
        proc.wait_started(HANG_S)
        assert came_true(lambda: proc.snapshot().tick > 0 and proc.health().ready), proc.health()
    finally:
        proc.stop()


@pytest.mark.slow
def test_a_child_waiting_at_its_gate_ends_when_the_session_stops(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A server stopped during a first start's compilation stops its gated loop process with it."""
    monkeypatch.setattr(remote_module, "_child", child_noting_its_gate)
    proc = supervised(robot, short_cmp, tmp_path, mp.get_context("spawn").Event())
    proc.launch()
    assert came_true(lambda: (tmp_path / GATE_REACHED).exists()), "the child never reached its gate"
    child = proc._proc
    proc.stop()
    assert child is not None and not child.is_alive()


@pytest.mark.slow
def test_a_loop_thread_that_stops_ticking_in_a_live_process_is_restarted(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(remote_module, "_child", child_whose_loop_thread_dies)  # spawned by reference
    (tmp_path / DIE_ONCE).touch()
    proc = supervised(robot, short_cmp, tmp_path)
    proc.start()
    try:
        first = proc.pid
        # once the first child's loop thread has stopped (health: not ticking; the supervisor kills the
        # child only later, at TICK_HUNG_S) it applies nothing more: a command sent now is queued in a
        # child that dies with it, and must reach the next child
        assert came_true(lambda: proc.snapshot().tick > 0 and not proc.health().ready, 60.0), proc.health()
        assert proc.restart_count == 0
        assert proc.snapshot().playing
        seq = proc.submit(PlayTrajectory(False))
        assert came_true(lambda: proc.restart_count == 1, 60.0), proc.health()
        restart = [e for e in proc.events_after(0) if e.kind == "loop_restart"]
        assert restart and "stopped ticking" in restart[0].message
        assert came_true(lambda: proc.health().ready, 60.0) and proc.pid != first
        assert came_true(lambda: proc.snapshot().commands_applied >= seq, 60.0), proc.snapshot().commands_applied
        assert proc.snapshot().playing is False  # the queued stop, applied by the restarted loop
        assert not [e for e in proc.events_after(0) if e.kind == "command_dropped"]
    finally:
        proc.stop()


@pytest.mark.slow
def test_a_failed_loop_says_so_and_one_request_recovers_it(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(remote_module, "MAX_RESTARTS", 0)
    proc = supervised(robot, short_cmp, tmp_path)
    proc.start()
    try:
        pid = proc.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert came_true(lambda: proc.health().state == "failed", 10.0)
        state = ServerState(data_dir=tmp_path, runs=proc.runs, session=proc, status="running")
        with TestClient(create_app(state, STATIC_DIR)) as api:
            health = api.get("/api/health").json()
            assert not health["ready"] and "restart" in health["reason"] and "died" in health["reason"]
            answer = api.post("/api/control", json={"action": "restart"})
            assert answer.status_code == 200, answer.text
            assert proc.health().ready and proc.pid != pid
            assert api.get("/api/health").json()["ready"]
            assert api.post("/api/control", json={"action": "pause"}).status_code == 200
    finally:
        proc.stop()


def test_health_reads_the_loops_own_ticks_not_the_publications(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    proc = supervised(robot, short_cmp, tmp_path)
    proc.start()
    try:
        assert came_true(lambda: proc.health().ready, 30.0)
        taken = threading.Event()
        monkeypatch.setattr(proc, "_take", lambda message: taken.set())  # the web side reads nothing more
        ticks = proc._beat.ticks
        ages = []
        deadline = time.monotonic() + 30.0
        while proc._beat.ticks - ticks < 1500 and time.monotonic() < deadline:  # 1.5 s of loop time
            ages.append(proc.health().last_tick_age_s)
            time.sleep(0.02)
        assert taken.is_set() and proc._beat.ticks - ticks >= 1500
        assert proc.health().ready and proc.restart_count == 0
    finally:
        proc.stop()


@pytest.fixture()
def session(robot, short_cmp, short_reference, tmp_path):  # type: ignore[no-untyped-def]
    s = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    yield s
    s.stop()


@pytest.fixture()
def slow_opening(monkeypatch: pytest.MonkeyPatch) -> threading.Event:
    """Run logs open only once the returned event is set (a slow disk), at most 10 s later."""
    real_init = RunRecorder.__init__
    gate = threading.Event()

    def slow_init(self: RunRecorder, *args: Any, **kwargs: Any) -> None:
        gate.wait(10.0)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(RunRecorder, "__init__", slow_init)
    return gate


def test_a_start_that_comes_too_late_is_refused_and_records_nothing(session: LiveSession) -> None:
    late = StartRecording(10, "late", sent_monotonic=time.monotonic() - START_DEADLINE_S - 0.1)
    seq = session.submit(late)
    session.tick()
    result = session.result(seq)
    assert result is not None and not result.ok and result.reason == "timeout"
    assert session.snapshot().recording is None and not list(session.runs.folder.glob("*.csv"))


def test_a_start_the_caller_gave_up_on_is_rolled_back(session: LiveSession, slow_opening: threading.Event) -> None:
    """The run log's files take longer to open than the caller waits: the loop stops it as it arrives."""
    seq = session.submit(StartRecording(10, "slow disk", sent_monotonic=time.monotonic() - START_DEADLINE_S + 0.2))
    for _ in range(20):
        session.tick()
    assert session.result(seq) is None and session.snapshot().commands_applied < seq  # not acknowledged yet
    time.sleep(0.3)
    slow_opening.set()
    tick_until_answered(session, seq)
    result = session.result(seq)
    assert result is not None and not result.ok and result.reason == "timeout"
    session._publish(force=True)
    assert session.snapshot().recording is None and session.snapshot().commands_applied >= seq


def test_a_start_adopted_after_its_caller_was_answered_503_is_rolled_back_by_the_cancel(
    session: LiveSession,
) -> None:
    """The race CI met: the loop adopted a start in time by its own clock, but the web side's wait for the
    snapshot ran out first and answered 503; the CancelStart it then sends stops that recording."""
    seq = session.submit(StartRecording(10, "adopted"))
    tick_until_answered(session, seq)
    result = session.result(seq)
    assert result is not None and result.ok and session.recording_id == result.run_id
    cancel = session.submit(CancelStart(seq))
    session.tick()
    cancelled = session.result(cancel)
    assert cancelled is not None and cancelled.ok and session.recording_id is None
    assert any("rolled back" in e.message for e in session.events_after(0))


def test_a_start_cancelled_while_its_files_open_never_records(
    session: LiveSession, slow_opening: threading.Event
) -> None:
    """The caller was answered 503 and retries at once: the retry is not refused as busy by the start it
    gave up on (which a loaded CI met as a 409), and that start's run log is rolled back once it exists."""
    seq = session.submit(StartRecording(10, "slow disk"))
    session.tick()
    session.submit(CancelStart(seq))
    session.tick()
    result = session.result(seq)
    assert result is not None and not result.ok and result.reason == "timeout"
    retry = session.submit(StartRecording(10, "the retry"))
    session.tick()
    assert session.result(retry) is None  # waiting for its own run log, not refused
    slow_opening.set()
    tick_until_answered(session, retry)
    retried = session.result(retry)
    assert retried is not None and retried.ok, retried
    assert session.recording_id == retried.run_id
    session._publish(force=True)
    assert session.snapshot().recording == retried.run_id
    session.stop()  # waits for every writer
    ended = {m["run_id"]: m["ended"] for m in session.runs.listing()[0]}
    assert ended.pop(retried.run_id) == "stopped"
    assert list(ended.values()) == [ROLLED_BACK]  # the first start's run log, rolled back once it existed


def test_the_run_log_is_opened_off_the_loop_thread(session: LiveSession, monkeypatch: pytest.MonkeyPatch) -> None:
    real_init = RunRecorder.__init__
    threads: list[str] = []

    def spying_init(self: RunRecorder, *args: Any, **kwargs: Any) -> None:
        threads.append(threading.current_thread().name)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(RunRecorder, "__init__", spying_init)
    session.start()
    seq = session.submit(StartRecording(10, "opened elsewhere"))
    assert came_true(lambda: session.result(seq) is not None, 10.0)
    result = session.result(seq)
    assert result is not None and result.ok
    assert threads and threads[0].startswith("run-opener") and threads[0] != "control-loop"


@pytest.mark.slow
def test_a_restart_request_replaces_a_running_loop_and_answers_once_it_ticks(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, tmp_path: Path
) -> None:
    proc = supervised(robot, short_cmp, tmp_path)
    proc.start()
    try:
        assert came_true(lambda: proc.health().ready, 60.0)
        state = ServerState(data_dir=tmp_path, runs=proc.runs, session=proc, status="running")
        with TestClient(create_app(state, STATIC_DIR)) as api:
            for _ in range(2):  # twice: the supervisor never hangs on the killed child's pipe
                pid = proc.pid
                answer = api.post("/api/control", json={"action": "restart"})
                assert answer.status_code == 200, answer.text
                assert proc.pid != pid and proc.health().ready
            assert proc.restart_count == 2
            assert [e.kind for e in proc.events_after(0)].count("loop_restart") >= 2
    finally:
        proc.stop()


STORM_SCRIPT = """
import os, signal, subprocess, sys
from app.server import remote
signal.signal(signal.SIGTERM, remote._on_sigterm)
spam = "import os, signal, sys\\nfor _ in range(20000): os.kill(int(sys.argv[1]), signal.SIGTERM)"
storm = subprocess.Popen([sys.executable, "-c", spam, str(os.getpid())])
while storm.poll() is None:
    remote._terminate.is_set()
print("set" if remote._terminate.is_set() else "not set")
"""


def test_the_loop_process_sigterm_handler_survives_a_storm_of_sigterms() -> None:
    """The child's SIGTERM handler takes no lock: a SIGTERM arriving while the handler runs re-enters it. With
    a threading.Event, whose set() holds a lock, that blocked the main thread for good (a loop process then
    outlived its killed server); 20,000 signals from another process hit that window in a trial run."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", STORM_SCRIPT], capture_output=True, text=True, timeout=HANG_S, cwd=repo,
        env={**os.environ, "PYTHONPATH": str(repo)},
    )  # fmt: skip
    assert out.stdout.strip() == "set", out.stderr[-2000:]
