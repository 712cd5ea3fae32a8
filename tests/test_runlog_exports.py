"""Run logs a researcher can analyse: the columns table, what a recorded run holds, its events, MCAP and figure.

One in-process live session (no server) records a run in which everything the demo can do happens:
a drag, a scripted push, a switch, a gain and a force-translation change, a trajectory stop and a
reset. The tests read that run's CSV back as a user would.
"""

from __future__ import annotations

import io
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from inprocess import tick_until_answered
from serving import HANG_S

from app.control import VARIANTS
from app.errors import InputError, StorageError
from app.robot import ARMS, Robot
from app.server.columns import GROUPS, RunLayout, gain_unit, parse_name
from app.server.export import RunTable, mcap_bytes, run_events, run_figure
from app.server.mcap_export import arrow_orientation
from app.server.protocol import (
    Event,
    Pause,
    PlayTrajectory,
    Reset,
    ScriptedPush,
    SetGains,
    SetHandleForce,
    SetSwitches,
    SetTranslation,
    StartRecording,
    StopRecording,
)
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.sim import PushProfile

DECIMATION = 5
DRAG_N = (0.0, 15.0, 0.0)
PUSH_PEAK_N = 20.0
#: The units a column may have (SI, "1" for flags, counts and ratios).
#: The live session's events during the recorded run (filled by the fixture).
LIVE_EVENTS: list[Event] = []
KNOWN_UNITS = {"s", "1", "rad", "rad/s", "N m", "m", "N", "N/m", "N m/rad", "N s/m", "N m s/rad"}


