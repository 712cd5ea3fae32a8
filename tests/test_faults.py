"""Faults in the live session: divergence, bad commands, a client gone mid-drag, a killed server."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from inprocess import tick_until_answered
from serving import HANG_S, api_tick, came_true, ready_request, serve_command, wait_for_value, wait_ticks, wait_until

from app.bench.server import free_port
from app.cmp.store import cmp_filename
from app.errors import DivergenceError, StorageError, UnknownNameError
from app.robot import Robot
from app.server import STATIC_DIR
from app.server.api import create_app
from app.server.columns import Column, log_columns
from app.server.protocol import STALL_S, SetHandleForce, StartRecording, StopRecording
from app.server.remote import SessionProcess
from app.server.runlog import QUEUE_ROWS, RunLimits, RunRecorder, RunStore
from app.server.session import SNAPSHOT_EVERY_TICKS, LiveSession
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
    """Within 100 ms of the loop's own time (100 ticks), measured on the published tick counter."""
    from app.server.scene import SceneServer

    state = ServerState(data_dir=Path("."), runs=session.runs, session=session, status="running")
    scene = SceneServer(state, "127.0.0.1", 0)  # the callbacks only; no viser server is started
    session.start()
    wait_ticks(lambda: session.snapshot().tick, 200)
    tcp = session.snapshot().tcp_m[0]
    scene.handles.on_update(11, "left", tcp + np.array([0.0, 0.1, 0.0]))
    wait_until(lambda: session.snapshot().applied_n[0].any(), "the drag never pulled")
    assert np.linalg.norm(session.snapshot().applied_n[0]) > 5.0
    # the snapshot's tick is at most one publication old, so the difference below over-estimates the
    # release's delay (by at most 2 SNAPSHOT_EVERY_TICKS): passing it is the stronger claim
    gone_tick = session.snapshot().tick
    scene.handles.on_disconnect(11)
    released = wait_for_value(session.snapshot, lambda snap: not snap.applied_n[0].any(), "the force stayed")
    assert released.tick - gone_tick <= 100, f"the force outlived the client by {released.tick - gone_tick} ticks"


@pytest.mark.slow
def test_a_killed_server_leaves_a_readable_run_log(short_cmp, tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = tmp_path / "data"
    data.mkdir()
    short_cmp[0].save(data / cmp_filename(2.5, False))  # no learning at start-up
    port, viser_port = free_port(), free_port()
    cmd = serve_command(port, viser_port, data)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5.0)
        assert came_true(lambda: _health(client).get("status") == "running"), "the server did not start"
        r = client.post("/api/runs/start", json={"decimation": 10})
        assert r.status_code == 200, r.text
        wait_ticks(lambda: api_tick(client), 2000)  # two seconds of the loop's time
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
    assert rows[0] == log_columns(Robot().joint_names)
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


def test_300_events_from_the_loop_process_all_arrive_in_order(remote: SessionProcess) -> None:
    """The web side used to forward events by comparing lengths of a 200-long deque: after the 200th,
    nothing more arrived. Events are numbered now."""
    first = remote.events.last_seq
    for i in range(300):
        remote.submit(SetHandleForce(f"c{i}", "middle", (1.0, 0.0, 0.0)))  # refused: one event each
    assert came_true(lambda: len(remote.events_after(first)) >= 300)
    events = remote.events_after(first)
    assert [e.kind for e in events] == ["command_error"] * 300
    assert [e.seq for e in events] == list(range(first + 1, first + 301))
    assert remote.health().ready


# -- the run-log writer: a disk that fills up or turns read-only never freezes the loop -------------
@pytest.fixture()
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 2 MiB tmpfs (the faulty disk of the finding); skipped where mounting is not permitted."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode(errors='replace').strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def live_on(folder: Path, robot: Robot, short_cmp, short_reference, **limits: Any) -> LiveSession:  # type: ignore[no-untyped-def]
    runs = RunStore(folder / "runs", RunLimits(**limits))
    return LiveSession(robot, short_cmp[0], runs, reference=short_reference, limits=runs.limits)


def start_recording(session: LiveSession, decimation: int) -> str:
    seq = session.submit(StartRecording(decimation, "fault test"))
    assert came_true(lambda: session.result(seq) is not None)
    result = session.result(seq)
    assert result is not None and result.ok, result
    run_id = result.run_id
    assert run_id is not None
    if session.running:  # the snapshot (published every 16 ticks) shows it a moment after the answer
        assert came_true(lambda: session.snapshot().recording == run_id)
    return run_id


