"""The rig: the live session and an offline episode step through it and agree; drag springs in the loop."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from app.control import ControllerConfig
from app.experiment import run_episode
from app.rig import MAX_HANDLE_FORCE_N, tcp_handle_point
from app.server.protocol import (
    Pause,
    PlayTrajectory,
    ReleaseHandle,
    ScriptedPush,
    SetHandle,
    SetHandleForce,
    SetLoad,
    StepTick,
)
from app.server.runlog import RunStore
from app.server.session import LiveSession
from app.sim import MAX_PUSH_N, PushProfile


@pytest.fixture()
def session(robot, short_cmp, short_reference, tmp_path):  # type: ignore[no-untyped-def]
    s = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    yield s
    s.stop()


def test_a_live_session_ticked_by_hand_agrees_with_an_offline_episode(
    session: LiveSession, robot, short_reference
) -> None:  # type: ignore[no-untyped-def]
    push = PushProfile("left", (0.0, 1.0, 0.0), 20.0, 0.5, 1.0)
    n = 2000
    episode = run_episode(robot, short_reference, ControllerConfig(), "entire", push, duration_s=n * 0.001)
    session.submit(ScriptedPush(push))  # applied at plant time 0: the same push in the same time
    q, e_task, tau_u = [], [], []
    for _ in range(n):
        q.append(session.plant.measure().q)
        session.tick()
        e_task.append(session._terms.e_task.copy())
        tau_u.append(session._terms.tau_u.copy())
    assert not session.rig.safety_stop and not episode.diverged
    np.testing.assert_allclose(np.array(q), episode.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(e_task), episode.e_task, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(tau_u), episode.tau_terms[:, 4], rtol=0, atol=1e-12)
    assert np.abs(episode.q[-1] - episode.q[0]).max() > 1e-3  # the arms did move


def point_world(data: mujoco.MjData, body_id: int, point_body_m: np.ndarray) -> np.ndarray:
    """A point fixed in a body [m, body frame] in the world [m], placed by MuJoCo itself (mj_local2Global):
    a reference independent of the rig's compiled spring kernel."""
    pos, mat = np.zeros(3), np.zeros(9)
    mujoco.mj_local2Global(data, pos, mat, point_body_m, np.array([1.0, 0.0, 0.0, 0.0]), body_id, 0)
    return pos


def test_a_drag_spring_pulls_its_point_with_k_times_the_stretch_at_any_link(session: LiveSession) -> None:
    session.submit(PlayTrajectory(False))
    session.tick()
    body = "left/link4"
    b = session.robot.mj_model.body(body).id
    point = np.array([0.0, 0.0, 0.05])
    p0 = point_world(session.plant.data, b, point)
    target = p0 + np.array([0.0, 0.1, 0.0])  # 0.1 m at 200 N/m: 20 N
    session.submit(SetHandle("c", body, tuple(point), tuple(target), 200.0))
    session.tick()
    p = point_world(session.plant.data, b, point)  # the placement the force was computed from
    f = session.forces.spring_forces[("c", body)]
    np.testing.assert_allclose(f, 200.0 * (target - session.forces.spring_points[("c", body)]), atol=1e-12)
    assert np.linalg.norm(f) == pytest.approx(20.0, rel=0.05) and np.linalg.norm(p - p0) < 0.01
    # the wrench in MuJoCo's row: the force and its moment about the body's centre of mass
    row = session.plant.data.xfrc_applied[b]
    np.testing.assert_allclose(row[:3], f, atol=1e-12)
    lever = session.forces.spring_points[("c", body)] - session.plant.data.xipos[b]
    assert np.linalg.norm(row[3:]) > 0.0
    np.testing.assert_allclose(session.plant.push_force_n("left"), f, atol=1e-12)
    session.submit(ReleaseHandle("c", body))
    session.tick()
    session.tick()
    assert not session.plant.data.xfrc_applied[b].any() and not session.plant.push_force_n("left").any()
    assert lever.shape == (3,)


def test_a_spring_that_replaces_a_released_one_pulls_its_own_link(session: LiveSession) -> None:
    """Each release and grab in a row acts on the new link only. The springs' pack was once matched by
    id(): a new Spring at a released one's address kept the old link and target."""
    session.submit(PlayTrajectory(False))
    session.tick()
    bodies = ("left/link4", "right/link5")
    for i in range(60):
        body = bodies[i % 2]
        b = session.robot.mj_model.body(body).id
        target = point_world(session.plant.data, b, np.zeros(3)) + np.array([0.0, 0.0, 0.02 + 0.001 * i])
        session.submit(SetHandle("c", body, (0.0, 0.0, 0.0), tuple(target), 200.0))
        session.tick()
        assert session.plant._point_bodies == [b], (i, body)
        np.testing.assert_allclose(session.plant.data.xfrc_applied[b, :3], session.forces.spring_forces[("c", body)])
        session.submit(ReleaseHandle("c", body))
        session.tick()


def test_springs_are_clamped_per_handle_and_in_sum(session: LiveSession) -> None:
    body, point = tcp_handle_point(session.robot, "left")
    far = (0.5, 3.0, 0.5)
    for i in range(5):
        session.submit(SetHandle(f"c{i}", body, point, far, 1000.0))
    session.submit(ScriptedPush(PushProfile("left", (0, 0, 1), MAX_PUSH_N, 0.0, 1.0)))
    peak_each, peak_sum = 0.0, 0.0
    for _ in range(700):
        session.tick()
        forces = list(session.forces.spring_forces.values())
        peak_each = max(peak_each, *(float(np.linalg.norm(f)) for f in forces))
        total = sum(float(np.linalg.norm(f)) for f in forces) + float(np.linalg.norm(session.plant._push[0, :3]))
        peak_sum = max(peak_sum, total)
    assert peak_each <= MAX_HANDLE_FORCE_N and peak_sum <= MAX_PUSH_N
    assert peak_sum == pytest.approx(MAX_PUSH_N, rel=1e-9)
    assert not [e for e in session.events_after(0) if e.kind in ("fault", "command_error")]


