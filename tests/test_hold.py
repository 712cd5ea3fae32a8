"""'Stop trajectory' holds the current instant of the reference at rest (app.server.hold)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.control import Reference
from app.robot import Robot
from app.server.hold import held_reference
from app.server.protocol import PlayTrajectory
from app.server.runlog import RunStore
from app.server.session import LiveSession


def test_held_reference_keeps_the_instant_at_rest(short_reference: Reference) -> None:
    ref = short_reference
    k = int(np.argmax(np.abs(ref.qd_d).max(axis=1)))  # the fastest instant
    held = held_reference(ref, k)
    assert len(held.t_s) >= 2 and held.row(123.0) == len(held.t_s) - 1
    for row in range(len(held.t_s)):
        assert np.array_equal(held.q_d[row], ref.q_d[k]) and np.array_equal(held.tau_rec[row], ref.tau_rec[k])
        assert np.array_equal(held.p_absd[row], ref.p_absd[k]) and np.array_equal(held.R_reld[row], ref.R_reld[k])
        assert np.array_equal(held.wrench_d[row], ref.wrench_d[k])
    assert not held.qd_d.any() and not held.qdd_d.any() and not held.v_d.any()
    with pytest.raises(IndexError, match="not in the reference"):
        held_reference(ref, len(ref.t_s))


def test_stop_trajectory_holds_the_reference(robot: Robot, short_cmp: Any, tmp_path: Path) -> None:
    """Stopped at the fastest instant of the 8 s task (0.4 rad/s), the arms settle near that instant's q_d.

    Measured: 4.0 mm absolute, 0.34 mm relative error; freezing the time alone left 42 mm and 1.1 mm
    (the instant's desired velocity through the damping terms). The rest is the share of tau_rec
    that accelerated the load in the learning run (see app.server.hold).
    """
    session = LiveSession(robot, short_cmp[0], RunStore(tmp_path))
    ref = session.reference
    t_stop = float(ref.t_s[int(np.argmax(np.abs(ref.qd_d).max(axis=1)))])
    for _ in range(round(t_stop / session.plant.dt_s)):
        session.tick()
    session.submit(PlayTrajectory(False))
    for _ in range(4000):
        session.tick()
    snap = session.snapshot()
    assert not snap.playing and snap.traj_t_s == pytest.approx(t_stop, abs=2e-3)
    assert np.abs(session._meas.qd).max() < 1e-2  # settling
    assert snap.e_abs_m < 6e-3 and snap.e_rel_m < 0.6e-3, (snap.e_abs_m, snap.e_rel_m)
    session.submit(PlayTrajectory(True))
    for _ in range(200):
        session.tick()
    assert session.snapshot().traj_t_s == pytest.approx(t_stop + 0.2, abs=0.02)  # goes on (snapshots: every 16 ticks)
    assert session.controller.reference is ref