def fill_the_disk_by_recording(session: LiveSession) -> str:
    """Record every tick until the small tmpfs is full and the recording ends; its run id."""
    run_id = start_recording(session, decimation=1)  # about 1.2 MB/s: the 2 MiB fill in ~2 s
    session.stats.tick_s.clear()
    wait_until(lambda: session.snapshot().recording is None, "the recording did not end on a full disk")
    return run_id


@pytest.mark.benchmark
def test_no_tick_stalls_while_a_full_disk_ends_the_recording(
    tmpfs: Path,
    robot: Robot,
    short_cmp,
    short_reference,  # type: ignore[no-untyped-def]
) -> None:
    """No tick took STALL_S of wall time (a tick that wrote to the full disk would): a figure of the machine's
    load too, so a benchmark; the test below checks the same run in the loop's own time."""
    session = live_on(tmpfs, robot, short_cmp, short_reference, min_free_bytes=0)
    session.start()
    try:
        fill_the_disk_by_recording(session)
        assert max(session.stats.tick_s) < STALL_S
    finally:
        session.stop()


def test_a_full_disk_ends_the_recording_with_truthful_metadata_and_the_loop_goes_on(
    tmpfs: Path,
    robot: Robot,
    short_cmp,
    short_reference,  # type: ignore[no-untyped-def]
) -> None:
    session = live_on(tmpfs, robot, short_cmp, short_reference, min_free_bytes=0)
    session.start()
    try:
        run_id = fill_the_disk_by_recording(session)
        assert came_true(lambda: session.health().ready)
        wait_ticks(lambda: session.stats.ticks, 100)  # and it goes on
        events = [e for e in session.events_after(0) if e.kind == "recording_error"]
        assert events and run_id in events[-1].message and "No space" in events[-1].message
        meta_path = tmpfs / "runs" / f"{run_id}.json"  # the writer thread rewrites it after the loop moved on
        wait_until(lambda: json.loads(meta_path.read_text())["status"] != "recording", "the metadata stayed open")
        meta = json.loads(meta_path.read_text())
        data = (tmpfs / "runs" / f"{run_id}.csv").read_bytes()
        assert meta["status"] == "error" and "No space" in meta["error"] and meta["stopped_utc"]
        assert meta["rows"] == data.count(b"\n") - 1 > 100  # what the file holds, not what was queued
        assert meta["dropped_rows"] >= 0 and meta["bytes"] == data.rfind(b"\n") + 1
    finally:
        session.stop()


def test_a_disk_filled_by_someone_else_ends_the_recording_within_a_second(
    tmpfs: Path,
    robot: Robot,
    short_cmp,
    short_reference,  # type: ignore[no-untyped-def]
) -> None:
    session = live_on(tmpfs, robot, short_cmp, short_reference, min_free_bytes=0)
    session.start()
    try:
        run_id = start_recording(session, decimation=10)
        wait_ticks(lambda: session.stats.ticks, 500)
        with (tmpfs / "filler").open("wb", buffering=0) as filler, contextlib.suppress(OSError):
            for _ in range(4096):  # at most 4 GiB; the 2 MiB tmpfs is full long before
                filler.write(b"x" * 1024)
        full_tick = session.stats.ticks
        ended = wait_for_value(session.snapshot, lambda snap: snap.recording is None, "the recording never ended")
        # within a second of the loop's time (+ one snapshot period: the snapshot may show it late)
        assert ended.tick - full_tick <= 1000 + SNAPSHOT_EVERY_TICKS, ended.tick - full_tick
        errors = [e for e in session.events_after(0) if e.kind == "recording_error"]
        assert errors and run_id in errors[-1].message
        assert came_true(lambda: session.health().ready)
        meta_path = tmpfs / "runs" / f"{run_id}.json"  # the writer thread rewrites it after the loop moved on
        wait_until(lambda: json.loads(meta_path.read_text())["status"] != "recording", "the metadata stayed open")
        meta = json.loads(meta_path.read_text())
        assert meta["status"] == "error" and meta["stopped_utc"]  # written over itself in place
    finally:
        session.stop()