@pytest.fixture(scope="module")
def recorded(robot: Robot, short_cmp: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[RunTable, bytes]:
    """(table, csv bytes) of a run with a drag, a push, switch/gain/translation changes, a stop and a reset."""
    store = RunStore(tmp_path_factory.mktemp("runs"))
    session = LiveSession(robot, short_cmp[0], store)

    def run(*commands: Any, ticks: int) -> None:
        for c in commands:
            session.submit(c)
        for _ in range(ticks):
            session.tick()

    run(SetSwitches(VARIANTS["rec"]), ticks=1)
    # the run log's files are opened off the loop thread: the run starts when the loop answers, which a
    # loaded machine delays past any fixed number of hand-driven ticks (its first row then came later)
    tick_until_answered(session, session.submit(StartRecording(DECIMATION, "exports test")))
    run(ticks=200)
    run(SetSwitches(VARIANTS["biman"]), ticks=150)
    run(SetHandleForce("test", "left", DRAG_N), ticks=250)
    run(SetHandleForce("test", "left", None), ticks=100)
    run(ScriptedPush(PushProfile("right", (0.0, 1.0, 0.0), PUSH_PEAK_N, 0.05, 0.3)), ticks=450)
    run(SetGains(replace(session.snapshot().gains, K_rel_pos_n_per_m=1000.0)), ticks=100)
    run(SetTranslation("displacement"), ticks=50)
    run(PlayTrajectory(False), ticks=150)
    run(Pause(True), ticks=50)  # paused ticks are not logged
    run(Pause(False), PlayTrajectory(True), ticks=50)
    run(Reset(), ticks=250)
    run_id = session.snapshot().recording
    assert run_id is not None
    run(StopRecording(run_id), ticks=1)
    deadline = time.monotonic() + HANG_S
    while not store.meta(run_id).get("stopped_utc"):
        assert time.monotonic() < deadline, "the run log was not completed"
        time.sleep(0.01)
    data = store.complete_csv_bytes(run_id)
    LIVE_EVENTS.extend(session.events.after(0))
    return RunTable.from_csv(data, store.meta(run_id)), data


# -- the columns table -----------------------------------------------------------------------------
def test_columns_cover_every_csv_header_with_units(robot: Robot, recorded: tuple[RunTable, bytes]) -> None:
    table, data = recorded
    layout = RunLayout(robot.joint_names)
    header = data.split(b"\n", 1)[0].decode().split(",")
    described = {c["name"]: c for c in layout.describe()}
    assert header == layout.names == list(described)
    for name, column in described.items():
        assert column["unit"] in KNOWN_UNITS, (name, column["unit"])
        assert column["description"] and "{" not in column["description"], name
        parse_name(name)  # every name has one of the forms readers parse
    assert table.values.shape[1] == len(header)
    n_q = len(robot.joint_names)
    assert described[f"qd[{robot.joint_names[0]}]"]["unit"] == "rad/s"
    assert described["e_rel.rx"]["unit"] == "rad" and described["e_rel.x"]["unit"] == "m"
    assert described["K_rel_pos_n_per_m"]["unit"] == "N/m"
    assert sum(name.startswith("q[") for name in header) == n_q


def test_layout_refuses_rows_that_do_not_fit(robot: Robot) -> None:
    layout = RunLayout(robot.joint_names)
    values = {g.key: np.zeros(len([c for c in layout.columns if parse_name(c.name)[0] == g.key])) for g in GROUPS}
    with pytest.raises(ValueError, match="lacks 'q'"):
        layout.row({k: v for k, v in values.items() if k != "q"})
    with pytest.raises(ValueError, match="'qd' has 3 elements"):
        layout.row(values | {"qd": np.zeros(3)})
    with pytest.raises(ValueError, match="no unit"):
        gain_unit("K_new_gain")


# -- what the run holds ----------------------------------------------------------------------------
def test_time_never_runs_backwards_across_a_reset(recorded: tuple[RunTable, bytes]) -> None:
    table, _ = recorded
    t = table.col("t_s")
    assert np.allclose(np.diff(t), DECIMATION * 1e-3, atol=2e-6)  # also across the pause and the reset
    episode = table.col("episode")
    assert set(np.diff(episode)) == {0.0, 1.0} and episode[-1] - episode[0] == 1.0
    k = int(np.flatnonzero(np.diff(episode))[0]) + 1
    assert table.col("episode_t_s")[k] < 0.01 < table.col("episode_t_s")[k - 1]  # the plant's time restarted
    assert np.all(np.diff(table.col("episode_t_s")[k:]) > 0)


def test_logged_positions_agree_with_an_independent_forward_kinematics(
    robot: Robot, recorded: tuple[RunTable, bytes]
) -> None:
    """TCP columns (pinocchio) against MuJoCo's sites at the logged q; hands' distance from them."""
    import mujoco

    table, _ = recorded
    model = robot.mj_model
    data = mujoco.MjData(model)
    qpos_adr = model.jnt_qposadr[robot.joint_ids]
    q = table.joint_group("q")
    tcp, quat = table.arm_vectors("tcp"), table.arm_vectors("tcp_quat", ("w", "x", "y", "z"))
    for i in range(0, table.rows, 37):
        data.qpos[qpos_adr] = q[i]
        mujoco.mj_kinematics(model, data)
        for a, arm in enumerate(ARMS):
            site = robot.tcp_site_id[arm]
            assert np.allclose(tcp[i, a], data.site_xpos[site], atol=2e-5)  # the log's 6 digits of q
            expected = np.zeros(4)
            mujoco.mju_mat2Quat(expected, data.site_xmat[site])
            assert min(np.abs(quat[i, a] - expected).max(), np.abs(quat[i, a] + expected).max()) < 1e-4
    assert np.allclose(table.col("hand_distance_m"), np.linalg.norm(tcp[:, 1] - tcp[:, 0], axis=1), atol=1e-5)
    tcp_d = table.arm_vectors("tcp_d")
    assert np.allclose(table.col("hand_distance_d_m"), np.linalg.norm(tcp_d[:, 1] - tcp_d[:, 0], axis=1), atol=1e-5)
    # the desired TCPs are the task target, which the CMP's q_d reaches (IK) to within a millimetre
    q_d = table.joint_group("q_d")
    for i in range(0, table.rows, 53):
        data.qpos[qpos_adr] = q_d[i]
        mujoco.mj_kinematics(model, data)
        for a, arm in enumerate(ARMS):
            assert np.linalg.norm(data.site_xpos[robot.tcp_site_id[arm]] - tcp_d[i, a]) < 1e-3


def test_pushes_drags_and_settings_are_in_the_log(recorded: tuple[RunTable, bytes]) -> None:
    table, _ = recorded
    applied = np.linalg.norm(table.arm_vectors("applied_n"), axis=2)
    drag = table.col("drag_on[left]") > 0.5
    push = table.col("push_on[right]") > 0.5
    assert drag.sum() == pytest.approx(250 / DECIMATION, abs=2) and not (table.col("drag_on[right]") > 0.5).any()
    assert np.allclose(applied[drag, 0], np.linalg.norm(DRAG_N), atol=1e-3)
    assert push.sum() == pytest.approx(300 / DECIMATION, abs=2)
    assert applied[push, 1].max() == pytest.approx(PUSH_PEAK_N, rel=0.01)
    assert np.all(applied[~push, 1] == 0.0)
    assert table.col("tau_biman_on")[0] == 0.0 and table.col("tau_biman_on")[-1] == 1.0
    assert set(table.col("K_rel_pos_n_per_m")) == {2000.0, 1000.0}
    assert table.col("vft_translation")[-1] == 1.0
    assert (table.col("playing") == 0.0).sum() == pytest.approx(150 / DECIMATION, abs=2)


def test_events_read_from_the_columns(recorded: tuple[RunTable, bytes]) -> None:
    table, _ = recorded
    events = run_events(table)
    assert [e.t_s for e in events] == sorted(e.t_s for e in events)
    messages = [(e.kind, e.message) for e in events]
    expected = [
        ("switch", "tau_biman on"),
        ("drag", "drag on the left arm"),
        ("drag", "drag on the left arm ended"),
        ("push", "scripted push on the right arm"),
        ("push", "scripted push on the right arm ended"),
        ("gains", "K_rel_pos_n_per_m 2000 -> 1000"),
        ("translation", "tau_vft translates force -> displacement"),
        ("trajectory", "trajectory stopped"),
        ("trajectory", "trajectory plays"),
    ]
    assert [m for m in messages if m in expected] == expected
    assert [k for k, _ in messages].count("reset") == 1


def test_the_live_session_reports_the_same_events(recorded: tuple[RunTable, bytes]) -> None:
    live = [(e.kind, e.message) for e in LIVE_EVENTS]
    assert ("switch", "tau_biman on (variant biman)") in live
    assert ("drag", "drag on the left arm") in live
    assert ("drag", f"drag on the left arm ended (peak {np.linalg.norm(DRAG_N):.1f} N)") in live
    assert ("gains", "K_rel_pos_n_per_m 2000 -> 1000") in live
    assert ("translation", "tau_vft translates force -> displacement") in live
    assert ("push", "scripted push on the right arm: 20 N peak along (0, 1, 0), in 0.05 s, for 0.3 s") in live
    assert [k for k, _ in live].count("reset") == 1


def test_a_file_that_is_not_a_run_log_is_refused() -> None:
    with pytest.raises(InputError, match="header"):
        RunTable.from_csv(b"hello\n1,2\n")
    with pytest.raises(InputError, match="columns"):
        RunTable.from_csv(b"t_s,q[a]\n1,2\n3\n")
    old = RunTable.from_csv(b"t_s,traj_t_s,q[left/a1]\n0,0,0.1\n", {"run_id": "run-old"})
    with pytest.raises(StorageError, match=r"run-old has no column .* older version"):
        mcap_bytes(old)
    empty = RunTable.from_csv(b"t_s,q[a]\n")
    assert empty.rows == 0
    with pytest.raises(InputError, match="no rows"):
        run_figure(empty)


# -- MCAP ------------------------------------------------------------------------------------------
# (what the file holds, read back as Foxglove reads it: tests/test_mcap_foxglove.py)
@pytest.mark.parametrize("direction", [(1, 0, 0), (0, 1, 0), (0, 0, -2), (-1, 0, 0), (0.3, -0.5, 0.8)])
def test_arrow_orientation_turns_x_onto_the_force(direction: tuple[float, float, float]) -> None:
    w, x, y, z = arrow_orientation(np.array(direction, dtype=float))
    v = np.array([1.0, 0.0, 0.0])
    u = np.array([x, y, z])
    rotated = v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))
    assert np.allclose(rotated, np.array(direction) / np.linalg.norm(direction), atol=1e-12)


# -- figure ----------------------------------------------------------------------------------------
def test_figure_has_every_panel_with_units(recorded: tuple[RunTable, bytes], tmp_path: Path) -> None:
    import matplotlib.image

    table, _ = recorded
    fig = run_figure(table)
    axes = fig.get_axes()
    assert len(axes) == 4
    for ax in axes:
        assert "[" in ax.get_ylabel() and "]" in ax.get_ylabel(), ax.get_ylabel()
        assert len(ax.get_lines()) >= 2 or "distance" in ax.get_ylabel()
    assert "[s]" in axes[-1].get_xlabel()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    png = buffer.getvalue()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "run.png").write_bytes(png)
    image = matplotlib.image.imread(tmp_path / "run.png")
    assert image.shape[0] > 800 and image.shape[1] > 800
