"""The control law (app.control): each term against an independent computation, switches, gains."""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from app.control import (
    GAIN_LIMITS,
    VARIANTS,
    Controller,
    ControllerConfig,
    Gains,
    Reference,
    TermsTable,
    variant_switches,
)
from app.control.laws import displacement_translation, expected_load_torque
from app.errors import InputError, UnknownNameError
from app.kinematics import ArmKinematics, task_jacobian
from app.robot import ARMS, Robot
from app.sim import Measurement, Plant


def _off_reference_state(robot: Robot, ref: Reference) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    k = len(ref.t_s) // 2
    q = ref.q_d[k] + 0.02  # off the reference, so every feedback term is active
    return float(ref.t_s[k]), q, np.full(robot.n_q, 0.1), np.full(robot.n_q, 1.0)


def test_each_variant_switches_its_terms(robot: Robot, short_reference: Reference) -> None:
    t, q, qd, tau_m = _off_reference_state(robot, short_reference)
    for name, switches in VARIANTS.items():
        c = Controller(robot, short_reference, ControllerConfig(switches=switches)).step(t, q, qd, tau_m)
        assert np.any(c.tau_rec != 0) == switches.tau_rec, name
        assert np.any(c.tau_biman != 0) == switches.tau_biman, name
        assert np.any(c.tau_vft != 0) == switches.tau_vft, name
        np.testing.assert_allclose(c.tau_ff, c.tau_rec + c.tau_biman + c.tau_vft)
        np.testing.assert_allclose(
            c.tau_u, np.clip(c.tau_impedance + c.f_dyn + c.tau_ff, -robot.tau_max_nm, robot.tau_max_nm)
        )


def test_f_dyn_and_the_expected_torque_are_pinocchios_rnea(robot: Robot, short_reference: Reference) -> None:
    # Independent: pinocchio's rnea at the reference acceleration (f_dyn, plus the joints' viscous
    # friction) and, on the first tick (no acceleration estimate yet), at zero acceleration.
    ref = short_reference
    t, q, qd, tau_m = _off_reference_state(robot, ref)
    k = ref.row(t)
    data = robot.pin_model.createData()
    config = ControllerConfig(switches=VARIANTS["entire"], expected_torque="recorded")
    c = Controller(robot, ref, config).step(t, q, qd, tau_m)
    f_dyn = pin.rnea(robot.pin_model, data, q, qd, ref.qdd_d[k]) + robot.damping * qd
    np.testing.assert_allclose(c.f_dyn, f_dyn, atol=1e-10)
    expected = pin.rnea(robot.pin_model, data, q, qd, np.zeros(robot.n_q)) + ref.tau_rec[k]
    np.testing.assert_allclose(c.tau_expected, expected, atol=1e-10)
    np.testing.assert_allclose(c.dtau, expected - tau_m, atol=1e-10)


def test_tau_biman_is_the_task_jacobian_transpose_of_the_task_force(robot: Robot, short_reference: Reference) -> None:
    # Independent: the task Jacobian by central finite differences of the TCP positions (rows of
    # position), and J^T (K e + D e_dot) with e_dot from it.
    ref = short_reference
    t, q, qd, tau_m = _off_reference_state(robot, ref)
    gains = Gains()
    c = Controller(robot, ref, ControllerConfig(switches=VARIANTS["biman"], gains=gains)).step(t, q, qd, tau_m)
    kin = ArmKinematics(robot)
    J = task_jacobian(*(tcp.J for tcp in kin.tcp_states(q)))
    h = 1e-6
    J_fd = np.empty((12, robot.n_q))
    for j in range(robot.n_q):
        dq = np.zeros(robot.n_q)
        dq[j] = h
        (a1, a2), (b1, b2) = kin.tcp_states(q + dq), kin.tcp_states(q - dq)
        J_fd[0:3, j] = (0.5 * (a1.p + a2.p) - 0.5 * (b1.p + b2.p)) / (2 * h)
        J_fd[6:9, j] = ((a2.p - a1.p) - (b2.p - b1.p)) / (2 * h)
    np.testing.assert_allclose(J[[0, 1, 2, 6, 7, 8]], J_fd[[0, 1, 2, 6, 7, 8]], atol=1e-7)
    k = ref.row(t)
    e_dot = ref.v_d[k] - J @ qd
    force = gains.K_task() * c.e_task + gains.D_task() * e_dot
    np.testing.assert_allclose(c.tau_biman, J.T @ force, atol=1e-9)