def test_a_read_only_folder_refuses_to_start_a_recording(
    tmpfs: Path,
    robot: Robot,
    short_cmp,
    short_reference,  # type: ignore[no-untyped-def]
) -> None:
    session = live_on(tmpfs, robot, short_cmp, short_reference, min_free_bytes=0)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    seq = session.submit(StartRecording(10, "on a read-only folder"))
    tick_until_answered(session, seq)  # the run log is opened off the loop thread
    refused = session.result(seq)
    assert refused is not None and not refused.ok and refused.reason == "storage"
    assert "Read-only" in refused.detail and str(tmpfs) not in refused.detail  # no server paths
    assert session.snapshot().recording is None
    session.tick()  # and the loop goes on
    assert any(e.kind == "recording_error" for e in session.events_after(0))


def test_a_data_folder_deleted_under_a_recording_ends_it_and_the_next_one_records(
    tmp_path: Path,
    robot: Robot,
    short_cmp,
    short_reference,  # type: ignore[no-untyped-def]
) -> None:
    """The finding: with the data folder deleted while a run recorded, GET /api/runs answered 500 for good
    and every later start was refused (the runs folder was not there to hold its files)."""
    data = tmp_path / "data"
    session = live_on(data, robot, short_cmp, short_reference, min_free_bytes=0)
    session.start()
    try:
        first = start_recording(session, decimation=1)
        wait_ticks(lambda: session.stats.ticks, 200)
        shutil.rmtree(data)
        assert session.runs.listing() == ([], [])  # its runs are gone, and the list says so
        stop = session.submit(StopRecording(first))
        assert came_true(lambda: session.result(stop) is not None)
        wait_until(lambda: session.snapshot().recording is None, "the deleted run never ended")
        wait_until(  # reported, whether the writer met the deleted log before the stop or at it
            lambda: any(
                e.kind == "recording_error" and first in e.message and "its log was deleted" in e.message
                for e in session.events_after(0)
            ),
            "the deleted run's end was not reported",
        )
        second = start_recording(session, decimation=10)  # into the runs folder made again
        wait_ticks(lambda: session.stats.ticks, 200)
        stop = session.submit(StopRecording(second))
        assert came_true(lambda: session.result(stop) is not None)
        wait_until(lambda: session.runs.meta(second)["status"] == "stopped", "the second run's log stayed open")
        runs, broken = session.runs.listing()
        assert [r["run_id"] for r in runs] == [second] and broken == []
        csv_text = session.runs.csv_path(second).read_text()
        assert csv_text.startswith("t_s,") and csv_text.count("\n") > 10
        assert session.health().ready
    finally:
        session.stop()
    state = ServerState(data_dir=data, runs=session.runs, status="running")
    with TestClient(create_app(state, STATIC_DIR)) as client:  # and the API lists a folder deleted again
        shutil.rmtree(data)
        answer = client.get("/api/runs")
        assert answer.status_code == 200, answer.text
        assert answer.json()["runs"] == []


CAPS = [({"max_bytes": 60_000}, "size cap"), ({"max_duration_s": 0.5}, "duration cap")]


@pytest.mark.parametrize(("limits", "ended"), CAPS)
def test_a_recording_ends_at_its_cap(  # type: ignore[no-untyped-def]
    tmp_path: Path, robot: Robot, short_cmp, short_reference, limits: dict[str, Any], ended: str
) -> None:
    session = live_on(tmp_path, robot, short_cmp, short_reference, min_free_bytes=0, **limits)
    session.start()
    try:
        run_id = start_recording(session, decimation=1)
        assert came_true(lambda: session.snapshot().recording is None)
        meta_path = tmp_path / "runs" / f"{run_id}.json"
        wait_until(lambda: json.loads(meta_path.read_text())["stopped_utc"], "the capped run was not completed")
        meta = json.loads(meta_path.read_text())
        assert meta["status"] == "capped" and meta["ended"].startswith(ended) and meta["stopped_utc"]
        data = (tmp_path / "runs" / f"{run_id}.csv").read_bytes()
        assert meta["rows"] == data.count(b"\n") - 1 and meta["bytes"] == len(data)
        if "max_bytes" in limits:
            assert limits["max_bytes"] <= meta["bytes"] < limits["max_bytes"] + 2000  # at most one row more
        assert any(e.kind == "recording" and ended in e.message for e in session.events_after(0))
    finally:
        session.stop()


def test_too_little_free_space_refuses_to_start(tmp_path: Path, robot: Robot, short_cmp, short_reference) -> None:  # type: ignore[no-untyped-def]
    session = live_on(tmp_path, robot, short_cmp, short_reference, min_free_bytes=1 << 60)
    seq = session.submit(StartRecording(10))
    tick_until_answered(session, seq)
    result = session.result(seq)
    assert result is not None and not result.ok and result.reason == "storage" and "free" in result.detail
    assert session.snapshot().recording is None and not list((tmp_path / "runs").iterdir())


