"""Beyond the paper: posture-compensated translation, redundant arms, relative orientation control."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.control import ControllerConfig, Gains, reference_from_cmp
from app.experiment import metrics, run_episode
from app.learning import LearnConfig, learn_cmp
from app.robot import Robot, RobotConfig
from app.sim import PushProfile
from app.trajectory import TaskSpec

DURATION_S = 6.0
PUSH = PushProfile("left", (0.0, 1.0, 0.0), 20.0, 2.5, 3.0)


def pushed_metrics(robot, reference, config, variant, push=PUSH):  # type: ignore[no-untyped-def]
    free = run_episode(robot, reference, config, variant, None, duration_s=DURATION_S)
    pushed = run_episode(robot, reference, config, variant, push, duration_s=DURATION_S)
    assert not pushed.diverged and not free.diverged, variant
    return metrics(pushed, free, push), pushed


@pytest.mark.parametrize("push", [PUSH, PushProfile("right", (1.0, -1.0, 1.0), 20.0, 2.5, 3.0)], ids=["left", "right"])
@pytest.mark.slow
def test_displacement_translation_is_stable_and_moves_the_other_arm_along(robot, short_reference, push) -> None:  # type: ignore[no-untyped-def]
    config = ControllerConfig(vft_translation="displacement")
    for variant in ("vft", "entire"):
        m, _ = pushed_metrics(robot, short_reference, config, variant, push)
        assert m["other_arm_along_push_m"] > 0.5 * m["pushed_arm_along_push_m"] > 0.0, variant
    # and over the whole free run (no push), nothing grows: the two-arm loop is stable
    free = run_episode(robot, short_reference, config, "entire", None)
    assert not free.diverged
    assert np.linalg.norm(free.e_task[:, 0:3], axis=1).max() < 3e-3


def test_relative_orientation_gain_holds_the_relative_orientation(robot, short_reference) -> None:  # type: ignore[no-untyped-def]
    base = ControllerConfig()
    stiff = replace(base, gains=Gains(K_rel_rot_nm_per_rad=50.0, D_rel_rot_nms_per_rad=2.0))
    m0, _ = pushed_metrics(robot, short_reference, base, "entire")
    m1, _ = pushed_metrics(robot, short_reference, stiff, "entire")
    assert m1["rel_rot_error_rad"] < 0.4 * m0["rel_rot_error_rad"]
    assert m1["rel_error_m"] <= 2.0 * m0["rel_error_m"] + 1e-3  # position keeping is not traded away
    assert m1["abs_error_m"] > 0.7 * m0["abs_error_m"]  # and the pair stays compliant


@pytest.fixture(scope="module")
def redundant():  # type: ignore[no-untyped-def]
    robot = Robot(RobotConfig(redundant=True))
    cmp, _ = learn_cmp(robot, LearnConfig(task=TaskSpec(duration_s=8.0)))
    return robot, reference_from_cmp(robot, cmp)


@pytest.mark.slow
def test_redundant_arms_keep_the_table_one_claims(redundant) -> None:  # type: ignore[no-untyped-def]
    robot, reference = redundant
    assert robot.n_q == 14
    m = {v: pushed_metrics(robot, reference, ControllerConfig(), v)[0] for v in ("rec", "biman", "vft", "entire")}
    assert m["biman"]["rel_error_m"] <= 0.2 * m["rec"]["rel_error_m"]
    assert m["entire"]["rel_error_m"] <= 0.2 * m["rec"]["rel_error_m"]
    assert m["entire"]["abs_error_m"] >= 1.5 * m["biman"]["abs_error_m"]
    assert m["vft"]["abs_error_m"] >= 1.5 * m["biman"]["abs_error_m"]
    for v in m:
        assert abs(m[v]["perturbation_n"] - m[v]["applied_n"]) <= 0.1 * m[v]["applied_n"], v


def null_space_deviation_rad(robot: Robot, q: np.ndarray, q_d: np.ndarray) -> float:
    """|(I - J^+ J)(q - q_d)|: how far the arms drifted from the demonstrated posture without moving the task."""
    from app.kinematics import ArmKinematics

    _, J, _ = ArmKinematics(robot).task(q)
    return float(np.linalg.norm((np.eye(robot.n_q) - np.linalg.pinv(J) @ J) @ (q - q_d)))


@pytest.mark.slow
def test_redundant_null_space_task_keeps_the_demonstrated_posture(redundant) -> None:  # type: ignore[no-untyped-def]
    robot, reference = redundant
    # the IK kept the demonstrated (home) posture in the null space: E1 stays near 0 along the task
    assert np.abs(reference.q_d[:, [2, 9]]).max() < 0.05
    deviations = {}
    for K_s1 in (0.0, 3.0):
        m, episode = pushed_metrics(robot, reference, ControllerConfig(K_s1=K_s1), "entire")
        k = int(np.argmax(np.linalg.norm(episode.push_n[:, 0], axis=1)))
        deviations[K_s1] = null_space_deviation_rad(robot, episode.q[k], episode.q_d[k])
        assert m["rel_error_m"] < 0.05
        assert m["posture_dev_rad"] > 0.1  # the push deflects the arms a lot (in the task) ...
    assert deviations[3.0] < 0.01  # ... but the posture in the null space stays within 10 mrad
    assert deviations[3.0] < 0.8 * deviations[0.0]  # and the null-space torque is what tightens it
