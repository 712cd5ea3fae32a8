"""The controller's terms, switches, gains and the load re-expression."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.controller import (
    VARIANTS,
    Controller,
    ControllerConfig,
    Gains,
    expected_load_torque,
    variant_switches,
)
from app.errors import InputError, UnknownNameError
from app.kinematics import ArmKinematics
from app.robot import ARMS, Robot


def test_each_variant_switches_its_terms(robot: Robot, short_reference) -> None:  # type: ignore[no-untyped-def]
    ref = short_reference
    k = len(ref.t_s) // 2
    q = ref.q_d[k] + 0.02  # off the reference, so every feedback term is active
    qd = np.full(robot.n_q, 0.1)
    tau_m = np.full(robot.n_q, 1.0)
    for name, switches in VARIANTS.items():
        c = Controller(robot, ref, ControllerConfig(switches=switches)).step(ref.t_s[k], q, qd, tau_m)
        assert np.any(c.tau_rec != 0) == switches.tau_rec, name
        assert np.any(c.tau_biman != 0) == switches.tau_biman, name
        assert np.any(c.tau_vft != 0) == switches.tau_vft, name
        np.testing.assert_allclose(c.tau_ff, c.tau_rec + c.tau_biman + c.tau_vft)
        np.testing.assert_allclose(
            c.tau_u, np.clip(c.tau_impedance + c.f_dyn + c.tau_ff, -robot.tau_max_nm, robot.tau_max_nm)
        )


def test_unknown_variant_and_bad_gains_are_refused() -> None:
    with pytest.raises(UnknownNameError, match="entire"):
        variant_switches("all")
    with pytest.raises(InputError, match="K_q"):
        Gains(K_q_nm_per_rad=float("nan"))
    with pytest.raises(InputError, match="K_rel_pos"):
        Gains(K_rel_pos_n_per_m=-5.0)
    with pytest.raises(InputError):
        Gains(K_abs_pos_n_per_m=1e9)
    with pytest.raises(UnknownNameError):
        ControllerConfig(expected_torque="guess")  # type: ignore[arg-type]


def test_torque_commands_respect_the_lwr4_limits(robot: Robot, short_reference) -> None:  # type: ignore[no-untyped-def]
    ref = short_reference
    c = Controller(robot, ref).step(0.0, ref.q_d[0] + 1.0, np.zeros(robot.n_q), np.zeros(robot.n_q))
    assert c.saturated and np.all(np.abs(c.tau_u) <= robot.tau_max_nm)


def test_the_reexpressed_load_torque_matches_the_plant_gravity_at_another_posture(
    robot: Robot, short_reference
) -> None:  # type: ignore[no-untyped-def]
    # Independent: MuJoCo's gravity of the loaded plant minus pinocchio's gravity of the bare arms is the
    # load torque; re-expressed from the reference posture it must match at a deflected posture. The
    # load's lever along its weight is unobservable from one wrench, so its moment is not exact; the
    # force it implies at the TCP is, and that is what the perturbation estimate needs.
    ref = short_reference
    kin = ArmKinematics(robot)
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    pin_data = robot.pin_model.createData()
    import pinocchio as pin

    k = len(ref.t_s) // 3
    q = ref.q_d[k] + np.linspace(-0.15, 0.15, robot.n_q)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    load_true = data.qfrc_bias - pin.computeGeneralizedGravity(robot.pin_model, pin_data, q)
    tcps = kin.tcp_states(q)
    for i, arm in enumerate(ARMS):
        sl = robot.arm_slice(arm)
        reexpressed = expected_load_torque(tcps[i].J, tcps[i].R, ref.wrench_d[k, i], ref.r_flange[k, i])
        recorded = ref.tau_rec[k, sl]
        # what a wrong expected torque does to the force estimate (J^+)^T dtau at the TCP
        force_err_re = np.linalg.norm(np.linalg.solve(tcps[i].J.T, reexpressed - load_true[sl])[:3])
        force_err_rec = np.linalg.norm(np.linalg.solve(tcps[i].J.T, recorded - load_true[sl])[:3])
        assert force_err_re < 0.1, (arm, force_err_re)  # newtons: the weight is re-expressed exactly
        assert force_err_rec > 10 * force_err_re, (arm, force_err_rec)  # the recorded torque is far off
        # the force part is exact: the estimated load weight is the payload's
        assert np.linalg.norm(ref.wrench_d[k, i, :3]) == pytest.approx(2.5 * 9.81, rel=0.01)


def test_displacement_translation_reproduces_the_quasi_static_tcp_displacement(robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    from app.controller import displacement_translation

    kin = ArmKinematics(robot)
    K_q = 25.0
    for _ in range(5):
        q = robot.q_home + rng.uniform(-0.2, 0.2, robot.n_q)
        tcp_1, tcp_2 = kin.tcp_states(q)
        force = rng.normal(size=3) * 10.0
        dx_1 = tcp_1.J[:3] @ (tcp_1.J[:3].T @ force) / K_q  # arm 1 under the force, joint stiffness K_q
        tau_2 = displacement_translation(tcp_1.J, tcp_2.J, force)
        dx_2 = tcp_2.J[:3] @ (tau_2 / K_q)  # arm 2 under the translated torque
        np.testing.assert_allclose(dx_2, dx_1, atol=1e-9)
        # the smallest joint deflection that does it: orthogonal to the null space of the position rows
        null = np.linalg.svd(tcp_2.J[:3])[2][3:]
        np.testing.assert_allclose(null @ tau_2, 0.0, atol=1e-9)


def test_unknown_translation_is_refused() -> None:
    with pytest.raises(UnknownNameError, match="displacement"):
        ControllerConfig(vft_translation="copy")  # type: ignore[arg-type]