def _settled_under_push(robot: Robot, ref: Reference, force: np.ndarray) -> Measurement:
    """The plant at rest at the reference's start under a known push on the left TCP (a stiff PD with the
    plant's own gravity holds it), measured."""
    plant = Plant(robot)
    q = ref.q_d[0].copy()
    plant.reset(q)
    plant.set_push("left", force)
    data = plant.data
    meas = plant.measure()
    for _ in range(4000):
        meas = plant.step(600.0 * (q - meas.q) - 60.0 * meas.qd + data.qfrc_bias[robot.dof_ids])
    assert np.abs(meas.qd).max() < 1e-6
    return meas


def test_the_aligned_copy_is_filtered_and_restarts_when_switched_on(robot: Robot, short_reference: Reference) -> None:
    meas = _settled_under_push(robot, short_reference, np.array([0.0, 15.0, 0.0]))
    aligned = ControllerConfig(switches=VARIANTS["entire"], vft_translation="aligned")
    c = Controller(robot, short_reference, aligned)
    first = c.step(0.0, meas.q, meas.qd, meas.tau_measured).tau_vft.copy()
    for _ in range(300):  # the same measurement: only the force filter changes, towards the estimate
        steady = c.step(0.0, meas.q, meas.qd, meas.tau_measured).tau_vft.copy()
    assert np.linalg.norm(steady - first) > 1.0
    c.set_config(aligned.with_variant("biman"))  # tau_vft off for a tick, then on again
    c.step(0.0, meas.q, meas.qd, meas.tau_measured)
    c.set_config(aligned)
    again = c.step(0.0, meas.q, meas.qd, meas.tau_measured).tau_vft
    np.testing.assert_allclose(again, first, atol=1e-9)  # the filter starts again from zero, not from stale


def test_the_estimate_recovers_a_known_static_push_and_tau_vft_copies_it(
    robot: Robot, short_reference: Reference
) -> None:
    # Independent: a known force on the plant at rest; the controller's estimate from the sensors must
    # return it, and tau_vft must be the other arm's J^T of it.
    ref = short_reference
    force = np.array([4.0, 12.0, -3.0])
    meas = _settled_under_push(robot, ref, force)
    c = Controller(robot, ref, ControllerConfig(switches=VARIANTS["vft"])).step(0.0, meas.q, meas.qd, meas.tau_measured)
    # at rest the posture-mode expected torque is the loaded plant's gravity up to the load's lever
    np.testing.assert_allclose(c.wrench_est[0, :3], force, atol=0.05)
    assert np.linalg.norm(c.wrench_est[1, :3]) < 0.05
    tcps = ArmKinematics(robot).tcp_states(meas.q)
    np.testing.assert_allclose(c.tau_vft[robot.arm_slice("right")], tcps[1].J.T @ c.wrench_est[0], atol=1e-9)


def test_unknown_variant_and_bad_gains_are_refused() -> None:
    with pytest.raises(UnknownNameError, match="entire"):
        variant_switches("all")
    with pytest.raises(InputError, match="K_q"):
        Gains(K_q_nm_per_rad=float("nan"))
    with pytest.raises(InputError, match="K_rel_pos"):
        Gains(K_rel_pos_n_per_m=-5.0)
    with pytest.raises(InputError):
        Gains(K_abs_pos_n_per_m=1e9)
    with pytest.raises(InputError, match="K_q"):
        Gains(K_q_nm_per_rad=True)  # a bool is not a gain
    with pytest.raises(InputError, match="damping_ratio"):
        Gains(damping_ratio=0.0)  # the floor keeps the joints damped
    with pytest.raises(UnknownNameError, match="K_q_nm_per_rad"):
        Gains().updated(K_q=30.0)
    with pytest.raises(UnknownNameError):
        ControllerConfig(expected_torque="guess")  # type: ignore[arg-type]


def test_gain_limits_cover_every_field_and_contain_the_defaults() -> None:
    defaults = Gains()
    assert list(GAIN_LIMITS) == list(defaults.__dataclass_fields__)
    for name, limit in GAIN_LIMITS.items():
        assert limit.low <= getattr(defaults, name) <= limit.high, name
        Gains().updated(**{name: limit.high})  # the bounds themselves are accepted
    assert GAIN_LIMITS["K_q_nm_per_rad"].low > 0 and GAIN_LIMITS["damping_ratio"].low > 0


def test_torque_commands_respect_the_lwr4_limits(robot: Robot, short_reference: Reference) -> None:
    ref = short_reference
    c = Controller(robot, ref).step(0.0, ref.q_d[0] + 1.0, np.zeros(robot.n_q), np.zeros(robot.n_q))
    assert c.saturated and np.all(np.abs(c.tau_u) <= robot.tau_max_nm)


