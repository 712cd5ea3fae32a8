"""The plant: torque sensors against independent computations, pushes, divergence."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.errors import DivergenceError, InputError, UnknownNameError
from app.kinematics import ArmKinematics
from app.robot import ARMS, Robot
from app.sim import Plant, SensorConfig


def test_sensor_reads_the_actuator_torque_at_rest(robot: Robot) -> None:
    plant = Plant(robot)
    hold = plant.data.qfrc_bias[robot.dof_ids].copy()
    for _ in range(3):
        meas = plant.step(hold)
    np.testing.assert_allclose(meas.tau_measured, plant.data.qfrc_actuator[robot.dof_ids], atol=1e-9)
    assert np.abs(meas.qd).max() < 1e-9


def test_sensor_equals_the_link_side_generalized_force_in_motion(robot: Robot, rng: np.random.Generator) -> None:
    # Independent: the joint transmits to its link what the motor gives minus rotor inertia and friction.
    plant = Plant(robot)
    d = plant.data
    for _ in range(200):
        tau = d.qfrc_bias[robot.dof_ids] + 5.0 * rng.standard_normal(robot.n_q)
        meas = plant.step(tau)
        dof = robot.dof_ids
        link_side = d.qfrc_actuator[dof] + d.qfrc_passive[dof] + d.qfrc_constraint[dof] - robot.armature * d.qacc[dof]
        np.testing.assert_allclose(meas.tau_measured, link_side, atol=1e-8)
    assert np.abs(meas.qd).max() > 0.05  # the arms really moved


@pytest.mark.parametrize("arm", ARMS)
def test_a_known_static_push_is_recovered_from_the_joint_torques(robot: Robot, arm: str) -> None:
    plant = Plant(robot)
    kin = ArmKinematics(robot)
    q0 = robot.q_home.copy()
    force = np.array([6.0, -9.0, 12.0])
    plant.set_push(arm, force)
    d = plant.data
    meas = plant.measure()
    for _ in range(3000):  # a stiff joint PD with the plant's own gravity: settles under the push
        tau = 400.0 * (q0 - meas.q) - 40.0 * meas.qd + d.qfrc_bias[robot.dof_ids]
        meas = plant.step(tau)
    assert np.abs(meas.qd).max() < 1e-6
    mujoco.mj_forward(plant.model, d)
    gravity = d.qfrc_bias[robot.dof_ids]  # loaded plant, at rest: the expected link-side torque
    sl = robot.arm_slice(arm)
    tcp = kin.tcp_states(meas.q)[ARMS.index(arm)]
    wrench = np.linalg.solve(tcp.J.T, (gravity - meas.tau_measured)[sl])
    np.testing.assert_allclose(wrench[:3], force, atol=1e-3)
    np.testing.assert_allclose(wrench[3:], 0.0, atol=1e-3)  # a push at the TCP has no moment about it


def test_an_off_tcp_push_applies_its_moment(robot: Robot) -> None:
    # Independent: pinocchio's Jacobian of the point where the force acts (the controller's model has
    # the same arms): J_p^T f is the generalized force MuJoCo makes of the body force.
    import pinocchio as pin

    plant = Plant(robot)
    m, d = plant.model, plant.data
    force, point_local = np.array([3.0, 5.0, -4.0]), np.array([0.02, -0.05, 0.1])
    plant.set_push("right", force, point_local)
    mujoco.mj_forward(m, d)
    base = d.qfrc_smooth.copy()
    plant._apply_pushes()
    mujoco.mj_forward(m, d)
    model = pin.Model(robot.pin_model)  # a copy: the robot's own model stays as it is
    frame = model.frames[robot.tcp_frame_id["right"]]
    point_frame = model.addFrame(
        pin.Frame("push_point", frame.parentJoint, frame.parentFrame, pin.SE3(np.eye(3), point_local), pin.OP_FRAME)
    )
    data = model.createData()
    pin.computeJointJacobians(model, data, d.qpos.copy())
    pin.updateFramePlacements(model, data)
    J = pin.getFrameJacobian(model, data, point_frame, pin.LOCAL_WORLD_ALIGNED)[:3]
    np.testing.assert_allclose(d.qfrc_smooth - base, J.T @ force, atol=1e-9)
    assert np.abs((d.qfrc_smooth - base)[robot.arm_slice("left")]).max() < 1e-12


def test_sensor_equals_mujocos_inverse_dynamics_of_the_motion(robot: Robot, rng: np.random.Generator) -> None:
    # Independent: mj_inverse gives the generalized force the motion needs beyond the passive forces;
    # the link side of each joint carries that plus its friction, less the rotor's inertia.
    plant = Plant(robot)
    m, d = plant.model, plant.data
    probe = mujoco.MjData(m)
    dof = robot.dof_ids
    for _ in range(100):
        q, qd = d.qpos.copy(), d.qvel.copy()
        meas = plant.step(d.qfrc_bias[dof] + 8.0 * rng.standard_normal(robot.n_q))
        probe.qpos[:], probe.qvel[:], probe.qacc[:] = q, qd, d.qacc  # qacc of the step just taken
        mujoco.mj_inverse(m, probe)
        link_side = probe.qfrc_inverse[dof] + probe.qfrc_passive[dof] - robot.armature * d.qacc[dof]
        np.testing.assert_allclose(meas.tau_measured, link_side, atol=1e-7)
    assert np.abs(meas.qd).max() > 0.02


def test_every_joint_has_a_torque_sensor_on_its_axis(robot: Robot, robot_redundant: Robot) -> None:
    for r in (robot, robot_redundant):
        m = r.mj_model
        names = [m.sensor(i).name for i in range(m.nsensor) if m.sensor_type[i] == mujoco.mjtSensor.mjSENS_TORQUE]
        assert names == list(r.joint_names)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for name, joint in zip(names, r.joint_ids, strict=True):
            site = m.sensor_objid[m.sensor(name).id]
            np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3)[:, 2], d.xaxis[joint], atol=1e-12)
            np.testing.assert_allclose(d.site_xpos[site], d.xanchor[joint], atol=1e-12)


def test_sensor_bias(robot: Robot) -> None:
    ideal, biased = Plant(robot), Plant(robot, SensorConfig(bias_nm=0.3))
    hold = ideal.data.qfrc_bias[robot.dof_ids].copy()
    np.testing.assert_allclose(biased.step(hold).tau_measured - ideal.step(hold).tau_measured, 0.3, atol=1e-12)
    with pytest.raises(InputError, match="bias"):
        SensorConfig(bias_nm=float("inf"))


def test_sensor_noise_and_filter(robot: Robot) -> None:
    noisy = Plant(robot, SensorConfig(noise_std_nm=0.5, seed=1))
    filtered = Plant(robot, SensorConfig(noise_std_nm=0.5, cutoff_hz=5.0, seed=1))
    hold = noisy.data.qfrc_bias[robot.dof_ids].copy()
    raw = np.array([noisy.step(hold).tau_measured - hold for _ in range(500)])
    smooth = np.array([filtered.step(hold).tau_measured - hold for _ in range(500)])
    assert 0.4 < raw.std() < 0.6
    assert smooth[200:].std() < 0.3 * raw.std()
    with pytest.raises(InputError):
        SensorConfig(noise_std_nm=-1.0)


def test_bad_pushes_are_refused_and_divergence_is_caught(robot: Robot) -> None:
    plant = Plant(robot)
    with pytest.raises(InputError, match="finite"):
        plant.set_push("left", np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(InputError, match="limit"):
        plant.set_push("left", np.array([1e6, 0.0, 0.0]))
    with pytest.raises(UnknownNameError):
        plant.set_push("middle", np.zeros(3))
    assert not plant.push_force_n("left").any()  # nothing was applied by the refused calls
    with pytest.raises(DivergenceError):
        plant.step(np.full(robot.n_q, np.nan))
    meas = plant.reset()
    np.testing.assert_allclose(meas.q, robot.q_home)


def test_bad_point_forces_are_refused_and_a_good_one_acts_on_its_arm(robot: Robot) -> None:
    """set_point_forces checks each force and point on Python floats: every way of a bad row is refused,
    nothing of a refused call is applied, and a good force shows in push_force_n and in xfrc_applied."""
    plant = Plant(robot)
    body = robot.mj_model.body("left/link4").id
    good_f, good_p = np.array([[0.0, 3.0, 0.0]]), np.array([[0.5, 0.0, 0.8]])
    for f, p in (
        ([[np.nan, 0.0, 0.0]], good_p),
        ([[0.0, np.inf, 0.0]], good_p),
        (good_f, [[0.5, np.nan, 0.8]]),
        (good_f, [[0.5, 0.0, -np.inf]]),
        (good_f, np.zeros((2, 3))),  # one point too many
    ):
        with pytest.raises(InputError, match="finite"):
            plant.set_point_forces([body], np.asarray(f), np.asarray(p))
    with pytest.raises(InputError, match="not a link"):
        plant.set_point_forces([0], good_f, good_p)  # the world body
    with pytest.raises(InputError, match="sum"):
        plant.set_point_forces([body, body], np.array([[0.0, 150.0, 0.0], [0.0, 150.0, 0.0]]), np.tile(good_p, (2, 1)))
    assert not plant.push_force_n("left").any()
    plant.set_point_forces([body], good_f, good_p)
    np.testing.assert_array_equal(plant.push_force_n("left"), good_f[0])
    assert not plant.push_force_n("right").any()
    plant.step(plant.data.qfrc_bias[robot.dof_ids].copy())
    np.testing.assert_array_equal(plant.data.xfrc_applied[body, :3], good_f[0])


def test_the_plant_steps_as_the_bindings_mj_step_does_and_keeps_the_gil_meanwhile(robot: Robot) -> None:
    """A live plant (hold_gil) calls MuJoCo's C mj_step holding the GIL (app.sim.gil_holding_mj_step): the same
    states as mujoco.mj_step, bit for bit, also after set_load replaced the model, and no other thread runs
    during it."""
    import sys
    import threading

    from app.sim import MJ_STEP_HOLDING_GIL

    assert MJ_STEP_HOLDING_GIL is not None, "libmujoco not found beside the bindings"
    plant = Plant(robot, hold_gil=True)
    plant.set_load("left", 1.5)  # a copied model: its address must follow
    data = mujoco.MjData(plant.model)
    data.qpos[:], data.qvel[:] = plant.data.qpos, plant.data.qvel
    tau = np.linspace(-5.0, 5.0, robot.n_q)
    for _ in range(200):
        plant.step(tau)
        data.ctrl[:] = tau
        mujoco.mj_step(plant.model, data)
    np.testing.assert_array_equal(plant.data.qpos, data.qpos)
    np.testing.assert_array_equal(plant.data.qvel, data.qvel)

    # a thread spinning in Python runs only when this one lets go of the GIL: with a switch interval of
    # 2 s, not during five steps that hold it (the bindings' mj_step lets go at once, and this thread
    # then waits the 2 s for it back)
    spins, stop = [0], threading.Event()

    def spin() -> None:
        while not stop.is_set():
            spins[0] += 1

    interval = sys.getswitchinterval()
    sys.setswitchinterval(2.0)
    spinner = threading.Thread(target=spin, daemon=True)
    try:
        spinner.start()
        while spins[0] == 0:  # let it run once, then take the GIL back (at most one interval)
            pass
        before = spins[0]
        for _ in range(5):
            plant.step(tau)
        during = spins[0] - before
    finally:
        stop.set()
        sys.setswitchinterval(interval)
        spinner.join()
    assert during == 0, f"another thread ran {during} loops during five steps: the step let go of the GIL"


def test_an_offline_plant_turns_a_mujoco_fatal_error_into_an_exception(robot: Robot) -> None:
    """Offline plants keep the bindings' mj_step, which raises mujoco.FatalError (through ctypes, MuJoCo would
    end the process): the reason a plant holds the GIL only when asked to."""
    plant = Plant(robot)
    plant.set_load("left", 1.0)  # a copy of the model, which this test may break
    plant.model.opt.integrator = 99
    with pytest.raises(mujoco.FatalError, match="integrator"):
        plant.step(np.zeros(robot.n_q))
