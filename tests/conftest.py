"""Shared fixtures: robots are expensive to build, so each variant is built once per session."""

from __future__ import annotations

import numpy as np
import pytest

from app.kinematics import ArmKinematics
from app.robot import Robot, RobotConfig


@pytest.fixture(scope="session")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="session")
def robot_unloaded() -> Robot:
    return Robot(RobotConfig(load_kg=0.0))


@pytest.fixture(scope="session")
def robot_redundant() -> Robot:
    return Robot(RobotConfig(redundant=True))


@pytest.fixture(scope="session")
def kin(robot: Robot) -> ArmKinematics:
    return ArmKinematics(robot)


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


SHORT_TASK_S = 8.0


@pytest.fixture(scope="session")
def short_cmp(robot: Robot):  # type: ignore[no-untyped-def]
    """A CMP learned on the real plant for an 8 s version of the task (the pipeline as in the paper)."""
    from app.learning import LearnConfig, learn_cmp
    from app.trajectory import TaskSpec

    cmp, run = learn_cmp(robot, LearnConfig(task=TaskSpec(duration_s=SHORT_TASK_S)))
    return cmp, run


@pytest.fixture(scope="session")
def short_reference(robot: Robot, short_cmp):  # type: ignore[no-untyped-def]
    from app.control import reference_from_cmp

    return reference_from_cmp(robot, short_cmp[0])