@pytest.mark.parametrize("when", ["while it records", "just before its stop"])
def test_a_run_whose_log_is_deleted_ends_in_error_and_leaves_no_metadata(tmp_path: Path, when: str) -> None:
    """Its metadata would list a run without its log (the runs folder, made again, would hold only that)."""
    store = RunStore(tmp_path / "runs", RunLimits(min_free_bytes=0))
    rec = RunRecorder(store, [Column("a", "1", "first")], {}, 1, store.limits)
    rec.append(np.array([1.0]))
    store.csv_path(rec.run_id).unlink()
    if when == "while it records":  # the writer meets it at its next flush and ends the run by itself
        wait_until(lambda: rec.ended is not None, "the writer went on into a deleted log")
    rec.stop()
    meta = rec.join(HANG_S)
    assert meta["status"] == "error" and meta["ended"] == "write error: its log was deleted"
    assert rec.failed_after_stop == (when == "just before its stop")  # the session reports that one itself
    assert not store.meta_path(rec.run_id).exists()
    assert store.listing() == ([], [])


def test_a_stuck_writer_never_blocks_the_hand_off(tmp_path: Path) -> None:
    """The writer thread stalls (a hung disk): append and stop stay non-blocking, rows are dropped and counted."""
    store = RunStore(tmp_path / "runs", RunLimits(min_free_bytes=0))
    columns = [Column("a", "1", "first"), Column("b", "1", "second")]
    rec = RunRecorder(store, columns, {}, 1, store.limits)
    gate = threading.Event()
    real_write = rec._csv.write

    def stuck_write(text: str) -> int:
        gate.wait()  # stuck until the test lets it go
        return real_write(text)

    rec._csv.write = stuck_write  # type: ignore[method-assign]
    row = np.array([1.0, 2.0])

    def hand_off() -> None:
        for _ in range(QUEUE_ROWS + 2000):  # 2000 more than the queue holds, while the writer takes none
            rec.append(row)
        rec.stop()

    producer = threading.Thread(target=hand_off, daemon=True)
    producer.start()
    try:  # a blocking hand-off would wait for the writer, which waits for the gate: it would never end
        producer.join(HANG_S)
        assert not producer.is_alive(), "append or stop waited for the stuck writer"
    finally:
        gate.set()
    meta = rec.join(10.0)
    assert meta["dropped_rows"] >= 2000 - 1 and meta["rows"] + meta["dropped_rows"] == QUEUE_ROWS + 2000
    assert meta["status"] == "stopped" and meta["stopped_utc"]


# -- bad files never become 500s -------------------------------------------------------------------
def test_broken_run_metadata_is_listed_as_broken_and_never_served(tmp_path: Path) -> None:
    store = RunStore(tmp_path / "runs")
    good = "run-20260101-000000-aaaaaa"
    (store.folder / f"{good}.json").write_text(json.dumps({"run_id": good, "rows": 3, "columns": ["t_s"]}))
    (store.folder / f"{good}.csv").write_text("t_s\n0\n1\n2\n")
    broken = {
        "run-20260101-000001-bbbbbb": '{"run_id": "run-20260101-000001-bbbbbb", "rows": "many"}',  # wrong type
        "run-20260101-000002-cccccc": "{not json",
        "run-20260101-000003-dddddd": '{"run_id": "run-20990101-000000-ffffff"}',  # another run's id
        "run-20260101-000004-eeeeee": "[1, 2]",
    }
    for run_id, text in broken.items():
        (store.folder / f"{run_id}.json").write_text(text)
    runs, bad = store.listing()
    assert [r["run_id"] for r in runs] == [good]
    assert sorted(b.name for b in bad) == sorted(f"{r}.json" for r in broken)
    for run_id in broken:
        with pytest.raises(StorageError) as err:
            store.meta(run_id)
        assert str(tmp_path) not in str(err.value)
    with pytest.raises(UnknownNameError) as missing:
        store.meta("run-20260101-000009-999999")
    assert good not in str(missing.value)  # a 404 lists no other run ids