def test_saturate_into_clamps_in_place_and_a_nan_stays_and_counts() -> None:
    from app.control.laws import saturate_into

    limit = np.array([1.0, 2.0, 3.0])
    tau = np.array([0.5, -2.5, 3.0])
    assert saturate_into(tau, limit) and tau.tolist() == [0.5, -2.0, 3.0]
    tau = np.array([0.5, -1.5, -3.0])
    assert not saturate_into(tau, limit) and tau.tolist() == [0.5, -1.5, -3.0]
    tau = np.array([np.nan, 0.0, 0.0])
    assert saturate_into(tau, limit) and np.isnan(tau[0])


@pytest.mark.parametrize(
    "variant, translation, hold",
    [("entire", "force", False), ("entire", "aligned", True), ("entire", "displacement", False),
     ("biman", "force", True), ("none", "force", False)],
)  # fmt: skip
def test_a_tick_writes_every_term_of_its_row_whatever_the_row_held(
    robot: Robot, short_reference: Reference, variant: str, translation: str, hold: bool
) -> None:
    """The tick writes each term into its row in place: a row full of NaN before gives the row a zeroed one does."""
    ref = short_reference
    base = ControllerConfig(vft_translation=translation).with_variant(variant)
    config = replace(base, switches=base.switches._replace(tau_hold=hold))
    rows = []
    for fill in (0.0, np.nan):
        c = Controller(robot, ref, config)
        table = TermsTable.zeros(3, robot.n_q)
        for column in table[:-1]:
            column[:] = fill
        rng = np.random.default_rng(7)
        for k in range(3):
            q = ref.q_d[k] + 0.01 * rng.standard_normal(robot.n_q)
            qd, tau = 0.1 * rng.standard_normal(robot.n_q), rng.standard_normal(robot.n_q)
            c.step_into(table, k, k * ref.dt_s, q, qd, tau)
        rows.append(table)
    for name, zeroed, stale in zip(TermsTable._fields, *rows, strict=True):
        np.testing.assert_array_equal(stale, zeroed, err_msg=name)
    assert np.all(np.isfinite(rows[1].tau_u))


def test_a_state_of_the_wrong_shape_is_refused(robot: Robot, short_reference: Reference) -> None:
    c = Controller(robot, short_reference)
    with pytest.raises(InputError, match="shape"):
        c.step(0.0, np.zeros(3), np.zeros(robot.n_q), np.zeros(robot.n_q))


def test_the_reexpressed_load_torque_matches_the_plant_gravity_at_another_posture(
    robot: Robot, short_reference: Reference
) -> None:
    # Independent: MuJoCo's gravity of the loaded plant minus pinocchio's gravity of the bare arms is the
    # load torque; re-expressed from the reference posture it must match at a deflected posture. The
    # load's lever along its weight is unobservable from one wrench, so its moment is not exact; the
    # force it implies at the TCP is, and that is what the perturbation estimate needs.
    ref = short_reference
    kin = ArmKinematics(robot)
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    pin_data = robot.pin_model.createData()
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


def test_displacement_translation_reproduces_the_quasi_static_tcp_displacement(
    robot: Robot, rng: np.random.Generator
) -> None:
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


def test_gains_changed_in_flight_take_effect_on_the_next_tick(robot: Robot, short_reference: Reference) -> None:
    # Independent: the joint impedance K_q (q_d - q) + D_q (qd_d - qd) with D_q = 2 zeta sqrt(K_q M_jj(home)).
    ref = short_reference
    t, q, qd, tau_m = _off_reference_state(robot, ref)
    k = ref.row(t)
    M_home = np.diag(pin.crba(robot.pin_model, robot.pin_model.createData(), robot.q_home))
    c = Controller(robot, ref)
    for K_q, zeta in ((25.0, 0.7), (50.0, 0.3), (120.0, 1.5)):
        c.set_config(ControllerConfig(gains=Gains().updated(K_q_nm_per_rad=K_q, damping_ratio=zeta)))
        expected = K_q * (ref.q_d[k] - q) + 2 * zeta * np.sqrt(K_q * M_home) * (ref.qd_d[k] - qd)
        np.testing.assert_allclose(c.step(t, q, qd, tau_m).tau_impedance, expected, atol=1e-10)


