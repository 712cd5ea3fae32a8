"""Shared fixtures: robots are expensive to build, so each variant is built once per session."""

from __future__ import annotations

import numpy as np
import pytest

from app.cmp import CMP
from app.control import Reference, reference_from_cmp
from app.kinematics import ArmKinematics
from app.learning import LearnConfig, StiffRun, learn_cmp
from app.robot import Robot, RobotConfig
from app.trajectory import TaskSpec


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
def short_cmp(robot: Robot) -> tuple[CMP, StiffRun]:
    """A CMP learned on the real plant for an 8 s version of the task (the pipeline as in the paper)."""
    return learn_cmp(robot, LearnConfig(task=TaskSpec(duration_s=SHORT_TASK_S)))


@pytest.fixture(scope="session")
def short_reference(robot: Robot, short_cmp: tuple[CMP, StiffRun]) -> Reference:
    return reference_from_cmp(robot, short_cmp[0])