def test_runs_are_found_through_the_index_not_a_scan(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = RunStore(tmp_path / "runs")
    for i in range(3000):
        run_id = f"run-20260101-{i // 60:04d}{i % 60:02d}-abcdef"
        (store.folder / f"{run_id}.json").write_text(json.dumps({"run_id": run_id, "rows": i}))
    assert len(store.listing()[0]) == 3000
    reads, scans = counting(monkeypatch, Path, "read_text"), counting(monkeypatch, Path, "glob")
    for _ in range(40):  # the finding: 40 lookups of unknown runs took 32 s (each read the folder's files)
        with pytest.raises(UnknownNameError):
            store.meta("run-20260101-999999-000000")
    assert (reads, scans) == ([], [])  # an unknown run is not looked for among the files
    store.listing()  # nothing changed: no file is parsed again
    assert (reads, scans) == ([], [])


def counting(monkeypatch: pytest.MonkeyPatch, cls: type, name: str) -> list[tuple[Any, ...]]:
    """Record every call of cls.name (it still runs) in the returned list."""
    calls: list[tuple[Any, ...]] = []
    real = getattr(cls, name)

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(cls, name, counted)
    return calls


def test_retention_keeps_the_newest_runs(tmp_path: Path) -> None:
    store = RunStore(tmp_path / "runs", RunLimits(keep_runs=3, min_free_bytes=0))
    for i in range(6):
        run_id = f"run-20260101-00000{i}-abcdef"
        (store.folder / f"{run_id}.json").write_text(json.dumps({"run_id": run_id}))
        (store.folder / f"{run_id}.csv").write_text("t_s\n")
    deleted = store.prune(keep="run-20260101-000000-abcdef")  # the oldest is the one recording
    assert len(deleted) == 3 and "run-20260101-000000-abcdef" not in deleted
    assert [r["run_id"] for r in store.listing()[0]] == [
        "run-20260101-000005-abcdef",
        "run-20260101-000004-abcdef",
        "run-20260101-000000-abcdef",
    ]
    assert not (store.folder / "run-20260101-000001-abcdef.csv").exists()


# -- supervision: a dead or stalled loop process --------------------------------------------------
def test_a_killed_loop_process_is_restarted_and_its_recording_marked(remote: SessionProcess) -> None:
    old_pid, restarts = remote.pid, remote.restart_count
    assert old_pid is not None
    seq = remote.submit(StartRecording(10, "killed"))
    assert came_true(lambda: remote.result(seq) is not None)
    result = remote.result(seq)
    assert result is not None and result.ok and result.run_id
    assert came_true(lambda: remote.snapshot().recording == result.run_id)
    wait_ticks(lambda: remote.snapshot().tick, 500)
    os.kill(old_pid, signal.SIGKILL)
    assert came_true(lambda: not remote.health().ready, 1.0)  # health tells the truth at once
    # (on a loaded machine it may first read "stalled": the loop missed the CPU before it was killed)
    assert came_true(lambda: remote.health().state in ("dead", "restarting")), remote.health()
    assert came_true(lambda: remote.health().ready), remote.health()
    assert remote.pid != old_pid and remote.restart_count == restarts + 1
    assert remote.snapshot().recording is None  # the new loop runs its CMP afresh
    kinds = [e.kind for e in remote.events_after(0)]
    assert "loop_restart" in kinds and "recording_error" in kinds
    meta = remote.runs.meta(result.run_id)
    assert meta["status"] == "interrupted" and meta["stopped_utc"] and "died" in meta["ended"]
    data = remote.runs.complete_csv_bytes(result.run_id)
    assert meta["rows"] == data.count(b"\n") - 1 > 0
    seq = remote.submit(StartRecording(10, "after the restart"))  # and it takes commands again
    assert came_true(lambda: remote.result(seq) is not None)
    after = remote.result(seq)
    assert after is not None and after.ok and after.run_id
    stop = remote.submit(StopRecording(after.run_id))
    assert came_true(lambda: remote.result(stop) is not None)


@pytest.mark.slow
def test_a_loop_process_starts_again_with_its_cmp_when_the_data_folder_is_gone(
    robot: Robot,
    short_cmp,
    tmp_path: Path,  # type: ignore[no-untyped-def]
) -> None:
    """The finding: with the data folder deleted while the server ran, a loop process that died was started
    again from the CMP's file, which was gone. It died four times, the loop failed for good, and the
    restart that health recommends failed the same way."""
    data = tmp_path / "data"
    path = data / cmp_filename(2.5, False)
    data.mkdir()
    short_cmp[0].save(path)
    proc = SessionProcess(robot, path, RunStore(data / "runs"))
    proc.start()
    try:
        shutil.rmtree(data)
        for attempt, cmp_name in enumerate((path.stem, "carried")):
            if attempt == 1:  # the CMP a SetCmp sent is the one a loop started again runs
                proc.carry_cmp(cmp_name, short_cmp[0])
            old_pid, restarts = proc.pid, proc.restart_count
            assert old_pid is not None
            os.kill(old_pid, signal.SIGKILL)
            assert came_true(lambda: proc.pid != old_pid and proc.health().ready), proc.health()  # noqa: B023
            assert proc.restart_count == restarts + 1
            assert proc.snapshot().cmp == cmp_name
            wait_ticks(lambda: proc.snapshot().tick, 200)
        proc.restart()  # and the restart a user asks for
        assert came_true(lambda: proc.health().ready), proc.health()
        assert proc.snapshot().cmp == "carried"
    finally:
        proc.stop()


@pytest.mark.slow
def test_a_stalled_loop_process_is_reported_then_replaced(remote: SessionProcess) -> None:
    assert came_true(lambda: remote.health().ready), remote.health()  # (the shared loop may be restarting)
    pid, restarts = remote.pid, remote.restart_count
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # alive, but it does not tick any more
    try:
        assert came_true(lambda: remote.health().state == "stalled", 1.5), remote.health()
        health = remote.health()
        assert not health.ready and health.reason and "not ticked" in health.reason
        state = ServerState(data_dir=remote.runs.folder.parent, runs=remote.runs, session=remote, status="running")
        with TestClient(create_app(state, STATIC_DIR)) as api:  # what the API says meanwhile
            answer = api.get("/api/health").json()
            assert not answer["ready"] and answer["status"] == "stalled" and answer["last_tick_age_s"] > 0.5
            refused = api.get("/api/state")
            assert refused.status_code == 503 and "not ticked" in refused.json()["detail"]
            queued = api.post("/api/control", json={"action": "pause"})  # taken while the loop lives
            assert queued.status_code == 202 and queued.json()["queued"] is True
        assert came_true(lambda: remote.restart_count == restarts + 1)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)
    assert came_true(lambda: remote.health().ready)
    assert remote.pid != pid