def test_later_ticks_call_the_compiled_tick_directly_with_the_dispatchers_results(
    robot: Robot, short_reference: Reference
) -> None:
    """After a context's first tick the controller calls the compiled version the dispatcher chose, and gets
    the same terms bit for bit; other dtypes and layouts of the state are converted, not misread."""
    from app.control import TermsTable
    from app.control.laws import control_tick

    t, q, qd, tau_m = _off_reference_state(robot, short_reference)
    direct, dispatched = Controller(robot, short_reference), Controller(robot, short_reference)
    a, b = TermsTable.zeros(3, robot.n_q), TermsTable.zeros(3, robot.n_q)
    direct.step_into(a, 0, t, q, qd, tau_m)
    assert direct._tick is not control_tick and direct._tick.__name__ == "control_tick"
    dispatched.step_into(b, 0, t, q, qd, tau_m)
    dispatched._tick = control_tick
    strided = np.repeat(qd, 2)[::2]  # the same values, not contiguous
    for row, t_s, state in ((1, t, (q + 0.01, qd, tau_m)), (2, 1, (q.astype(np.float32), strided, tau_m.astype(int)))):
        direct.step_into(a, row, t_s, *state)
        dispatched.step_into(b, row, float(t_s), *(np.ascontiguousarray(x, dtype=float) for x in state))
    assert not np.array_equal(a.q_d[1], a.q_d[2])  # the time was read as 1 s, not as the bits of an int
    for name, x, y in zip(TermsTable._fields, a, b, strict=True):
        assert np.array_equal(x, y), name


def test_step_into_keeps_every_row_and_step_reuses_its_own(robot: Robot, short_reference: Reference) -> None:
    from app.control import TermsTable

    t, q, qd, tau_m = _off_reference_state(robot, short_reference)
    c = Controller(robot, short_reference)
    table = TermsTable.zeros(2, robot.n_q)
    c.step_into(table, 0, t, q, qd, tau_m)
    c.step_into(table, 1, t, q + 0.01, qd, tau_m)
    assert not np.allclose(table.tau_u[0], table.tau_u[1])
    first = c.step(t, q, qd, tau_m)
    kept = first.tau_u.copy()
    second = c.step(t, q + 0.01, qd, tau_m)
    assert second.tau_u is first.tau_u and not np.allclose(kept, second.tau_u)  # views: copy what must outlive


def test_the_reference_velocity_is_the_derivative_of_the_reference_pose(
    robot: Robot, short_reference: Reference
) -> None:
    # Independent: central differences of the tabulated absolute and relative positions in time.
    ref = short_reference
    dt = ref.dt_s
    p_rel_world = np.einsum("nij,nj->ni", ref.R_absd, ref.p_reld_abs)
    for k in range(200, len(ref.t_s) - 200, 500):
        np.testing.assert_allclose(ref.v_d[k, 0:3], (ref.p_absd[k + 1] - ref.p_absd[k - 1]) / (2 * dt), atol=2e-5)
        np.testing.assert_allclose(ref.v_d[k, 6:9], (p_rel_world[k + 1] - p_rel_world[k - 1]) / (2 * dt), atol=2e-5)
    # and the tabulated pose is the mean and difference of MuJoCo's own TCP sites at q_d
    data = mujoco.MjData(robot.mj_model)
    k = len(ref.t_s) // 2
    data.qpos[:] = ref.q_d[k]
    mujoco.mj_kinematics(robot.mj_model, data)
    p_1, p_2 = (data.site_xpos[robot.tcp_site_id[a]] for a in ARMS)
    np.testing.assert_allclose(ref.p_absd[k], 0.5 * (p_1 + p_2), atol=1e-9)
    np.testing.assert_allclose(p_rel_world[k], p_2 - p_1, atol=1e-9)


@pytest.mark.slow
def test_a_second_process_loads_the_compiled_law_from_the_cache(short_reference: Reference) -> None:
    import subprocess
    import sys

    script = (
        "import numpy as np\n"
        "from app.robot import Robot\n"
        "from app.control import Controller, reference_from_cmp\n"
        "from app.control.laws import control_tick\n"
        "from app.learning import LearnConfig, learn_cmp\n"
        "from app.trajectory import TaskSpec\n"
        "robot = Robot()\n"
        "n = robot.n_q\n"
        "from app.control.reference import build_reference\n"
        "from app.kinematics import ArmKinematics\n"
        "t = np.arange(3) * 0.001\n"
        "q = np.tile(robot.q_home, (3, 1))\n"
        "ref = build_reference(ArmKinematics(robot), t, q, 0 * q, 0 * q, 0 * q)\n"
        "Controller(robot, ref).step(0.0, robot.q_home.copy(), np.zeros(n), np.zeros(n))\n"
        "s = control_tick.stats\n"
        "print(sum(s.cache_hits.values()), sum(s.cache_misses.values()))\n"
    )
    for _ in range(2):  # the first run may compile (a fresh checkout); the second must not
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True)
    hits, misses = (int(v) for v in out.stdout.split())
    assert hits >= 1 and misses == 0, out.stdout
