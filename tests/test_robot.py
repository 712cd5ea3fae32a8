"""The model files and the agreement of the two engines built from them."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from app.errors import InputError, UnknownNameError
from app.kinematics import ArmKinematics
from app.robot import MODELS_DIR, Robot, RobotConfig


def random_q(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.8 * robot.q_min, 0.8 * robot.q_max)


def step_under_noise(model: mujoco.MjModel, rng: np.random.Generator, seconds: float = 1.0) -> mujoco.MjData:
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    lo, hi = model.actuator_ctrlrange.T
    for _ in range(int(seconds / model.opt.timestep)):
        # gravity compensation plus 5% of each joint's torque range as noise
        data.ctrl[:] = np.clip(data.qfrc_bias[: model.nu] + 0.05 * hi * rng.standard_normal(model.nu), lo, hi)
        mujoco.mj_step(model, data)
    return data


@pytest.mark.parametrize(
    "make",
    [
        lambda: mujoco.MjModel.from_xml_path(str(MODELS_DIR / "lwr4" / "lwr4.xml")),
        lambda: mujoco.MjModel.from_xml_path(str(MODELS_DIR / "scene.xml")),
        lambda: Robot().mj_model,
        lambda: Robot(RobotConfig(redundant=True)).mj_model,
        lambda: Robot(RobotConfig(load_kg=0.0)).mj_model,
    ],
    ids=["arm-7dof", "scene-file", "scene-locked", "scene-redundant", "scene-unloaded"],
)
def test_every_model_steps_one_second_under_noisy_torques_without_warnings(make, rng) -> None:  # type: ignore[no-untyped-def]
    model = make()
    assert model.opt.timestep == pytest.approx(1e-3)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    data = step_under_noise(model, rng)
    assert np.all(np.isfinite(data.qpos))
    assert all(w.number == 0 for w in data.warning), [(i, w.number) for i, w in enumerate(data.warning) if w.number]


def test_locked_model_has_six_joints_per_arm_and_prefixed_names(robot: Robot, robot_redundant: Robot) -> None:
    assert robot.n_q == 12 and robot_redundant.n_q == 14
    assert all(n.startswith(("left/", "right/")) for n in robot.joint_names)
    assert "left/e1" not in robot.joint_names and "left/e1" in robot_redundant.joint_names
    m = robot.mj_model
    for i in range(m.nbody):
        name = m.body(i).name
        assert name in ("world", "bimanual") or name.startswith(("left/", "right/")), name


def test_payload_is_in_the_plant_only(robot: Robot) -> None:
    plant_mass = robot.mj_model.body_subtreemass[robot.mj_model.body("bimanual").id]
    pin_mass = sum(inertia.mass for inertia in robot.pin_model.inertias)
    assert plant_mass - pin_mass == pytest.approx(2 * 2.5, abs=1e-9)


@pytest.mark.parametrize("redundant", [False, True])
def test_engines_agree_on_tcp_pose_jacobian_and_gravity(redundant: bool, rng: np.random.Generator) -> None:
    robot = Robot(RobotConfig(redundant=redundant, load_kg=0.0))  # the plant without payload
    kin = ArmKinematics(robot)
    model = robot.mj_model
    data = mujoco.MjData(model)
    pin_data = robot.pin_model.createData()
    for _ in range(20):
        q = random_q(robot, rng)
        data.qpos[:] = q
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        tcps = kin.tcp_states(q)
        for arm, tcp in zip(("left", "right"), tcps, strict=False):
            site = robot.tcp_site_id[arm]
            np.testing.assert_allclose(tcp.p, data.site_xpos[site], atol=1e-9)
            np.testing.assert_allclose(tcp.R, data.site_xmat[site].reshape(3, 3), atol=1e-9)
            jacp = np.zeros((3, model.nv))
            jacr = np.zeros((3, model.nv))
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            np.testing.assert_allclose(tcp.J, np.vstack((jacp, jacr))[:, robot.arm_slice(arm)], atol=1e-9)
        gravity = pin.computeGeneralizedGravity(robot.pin_model, pin_data, q)
        np.testing.assert_allclose(gravity, data.qfrc_bias, atol=1e-9)


def test_rnea_with_armature_and_damping_matches_mujoco_inverse_dynamics(robot_unloaded: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    robot = robot_unloaded
    model = robot.mj_model
    data = mujoco.MjData(model)
    pin_data = robot.pin_model.createData()
    for _ in range(10):
        q, qd, qdd = random_q(robot, rng), rng.normal(size=robot.n_q), rng.normal(size=robot.n_q)
        data.qpos[:], data.qvel[:], data.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(model, data)
        tau = pin.rnea(robot.pin_model, pin_data, q, qd, qdd)
        # pinocchio's rnea already counts the armature; the joint damping is the plant's viscous friction
        np.testing.assert_allclose(tau + robot.damping * qd, data.qfrc_inverse, atol=1e-9)


def test_bad_inputs_raise_clear_errors(robot: Robot, kin: ArmKinematics) -> None:
    with pytest.raises(InputError, match="shape"):
        kin.tcp_states(np.zeros(5))
    with pytest.raises(InputError, match="finite"):
        kin.tcp_states(np.full(robot.n_q, np.nan))
    with pytest.raises(UnknownNameError, match="left, right"):
        robot.arm_slice("middle")
    with pytest.raises(InputError, match="load_kg"):
        RobotConfig(load_kg=float("nan"))
