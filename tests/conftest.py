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