def test_handle_forces_without_springs_are_scaled_to_the_limit_in_sum(session: LiveSession) -> None:
    """Constant handle forces and a push on one arm (a compare follower's case: no spring) take the
    short path; beyond MAX_PUSH_N in sum they are scaled together, in their direction."""
    for i in range(3):  # within the limit: as given
        session.submit(SetHandleForce(f"c{i}", "right", (0.0, 0.0, MAX_HANDLE_FORCE_N)))
    session.tick()
    np.testing.assert_allclose(session.plant.push_force_n("right"), [0.0, 0.0, 3 * MAX_HANDLE_FORCE_N], rtol=1e-11)
    assert not session.plant.push_force_n("left").any()
    session.submit(ScriptedPush(PushProfile("right", (0, 0, 1), MAX_PUSH_N, 0.0, 1.0)))
    peak = 0.0
    for _ in range(600):
        session.tick()
        f = session.plant.push_force_n("right")
        assert f[0] == 0.0 and f[1] == 0.0 and f[2] > 0.0  # the direction kept
        peak = max(peak, float(f[2]))
    assert peak == pytest.approx(MAX_PUSH_N, rel=1e-9) and peak <= MAX_PUSH_N
    assert not [e for e in session.events_after(0) if e.kind in ("fault", "command_error")]


def test_a_paused_session_steps_one_tick_and_the_load_changes_live(session: LiveSession, robot) -> None:  # type: ignore[no-untyped-def]
    session.submit(Pause(True))
    session.tick()
    t0 = session.plant.t_s
    session.submit(StepTick())
    session.tick()
    session.tick()
    assert session.plant.t_s == pytest.approx(t0 + 0.001)
    session.submit(SetLoad("right", 4.0))
    session.submit(Pause(False))
    session.tick()
    assert session.plant.load_kg() == (robot.config.load_kg, 4.0)
    session._publish(force=True)
    assert session.snapshot().load_kg == (robot.config.load_kg, 4.0)
    assert robot.mj_model.body("right/payload").mass[0] == robot.config.load_kg  # the robot's model stays
    tau_before = session.plant.measure().tau_measured.copy()
    for _ in range(50):
        session.tick()
    # the heavier payload loads the right arm's joints (the sensors see it; the controller was not told)
    n = robot.n_arm
    assert np.abs(session.plant.measure().tau_measured[n:] - tau_before[n:]).max() > 0.5
    assert any(e.kind == "load" for e in session.events_after(0))


def test_a_drag_released_during_a_long_push_leaves_only_the_push(session: LiveSession) -> None:
    """Drags and a scripted push at once; the drags end while the push goes on: their forces go with them."""
    body, point = tcp_handle_point(session.robot, "right")
    session.submit(SetHandle("c", body, point, (0.5, 3.0, 0.5), 1000.0))  # far: clamped to the handle limit
    push = PushProfile("left", (0.0, 1.0, 0.0), 20.0, 0.0, 0.6)
    session.submit(ScriptedPush(push))
    for _ in range(250):
        session.tick()
    assert np.linalg.norm(session.plant.push_force_n("right")) == pytest.approx(MAX_HANDLE_FORCE_N, rel=1e-6)
    session.submit(ReleaseHandle("c", body))
    session.tick()
    session.tick()
    assert not session.plant.push_force_n("right").any()
    assert not session.plant.data.xfrc_applied[session.robot.mj_model.body(body).id].any()
    assert session.forces.scripted is not None  # the push goes on, as it was
    left, (_, start_s) = session.plant.push_force_n("left"), session.forces.scripted
    t_s = session.plant.t_s - session.plant.dt_s  # the last step's force was set before it
    np.testing.assert_allclose(left, push.unit() * push.magnitude_n(t_s - start_s), atol=1e-9)
    assert np.linalg.norm(left) > 10.0


def test_a_drag_given_and_released_while_paused_shows_as_it_will_act(session: LiveSession) -> None:
    session.submit(Pause(True))
    session.tick()
    t0 = session.plant.t_s
    body, point = tcp_handle_point(session.robot, "left")
    session.submit(SetHandle("c", body, point, (0.5, 3.0, 0.5), 1000.0))
    session.tick()
    assert np.linalg.norm(session.plant.push_force_n("left")) == pytest.approx(MAX_HANDLE_FORCE_N, rel=1e-6)
    session.submit(ReleaseHandle("c", body))
    session.tick()
    session.tick()
    assert not session.plant.push_force_n("left").any()
    session._publish(force=True)
    assert not session.snapshot().applied_n.any()
    assert session.plant.t_s == t0  # still paused: nothing was stepped


def test_the_bench_reports_its_contract_keys_and_the_paced_tick(learned_data: Path) -> None:
    """``bench``'s figures (DESIGN.md: mj_step_us, tick_us, their ratio, realtime_factor), and the tick paced at
    1 kHz as the live loop runs it, each a positive time; the ratio is the two timings' own."""
    from app.bench.tick import run_bench

    out = run_bench(ticks=300, folder=str(learned_data))
    for key in ("mj_step_us", "tick_us", "ratio", "realtime_factor", "paced_tick_us"):
        assert out[key] > 0.0, key
    assert out["ratio"] == pytest.approx(out["tick_us"] / out["mj_step_us"])