@pytest.mark.slow
def test_restarts_are_bounded(robot: Robot, short_cmp, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    import app.server.remote as remote_module

    monkeypatch.setattr(remote_module, "MAX_RESTARTS", 1)
    path = tmp_path / cmp_filename(2.5, False)
    short_cmp[0].save(path)
    proc = SessionProcess(robot, path, RunStore(tmp_path / "runs"))
    proc.start()
    try:
        first = proc.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)
        assert came_true(lambda: proc.health().ready and proc.pid != first)
        second = proc.pid
        assert second is not None
        os.kill(second, signal.SIGKILL)
        assert came_true(lambda: proc.health().state == "failed")
        health = proc.health()
        assert not health.ready and health.reason and "not restarted again" in health.reason
        assert proc.restart_count == 1
        assert any(e.kind == "loop_failed" for e in proc.events_after(0))
    finally:
        proc.stop()


def child_pids(pid: int) -> list[int]:
    """The processes whose parent is pid (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                found.append(int(stat.parent.name))
    return found


def is_running(pid: int) -> bool:
    """Whether pid exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_the_loop_process_dies_with_a_killed_server_even_with_a_full_pipe(short_cmp, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    data = tmp_path / "data"
    data.mkdir()
    short_cmp[0].save(data / cmp_filename(2.5, False))
    port, viser_port = free_port(), free_port()
    proc = subprocess.Popen(
        serve_command(port, viser_port, data), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5.0)
        assert came_true(lambda: _health(client).get("ready") is True)
        started = ready_request(client, "POST", "/api/runs/start", json={"decimation": 10})  # 503 while loaded
        assert started.status_code == 200, started.text
        run_id = started.json()["run_id"]
        loops = [p for p in child_pids(proc.pid) if "control-loop" in _cmdline(p) or _is_python(p)]
        assert loops, "no loop process found"
        os.kill(proc.pid, signal.SIGSTOP)  # nobody reads the loop's output pipe any more: it fills
        time.sleep(2.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert came_true(lambda: not any(is_running(p) for p in loops)), "the loop process outlived the server"
    finally:
        if proc.poll() is None:
            proc.kill()
    meta = json.loads((data / "runs" / f"{run_id}.json").read_text())
    assert meta["stopped_utc"] and "server" in meta["ended"]  # it closed its recording on the way out


def _health(client: httpx.Client) -> dict[str, Any]:
    try:
        out: dict[str, Any] = client.get("/api/health").json()
    except httpx.HTTPError:
        return {}
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _is_python(pid: int) -> bool:
    return "multiprocessing" in _cmdline(pid)
