"""Compare mode (app.server.compare): rigs in lockstep under one push, each as its own offline run."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import pickle
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from inprocess import tick_until_answered

from app.cli import main as cli_main
from app.control import ControllerConfig
from app.errors import InputError, UnknownNameError
from app.experiment import run_episode
from app.rig import tcp_handle_point
from app.robot import ARMS, Robot
from app.server.compare import COLUMN_PREFIX_SEP, DRAG_CLIENT, parse_compare
from app.server.figure import run_figure
from app.server.mcap_export import mcap_bytes, mcap_channels, rig_topic
from app.server.protocol import (
    RIG_HISTORY_FIELDS,
    Pause,
    PlayTrajectory,
    ReleaseHandle,
    Reset,
    ScriptedPush,
    SetGains,
    SetHandle,
    StartRecording,
    StopRecording,
    TickBeat,
)
from app.server.publishing import (
    HISTORY_EVERY_TICKS,
    HISTORY_SECONDS,
    SNAPSHOT_EVERY_TICKS,
    RigsHistory,
    history_series_of,
    rigs_series,
)
from app.server.remote import SwitchRigs, switch_rigs
from app.server.runfile import RunTable
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.sim import PushProfile

VARIANTS = ("rec", "biman", "entire")


@pytest.fixture()
def session(tmp_path: Path, robot: Robot, short_cmp, short_reference) -> LiveSession:  # type: ignore[no-untyped-def]
    s = LiveSession(
        robot,
        short_cmp[0],
        RunStore(tmp_path / "runs"),
        reference=short_reference,
        compare=parse_compare(",".join(VARIANTS)),
    )
    s.warm_up()
    return s


def test_parse_compare_names_repeated_variants_and_refuses_unknown_ones() -> None:
    specs = parse_compare("rec, entire,rec")
    assert [(s.name, s.variant) for s in specs] == [("rec", "rec"), ("entire", "entire"), ("rec-2", "rec")]
    with pytest.raises(UnknownNameError, match="biman"):
        parse_compare("rec,bimanual")
    with pytest.raises(InputError):
        parse_compare("rec,,entire")


def test_serve_with_a_bad_compare_list_exits_2_with_a_message(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(["serve", "--compare", "rec,nope"])
    assert exc.value.code == 2
    assert "nope" in capsys.readouterr().err


def test_every_rig_gives_the_rows_of_its_own_offline_experiment_under_the_same_push(
    session: LiveSession, robot: Robot, short_reference
) -> None:  # type: ignore[no-untyped-def]
    push = PushProfile("left", (0.0, 1.0, 0.0), 20.0, start_s=0.05, duration_s=0.3)
    n = 500
    session.submit(ScriptedPush(push))
    assert session.compare is not None
    members = session.compare.members
    live = {m.spec.name: {"e_task": [], "tau_u": [], "wrench_est": [], "q": []} for m in members}
    for _ in range(n):  # by hand, in the loop's time
        session.tick()
        for m in members:
            rows = live[m.spec.name]
            rows["e_task"].append(m.terms.e_task.copy())
            rows["tau_u"].append(m.terms.tau_u.copy())
            rows["wrench_est"].append(m.terms.wrench_est.copy())
            rows["q"].append(m.rig.meas.q.copy())
    # the push acted on every rig, and the variants answer it differently
    assert all(float(np.linalg.norm(m.peaks.applied_max_n)) > 19.0 for m in members)
    assert len({round(m.peaks.e_rel_max_m, 9) for m in members}) == len(members)
    for m in members:
        offline = run_episode(robot, short_reference, ControllerConfig(), m.spec.variant, push, duration_s=n * 0.001)
        rows = live[m.spec.name]
        assert len(offline.t_s) == n
        np.testing.assert_allclose(np.array(rows["e_task"]), offline.e_task, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(rows["tau_u"]), offline.tau_terms[:, 4], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(rows["wrench_est"]), offline.wrench_est, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(rows["q"])[:-1], offline.q[1:], rtol=0, atol=1e-9)


def test_a_drag_on_the_main_rig_is_felt_as_the_same_world_force_by_every_rig(
    session: LiveSession, robot: Robot
) -> None:
    body, point = tcp_handle_point(robot, "right")
    tcp = session.snapshot().tcp_m[1]
    target = tuple(float(v) for v in tcp + np.array([0.0, 0.0, 0.08]))
    session.submit(SetHandle("c1", body, point, target, 200.0))  # type: ignore[arg-type]
    assert session.compare is not None
    members = session.compare.members
    for _ in range(200):
        session.tick()
        main_f = members[0].applied_n()
        assert float(np.linalg.norm(main_f[1])) > 1.0 and float(np.linalg.norm(main_f[0])) == 0.0
        for m in members[1:]:
            np.testing.assert_array_equal(m.applied_n(), main_f)
            assert (DRAG_CLIENT, "right") in m.rig.forces.constant
    # the followers were pulled by it, not only the main rig
    tcp_now = session.snapshot().rigs
    assert all(float(r.tcp_m[1][2] - tcp[2]) > 0.002 for r in tcp_now)
    state = session.snapshot().rigs
    for r in state[1:]:
        np.testing.assert_array_equal(r.applied_n, state[0].applied_n)


def test_a_drag_given_and_released_while_paused_is_the_same_force_on_every_rig(
    session: LiveSession, robot: Robot
) -> None:
    assert session.compare is not None
    members = session.compare.members
    session.submit(Pause(True))
    session.tick()
    body, point = tcp_handle_point(robot, "right")
    target = tuple(float(v) for v in session.snapshot().tcp_m[1] + np.array([0.0, 0.0, 0.08]))
    session.submit(SetHandle("c1", body, point, target, 200.0))  # type: ignore[arg-type]
    session.tick()
    main_f = members[0].applied_n()
    assert float(np.linalg.norm(main_f[1])) == pytest.approx(200.0 * 0.08, rel=0.01)
    for m in members[1:]:
        np.testing.assert_array_equal(m.applied_n(), main_f)
    session.submit(ReleaseHandle("c1", body))
    session.tick()
    session.tick()
    for m in members:
        assert not m.applied_n().any()
        assert (DRAG_CLIENT, "right") not in m.rig.forces.constant


def test_the_followers_follow_the_main_rigs_reset_and_trajectory_commands(session: LiveSession) -> None:
    assert session.compare is not None
    session.submit(ScriptedPush(PushProfile("right", (1.0, 0.0, 0.0), 30.0, start_s=0.0, duration_s=0.2)))
    for _ in range(150):
        session.tick()
    qs = [m.rig.meas.q.copy() for m in session.compare.members]
    assert max(float(np.abs(q - qs[0]).max()) for q in qs[1:]) > 1e-6  # the variants moved apart
    session.submit(Pause(True))
    session.submit(Reset())
    session.submit(PlayTrajectory(False))
    for _ in range(SNAPSHOT_EVERY_TICKS):  # paused: the next snapshot shows every rig reset
        session.tick()
    members = session.compare.members
    for m in members[1:]:
        np.testing.assert_array_equal(m.rig.meas.q, members[0].rig.meas.q)
        assert not m.rig.clock.playing and m.rig.forces.scripted is None
        assert m.rig.plant.t_s == members[0].rig.plant.t_s == 0.0
    np.testing.assert_array_equal(session.snapshot().rigs[2].tcp_m, session.snapshot().tcp_m)
    session.submit(Pause(False))
    for _ in range(10):
        session.tick()
    assert all(m.rig.plant.t_s == members[0].rig.plant.t_s > 0.0 for m in members)
    assert all(m.rig.clock.t_s == 0.0 for m in members)  # the trajectory is held on every rig


def test_the_state_lists_every_rig_with_the_main_rig_first(session: LiveSession) -> None:
    session.tick()
    snap = session.snapshot()
    assert all(r.pushes == 0 and r.last_push.applied_max_n == 0.0 for r in snap.rigs)  # the warm-up's is none
    assert [r.name for r in snap.rigs] == list(VARIANTS)
    assert [r.variant for r in snap.rigs] == list(VARIANTS)
    assert snap.rigs[0].e_abs_m == snap.e_abs_m and snap.rigs[0].e_rel_m == snap.e_rel_m
    np.testing.assert_array_equal(snap.rigs[0].tcp_m, snap.tcp_m)
    for _ in range(45):
        session.tick()
    h = session.history()
    assert [r["name"] for r in h["rigs"]] == list(VARIANTS)
    assert all(len(r["e_abs_m"]) == len(r["t_s"]) > 0 for r in h["rigs"])


def test_a_reader_thread_never_sees_a_snapshot_without_the_rigs(session: LiveSession) -> None:
    """The loop process publishes from another thread than the one that ticks: every snapshot it can read
    is whole (a snapshot made in two steps, the rigs added second, showed an empty rig list now and then)."""
    seen: list[int] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            seen.append(len(session.snapshot().rigs))

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # switch threads often, inside the tick too
    reader = threading.Thread(target=read)
    reader.start()
    try:
        for _ in range(20 * SNAPSHOT_EVERY_TICKS):
            session.tick()
    finally:
        done.set()
        reader.join()
        sys.setswitchinterval(interval)
    assert len(seen) > 100 and set(seen) == {len(VARIANTS)}, sorted(set(seen))


def test_a_switch_of_rigs_carries_the_commands_the_old_loop_had_not_applied(  # type: ignore[no-untyped-def]
    robot: Robot, short_cmp, short_reference, tmp_path: Path
) -> None:
    """app.server.remote's switch: the new session continues the old one's stream of commands (its watermark,
    and the commands still queued in the old one, applied by the new loop in order)."""
    runs = RunStore(tmp_path / "runs")
    old = LiveSession(robot, short_cmp[0], runs, reference=short_reference)
    old.warm_up()
    old.forward(1, Pause(True))
    old.tick()
    assert old.snapshot().commands_applied == 1
    gains = dataclasses.replace(old.controller.config.gains, K_abs_pos_n_per_m=123.0)
    old.forward(2, SetGains(gains))  # queued when the switch comes: the old loop never applies it
    old.forward(3, Pause(False))
    new = switch_rigs(old, SwitchRigs(1, parse_compare(",".join(VARIANTS)), "a test"), runs, old.limits, TickBeat())
    try:
        deadline = time.monotonic() + 60.0  # a hang's ceiling only: the new loop applies them at its next tick
        while new.snapshot().commands_applied < 3:
            assert time.monotonic() < deadline, f"applied only up to {new.snapshot().commands_applied}"
            time.sleep(0.01)
        snap = new.snapshot()
        assert snap.gains.K_abs_pos_n_per_m == 123.0 and not snap.paused
        assert [r.name for r in snap.rigs] == list(VARIANTS)
    finally:
        new.stop()


def test_a_compare_recording_holds_every_rig_in_prefixed_columns(session: LiveSession) -> None:
    seq = session.submit(StartRecording(1, "compare"))
    tick_until_answered(session, seq)  # the opener thread makes the files
    result = session.result(seq)
    assert result is not None and result.ok and result.run_id is not None
    session.submit(ScriptedPush(PushProfile("left", (0.0, 1.0, 0.0), 25.0, start_s=0.0, duration_s=0.2)))
    assert session.compare is not None
    members = session.compare.members
    e_abs_x = {m.spec.name: [] for m in members}
    for _ in range(120):
        session.tick()
        for m in members:
            e_abs_x[m.spec.name].append(float(m.terms.e_task[0]))
    session.submit(StopRecording(result.run_id))
    session.tick()
    session.stop()
    text = session.runs.complete_csv_bytes(result.run_id).decode()
    rows = list(csv.reader(io.StringIO(text)))
    header = rows[0]
    main_cols = [c for c in header if COLUMN_PREFIX_SEP not in c]
    for name in VARIANTS[1:]:
        assert [
            c.removeprefix(name + COLUMN_PREFIX_SEP) for c in header if c.startswith(name + COLUMN_PREFIX_SEP)
        ] == main_cols
    assert not any(c.startswith(VARIANTS[0] + COLUMN_PREFIX_SEP) for c in header)  # the main rig's: unprefixed
    data = np.array(rows[1:], dtype=float)
    assert len(data) >= 120
    last = data[-120:]  # the recorded rows of the pushed ticks (the stop's tick records none)
    for i, name in enumerate(VARIANTS):
        col = header.index("e_abs.x" if i == 0 else f"{name}{COLUMN_PREFIX_SEP}e_abs.x")
        np.testing.assert_allclose(last[:, col], e_abs_x[name], rtol=0, atol=1e-9)
    assert (
        float(
            np.abs(last[:, header.index("e_abs.x")] - last[:, header.index(f"biman{COLUMN_PREFIX_SEP}e_abs.x")]).max()
        )
        > 1e-6
    )
    for arm in ARMS:  # the same push on every rig's log
        np.testing.assert_array_equal(
            last[:, header.index(f"push_on[{arm}]")], last[:, header.index(f"entire{COLUMN_PREFIX_SEP}push_on[{arm}]")]
        )
    # the exports read every rig back: its own table, its MCAP channels, its lines in the figure
    table = RunTable.from_csv(text.encode(), session.runs.meta(result.run_id))
    rigs = dict(table.rigs())
    assert list(rigs) == list(VARIANTS)
    for name in VARIANTS:
        np.testing.assert_allclose(rigs[name].task("e_abs")[-120:, 0], e_abs_x[name], rtol=0, atol=1e-9)
    messages = mcap_messages(mcap_bytes(table))
    assert set(messages) == set(mcap_channels(table))
    assert not any(t.startswith("/rigs/") and t.endswith(("/tf", "/markers")) for t in messages)  # 3D: main rig's
    for name in VARIANTS[1:]:
        errors = messages[rig_topic(name, "/errors")]
        assert len(errors) == table.rows
        np.testing.assert_allclose([m["e_abs"][0] for m in errors], rigs[name].task("e_abs")[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        [m["e_abs"][0] for m in messages["/errors"]], rigs[VARIANTS[0]].task("e_abs")[:, 0], rtol=0, atol=1e-12
    )
    lines = {line.get_label(): line for line in run_figure(table).axes[0].get_lines()}
    for name, rig in rigs.items():
        drawn = lines[f"{name}: |e_rel| (relative task)"].get_ydata()
        np.testing.assert_allclose(drawn, 1e3 * np.linalg.norm(rig.task("e_rel")[:, :3], axis=1), rtol=0, atol=1e-9)


def mcap_messages(data: bytes) -> dict[str, list[Any]]:
    """The JSON messages of an MCAP file by topic (the others as raw bytes)."""
    from mcap.reader import make_reader

    out: dict[str, list[Any]] = {}
    for _, channel, message in make_reader(io.BytesIO(data)).iter_messages():
        body = json.loads(message.data) if channel.message_encoding == "json" else message.data
        out.setdefault(channel.topic, []).append(body)
    return out


def test_the_published_history_rows_make_the_lists_the_session_serves(session: LiveSession) -> None:
    """The loop process sends the history's rows (arrays) and the server makes the lists of them: the same
    lists as the session's own history(), the rigs' included."""
    for _ in range(3 * HISTORY_EVERY_TICKS + 1):
        session.tick()
    rows = pickle.loads(pickle.dumps(session.history_rows()))  # as the loop process sends them
    assert isinstance(rows.main, np.ndarray) and rows.rigs is not None and rows.rigs.values.shape[1] == len(VARIANTS)
    served = history_series_of(rows)
    assert served == session.history()
    assert len(served["t_s"]) > 3 and [r["name"] for r in served["rigs"]] == list(VARIANTS)


def test_the_rigs_history_keeps_its_newest_rows_oldest_first() -> None:
    h = RigsHistory(("a", "b"), ("rec", "entire"))
    capacity = round(HISTORY_SECONDS * 1000 / HISTORY_EVERY_TICKS)  # HISTORY_SECONDS at the history's rate
    extra = 7
    for i in range(capacity + extra):
        h.append(float(i), [(i, 2.0 * i, 3.0 * i), (-i, -2.0 * i, -3.0 * i)])
    series = rigs_series(h.rows())
    kept = list(range(extra, capacity + extra))
    assert [s["name"] for s in series] == ["a", "b"] and [s["variant"] for s in series] == ["rec", "entire"]
    for s, sign in zip(series, (1.0, -1.0), strict=True):
        assert s["t_s"] == [float(i) for i in kept]
        for j, field in enumerate(RIG_HISTORY_FIELDS):
            assert s[field] == [sign * (j + 1) * i for i in kept]
