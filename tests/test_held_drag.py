"""A drag held at the largest force never folds the arms, even when the web side sees the state late."""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.server.protocol import PlayTrajectory, Snapshot
from app.server.runlog import RunStore
from app.server.scene.handles import ForceHandles
from app.server.session import SNAPSHOT_EVERY_TICKS, LiveSession
from app.server.state import ServerState

HOLD_S = 90.0
#: How late the web side sees the state [s] (the finding's machine was at load 11-26).
SNAPSHOT_DELAY_S = 0.25
TABLE_TOP_Z_M = 0.0  # models/scene.xml: the table box ends at z = 0


class LateSession:
    """The live session as a slowed web side sees it: every snapshot SNAPSHOT_DELAY_S old."""

    def __init__(self, session: LiveSession) -> None:
        self._session = session
        self._late: collections.deque[Snapshot] = collections.deque(
            maxlen=round(SNAPSHOT_DELAY_S / (SNAPSHOT_EVERY_TICKS * session.plant.dt_s))
        )
        self.robot = session.robot

    def publish(self) -> None:
        self._late.append(self._session.snapshot())

    def snapshot(self) -> Snapshot:
        return self._late[0] if self._late else self._session.snapshot()

    def submit(self, command: Any) -> int:
        return self._session.submit(command)


@pytest.fixture()
def session(robot, short_cmp, short_reference, tmp_path: Path):  # type: ignore[no-untyped-def]
    s = LiveSession(robot, short_cmp[0], RunStore(tmp_path / "runs"), reference=short_reference)
    yield s
    s.stop()


def link_ids(session: LiveSession) -> list[int]:
    m = session.robot.mj_model
    return [b for b in range(m.nbody) if "/link" in m.body(b).name or m.body(b).name.endswith("/payload")]


@pytest.mark.slow
def test_a_drag_held_at_the_largest_force_for_90_s_never_folds_the_arms(session: LiveSession, tmp_path: Path) -> None:
    late = LateSession(session)
    state = ServerState(data_dir=tmp_path, runs=session.runs, session=late, status="running")  # type: ignore[arg-type]
    handles = ForceHandles(state)
    session.submit(PlayTrajectory(False))  # as in the finding: the trajectory stopped
    for _ in range(500):
        session.tick()
    tcp_site = session.robot.tcp_site_id["left"]
    tcp0 = session.plant.data.site_xpos[tcp_site].copy()
    handles.on_update(1, "left", tcp0 + np.array([0.0, 1.5, 0.0]))  # far outward along y: the 60 N clamp
    links = link_ids(session)
    lowest, strongest = np.inf, 0.0
    for k in range(round(HOLD_S / session.plant.dt_s)):
        session.tick()
        if k % SNAPSHOT_EVERY_TICKS == 0:
            late.publish()
            handles.refresh(late.snapshot())  # the scene's update loop, on the late state
        if k % 50 == 0:
            lowest = min(lowest, float(session.plant.data.xpos[links, 2].min()))
            strongest = max(strongest, float(np.linalg.norm(session.plant.push_force_n("left"))))
    assert strongest == pytest.approx(60.0, rel=1e-6)  # the drag did pull at the largest force
    assert lowest > TABLE_TOP_Z_M, f"a link went down to z = {lowest:.3f} m"
    safety = [e for e in session.events_after(0) if e.kind in ("safety_stop", "resumed", "fault")]
    assert len(safety) <= 4, safety
    handles.on_release(1, "left")
    for _ in range(30_000):  # 30 s of loop time to come back
        session.tick()
    assert not session.snapshot().safety_stop
    back = np.linalg.norm(session.plant.data.site_xpos[tcp_site] - tcp0)
    assert back < 0.020, f"the left TCP is {back * 1e3:.1f} mm from where it was held"
    safety = [e for e in session.events_after(0) if e.kind in ("safety_stop", "resumed", "fault")]
    assert len(safety) <= 6, safety


def test_a_drag_held_while_the_trajectory_plays_moves_with_the_task_and_folds_nothing(
    session: LiveSession, tmp_path: Path
) -> None:
    """The held-drag finding's other case: the task plays (the arms carry the load along the CMP) while a
    user holds the right TCP's handle 0.5 m off, the 60 N clamp, for one whole task and a bit."""
    late = LateSession(session)
    state = ServerState(data_dir=tmp_path, runs=session.runs, session=late, status="running")  # type: ignore[arg-type]
    handles = ForceHandles(state)
    for _ in range(200):
        session.tick()
    assert session.rig.clock.playing
    tcp_site = session.robot.tcp_site_id["right"]
    offset = np.array([0.0, -0.5, 0.2])
    handles.on_update(1, "right", session.plant.data.site_xpos[tcp_site] + offset)
    links = link_ids(session)
    lowest, strongest, t_seen = np.inf, 0.0, []
    task_s = session.rig.clock.duration_s
    for k in range(round((task_s + 2.0) / session.plant.dt_s)):
        session.tick()
        if k % SNAPSHOT_EVERY_TICKS == 0:
            late.publish()
            handles.refresh(late.snapshot())
        if k % 50 == 0:
            lowest = min(lowest, float(session.plant.data.xpos[links, 2].min()))
            strongest = max(strongest, float(np.linalg.norm(session.plant.push_force_n("right"))))
            t_seen.append(session.rig.clock.t_s)
    assert strongest > 30.0  # the spring pulled hard (the clamp is 60 N; it stretches as the task moves)
    assert lowest > TABLE_TOP_Z_M, f"a link went down to z = {lowest:.3f} m"
    assert max(t_seen) > 0.9 * task_s  # the task went on playing under the drag (it loops at its end)
    faults = [e for e in session.events_after(0) if e.kind == "fault"]
    assert not faults, faults
    handles.on_release(1, "right")
