"""The compiled per-tick kernels (app.fastpath) against the reference implementations they fuse."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from app import fastpath
from app.controller import (
    VARIANTS,
    Controller,
    ControllerConfig,
    ControlTerms,
    Gains,
    Reference,
    build_reference,
)
from app.errors import DivergenceError
from app.experiment import Episode, PushProfile, run_episode
from app.kinematics import ArmKinematics, damped_pinv_solve
from app.robot import ARMS, Robot
from app.sim import Plant, SensorConfig, link_side_joint_torques

pytestmark = pytest.mark.skipif(not fastpath.AVAILABLE, reason="numba is not installed or the fast path is off")

TOL = 1e-10


def random_rotation(rng: np.random.Generator, angle: float | None = None) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return pin.exp3(axis * (rng.uniform(0.0, np.pi) if angle is None else angle))


def test_the_flat_terms_layout_is_the_kernels() -> None:
    from app.controller import _TERMS_ROWS

    assert _TERMS_ROWS == fastpath.TERMS_ROWS
    assert set(_TERMS_ROWS) | {"wrench_est", "e_task", "saturated"} == set(ControlTerms._fields)


def test_log3_and_exp3_match_pinocchio(rng: np.random.Generator) -> None:
    # generic angles, tiny ones (Taylor branches) and ones near pi (the singular branch of log3)
    angles = [None] * 30 + [0.0, 1e-9, 1e-6, 1e-4, 3e-3, np.pi - 1e-3, np.pi - 1e-7, np.pi]
    for angle in angles:
        R = random_rotation(rng, angle)
        np.testing.assert_allclose(fastpath.log3(R), pin.log3(R), rtol=0.0, atol=TOL)
        v = pin.log3(R)
        np.testing.assert_allclose(fastpath.exp3(v), pin.exp3(v), rtol=0.0, atol=TOL)


def test_damped_pinv_solve_matches_the_reference(rng: np.random.Generator) -> None:
    cases = []
    for _ in range(20):
        cases.append((rng.normal(size=(6, 6)), 0.02))  # square: the LU path
        cases.append((rng.normal(size=(3, 6)), 0.1))  # wide: the SVD path (displacement translation)
        cases.append((rng.normal(size=(7, 6)), 0.02))  # tall: a redundant arm's J^T
        cases.append((rng.normal(size=(14, 12)), 0.02))
    for _ in range(10):  # square and near-singular: the LU result fails the bound, the damped SVD decides
        U, _, Vt = np.linalg.svd(rng.normal(size=(6, 6)))
        s = np.array([2.0, 1.0, 0.5, 0.3, 0.1, rng.uniform(1e-6, 0.02)])
        cases.append(((U * s) @ Vt, 0.02))
    cases.append((np.zeros((6, 6)), 0.02))  # singular: LAPACK reports it, the SVD path answers
    for J, sigma in cases:
        b = rng.normal(size=J.shape[0])
        x = np.empty(J.shape[1])
        assert fastpath.damped_pinv_solve(np.ascontiguousarray(J), b, sigma, x)
        np.testing.assert_allclose(x, damped_pinv_solve(J, b, sigma), rtol=1e-9, atol=TOL)


@pytest.mark.parametrize("which", ["robot", "robot_redundant"])
def test_rigid_body_matches_pinocchio(which: str, request: pytest.FixtureRequest, rng: np.random.Generator) -> None:
    robot: Robot = request.getfixturevalue(which)
    model, data = robot.pin_model, robot.pin_model.createData()
    tcp_joints = tuple(model.frames[robot.tcp_frame_id[a]].parentJoint for a in ARMS)
    mt = fastpath.model_table(model, tcp_joints)  # type: ignore[arg-type]
    assert mt is not None
    n, nj = robot.n_q, model.njoints
    for _ in range(10):
        q = robot.q_home + rng.uniform(-1.0, 1.0, n)
        qd, qdd_a, qdd_b = rng.normal(size=(3, n)) * 2.0
        oR, op, Jw = np.empty((nj, 3, 3)), np.empty((nj, 3)), np.empty((6, n))
        tau_a, tau_b = np.empty(n), np.empty(n)
        fastpath.rigid_body(mt, q, qd, qdd_a, qdd_b, oR, op, Jw, tau_a, tau_b)
        np.testing.assert_allclose(tau_a, pin.rnea(model, data, q, qd, qdd_a), rtol=0.0, atol=TOL)
        np.testing.assert_allclose(tau_b, pin.rnea(model, data, q, qd, qdd_b), rtol=0.0, atol=TOL)
        pin.computeJointJacobians(model, data, q)
        np.testing.assert_allclose(Jw, data.J, rtol=0.0, atol=TOL)
        for i in range(1, nj):
            np.testing.assert_allclose(oR[i], data.oMi[i].rotation, rtol=0.0, atol=TOL)
            np.testing.assert_allclose(op[i], data.oMi[i].translation, rtol=0.0, atol=TOL)


# -- the controller ---------------------------------------------------------------------------------


def synthetic_reference(robot: Robot, rng: np.random.Generator, n: int = 60) -> Reference:
    """A reference table of smooth random motion about home, with a random learned torque."""
    dt = float(robot.mj_model.opt.timestep)
    t = np.arange(n) * dt
    phase = rng.uniform(0.0, 2.0 * np.pi, robot.n_q)
    amp = rng.uniform(0.05, 0.2, robot.n_q)
    w = 2.0 * np.pi * 2.0
    q_d = robot.q_home + amp * np.sin(w * t[:, None] + phase)
    qd_d = amp * w * np.cos(w * t[:, None] + phase)
    qdd_d = -amp * w * w * np.sin(w * t[:, None] + phase)
    tau_rec = rng.normal(size=(n, robot.n_q)) * 5.0
    return build_reference(ArmKinematics(robot), t, q_d, qd_d, qdd_d, tau_rec)


def assert_same_terms(fast: ControlTerms, ref: ControlTerms) -> None:
    for name in ControlTerms._fields:
        a, b = getattr(fast, name), getattr(ref, name)
        if name == "saturated":
            assert a == b
        else:
            assert np.shape(a) == np.shape(b), name
            np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL, err_msg=name)


CONFIGS = [
    ControllerConfig(switches=sw, expected_torque=et, vft_translation=vt)
    for sw in VARIANTS.values()
    for et in ("posture", "recorded")
    for vt in ("force", "displacement")
] + [ControllerConfig(gains=Gains(K_rel_rot_nm_per_rad=50.0, D_rel_rot_nms_per_rad=2.0), K_s1=2.5)]


@pytest.mark.parametrize("which", ["robot", "robot_redundant"])
def test_the_fast_tick_equals_the_reference_tick_on_random_inputs(
    which: str, request: pytest.FixtureRequest, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    robot: Robot = request.getfixturevalue(which)
    ref = synthetic_reference(robot, rng)
    clamped = 0
    for config in CONFIGS:
        fast, slow = Controller(robot, ref, config), Controller(robot, ref, config)
        assert fast._fast is not None
        for _ in range(12):  # a sequence, so the acceleration filter's state is compared too
            t = rng.uniform(-0.01, ref.duration_s + 0.01)
            q = ref.q_d[ref.row(t)] + rng.normal(size=robot.n_q) * 0.05
            qd = rng.normal(size=robot.n_q)
            tau_m = rng.normal(size=robot.n_q) * 20.0
            expected = slow.reference_step(t, q, qd, tau_m)
            with monkeypatch.context() as m:  # the kernels computed it: no fallback to the reference
                m.setattr(fast, "_reference_terms", None)
                m.setattr(fast, "reference_step", None)
                got = fast.step(t, q, qd, tau_m)
            assert_same_terms(got, expected)
        # far off the reference: the task controller's torques reach the limits
        c = fast.step(0.0, ref.q_d[0] + 1.0, np.zeros(robot.n_q), np.zeros(robot.n_q))
        assert_same_terms(c, slow.reference_step(0.0, ref.q_d[0] + 1.0, np.zeros(robot.n_q), np.zeros(robot.n_q)))
        clamped += c.saturated
    assert clamped > 0


def test_gains_changed_in_flight_take_effect(robot: Robot, rng: np.random.Generator) -> None:
    ref = synthetic_reference(robot, rng)
    fast, slow = Controller(robot, ref), Controller(robot, ref)
    args = (0.02, ref.q_d[20] + 0.03, np.full(robot.n_q, 0.2), np.ones(robot.n_q))
    assert_same_terms(fast.step(*args), slow.reference_step(*args))
    for c in (fast, slow):
        c.set_config(replace(c.config, gains=Gains(K_q_nm_per_rad=60.0, K_rel_pos_n_per_m=900.0)))
    assert_same_terms(fast.step(*args), slow.reference_step(*args))
    fast.config = slow.config = replace(fast.config, switches=VARIANTS["rec"])  # assigned, not set
    assert_same_terms(fast.step(*args), slow.reference_step(*args))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the reference's own warnings on nan
def test_ticks_the_kernels_leave_to_the_reference_behave_as_the_reference(robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    ref = synthetic_reference(robot, rng)
    fast, slow = Controller(robot, ref), Controller(robot, ref)
    n = robot.n_q
    # a non-finite measurement, or lists: the same outcome as the reference, value or error
    cases = [(0.0, list(ref.q_d[0]), list(np.zeros(n)), list(np.zeros(n)))]
    for bad in (np.full(n, np.nan), np.full(n, np.inf)):
        cases += [(0.01, ref.q_d[10], bad, np.zeros(n)), (0.01, ref.q_d[10], np.zeros(n), bad)]
    for args in cases:
        try:
            expected: ControlTerms | type[BaseException] = slow.reference_step(*args)
        except Exception as exc:  # whatever the reference raises, the fast path must raise too
            expected = type(exc)
        if isinstance(expected, type):
            with pytest.raises(expected):
                fast.step(*args)
        else:
            assert_same_terms(fast.step(*args), expected)
        fast.reset()
        slow.reset()
    # a time the reference table refuses, and a wrongly shaped measurement
    with pytest.raises(ValueError):
        fast.step(float("nan"), ref.q_d[0], np.zeros(n), np.zeros(n))
    with pytest.raises(Exception):  # noqa: B017 - pinocchio's own error for a wrong size
        fast.step(0.0, ref.q_d[0][:5], np.zeros(n), np.zeros(n))


def test_each_tick_returns_fresh_arrays(robot: Robot, rng: np.random.Generator) -> None:
    ref = synthetic_reference(robot, rng)
    c = Controller(robot, ref)
    n = robot.n_q
    first = c.step(0.0, ref.q_d[0], np.zeros(n), np.zeros(n))
    kept = first.tau_u.copy()
    c.step(0.01, ref.q_d[10] + 0.1, np.ones(n), np.ones(n))
    np.testing.assert_array_equal(first.tau_u, kept)


# -- the plant ------------------------------------------------------------------------------------


def test_the_integration_step_leaves_what_the_sensors_read(robot: Robot, rng: np.random.Generator) -> None:
    # plant_post reads the sensors after mj_implicit: the positions and cfrc_int must still be the
    # forward pass's, which is what the reference reads between the two
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    jid = robot.joint_ids
    bodies = m.jnt_bodyid[jid]
    roots = m.body_rootid[bodies]
    for _ in range(50):
        d.ctrl[:] = d.qfrc_bias[robot.dof_ids] + 10.0 * rng.standard_normal(robot.n_q)
        d.xfrc_applied[robot.flange_body_id["left"], :3] = rng.normal(size=3) * 10.0
        mujoco.mj_forward(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        before = link_side_joint_torques(d.xaxis[jid], d.xanchor[jid], d.cfrc_int[bodies], d.subtree_com[roots])
        mujoco.mj_implicit(m, d)
        after = link_side_joint_torques(d.xaxis[jid], d.xanchor[jid], d.cfrc_int[bodies], d.subtree_com[roots])
        np.testing.assert_array_equal(after, before)


@pytest.mark.parametrize(
    "sensor", [SensorConfig(), SensorConfig(noise_std_nm=0.3, cutoff_hz=30.0, seed=4)], ids=["ideal", "noisy"]
)
def test_the_fast_plant_step_equals_the_reference_step(robot: Robot, rng, sensor: SensorConfig) -> None:  # type: ignore[no-untyped-def]
    fast, slow = Plant(robot, sensor), Plant(robot, sensor)
    assert fast._fast is not None
    slow._fast = None
    for p in (fast, slow):
        p.reset(robot.q_home + 0.05)
    hold = fast.data.qfrc_bias[robot.dof_ids].copy()
    for k in range(300):
        if k == 50:
            for p in (fast, slow):
                p.set_push("left", np.array([5.0, -8.0, 12.0]))
        if k == 120:
            for p in (fast, slow):
                p.set_push("right", np.array([-3.0, 4.0, 1.0]), np.array([0.02, -0.05, 0.1]))
        if k == 200:
            for p in (fast, slow):
                p.set_push("left", np.zeros(3))
        tau = hold + 5.0 * rng.standard_normal(robot.n_q)
        a, b = fast.step(tau), slow.step(tau)
        assert a.t_s == b.t_s
        for name in ("q", "qd", "tau_measured"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0.0, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(fast.data.xfrc_applied, slow.data.xfrc_applied, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(fast.measure().tau_measured, slow.measure().tau_measured, atol=1e-9)
    with pytest.raises(DivergenceError, match="non-finite torque"):
        fast.step(np.full(robot.n_q, np.nan))


def test_a_diverging_step_is_caught_by_the_fast_plant(robot: Robot) -> None:
    plant = Plant(robot)
    plant.data.qvel[0] = np.inf
    with pytest.raises(DivergenceError, match="diverged"):
        plant.step(np.zeros(robot.n_q))


def test_pushes_are_still_validated(robot: Robot) -> None:
    from app.errors import InputError
    from app.sim import MAX_PUSH_N

    plant = Plant(robot)
    plant.set_push("left", np.array([MAX_PUSH_N, 0.0, 0.0]))  # at the limit: allowed
    with pytest.raises(InputError, match="limit"):
        plant.set_push("left", np.array([MAX_PUSH_N * (1 + 1e-12), 0.0, 0.0]))
    with pytest.raises(InputError, match="finite"):
        plant.set_push("left", [0.0, np.inf, 0.0])  # type: ignore[arg-type]
    with pytest.raises(InputError, match="finite"):
        plant.set_push("left", np.zeros(4))
    with pytest.raises(InputError, match="point"):
        plant.set_push("left", np.ones(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(plant.push_force_n("left"), [MAX_PUSH_N, 0.0, 0.0])  # refused calls left it


# -- the offline loop -----------------------------------------------------------------------------


def reference_episode(
    robot: Robot, reference: Reference, config: ControllerConfig, variant: str, push: PushProfile, duration_s: float
) -> Episode:
    """run_episode as it was written before the fast path: the reference laws, tick by tick."""
    controller = Controller(robot, reference, config.with_variant(variant))
    plant = Plant(robot)
    plant._fast = None
    meas = plant.reset(reference.q_d[0])
    n = round(duration_s / plant.dt_s)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "e", "push", "w", "tcp", "terms", "q", "q_d")}
    saturated = 0
    for _ in range(n):
        c = controller.reference_step(meas.t_s, meas.q, meas.qd, meas.tau_measured)
        f = push.unit() * push.magnitude_n(meas.t_s)
        plant.set_push(push.arm, f)
        forces = np.zeros((2, 3))
        forces[ARMS.index(push.arm)] = f
        tcp = plant.tcp_positions_m()
        for key, value in (
            ("t", meas.t_s),
            ("e", c.e_task),
            ("push", forces),
            ("w", c.wrench_est),
            ("tcp", [tcp["left"], tcp["right"]]),
            ("terms", [c.tau_rec, c.tau_biman, c.tau_vft, c.tau_ff, c.tau_u]),
            ("q", meas.q),
            ("q_d", c.q_d),
        ):
            rows[key].append(np.array(value, dtype=float))
        saturated += c.saturated
        meas = plant.step(c.tau_u)
    r = {k: np.array(v) for k, v in rows.items()}
    return Episode(
        variant, r["t"], r["e"], r["push"], r["w"], r["tcp"], r["terms"], r["q"], r["q_d"], False, saturated, 0.0
    )


@pytest.mark.parametrize("variant", ["none", "entire"])
def test_run_episode_records_what_the_reference_loop_records(robot: Robot, rng, variant: str) -> None:  # type: ignore[no-untyped-def]
    ref = synthetic_reference(robot, rng, n=700)
    push = PushProfile("right", (0.3, -1.0, 0.5), 25.0, 0.1, 0.4)
    fast = run_episode(robot, ref, ControllerConfig(), variant, push, duration_s=0.6)
    slow = reference_episode(robot, ref, ControllerConfig(), variant, push, 0.6)
    assert not fast.diverged
    assert fast.saturated_ticks == slow.saturated_ticks
    for name in ("t_s", "e_task", "push_n", "wrench_est", "tcp_m", "tau_terms", "q", "q_d"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8, err_msg=name)


# -- compilation ----------------------------------------------------------------------------------


def test_importing_the_controller_compiles_nothing_and_a_warm_cache_is_reused(robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    # this process has run every kernel, so numba's cache is warm: a fresh process must load, not compile
    ref = synthetic_reference(robot, rng)
    plant = Plant(robot)
    meas = plant.reset(ref.q_d[0])
    plant.step(Controller(robot, ref).step(meas.t_s, meas.q, meas.qd, meas.tau_measured).tau_u)
    script = """
import sys
import numpy as np
import app.controller, app.sim
assert "numba" not in sys.modules, "numba imported with app.controller"
from app.robot import Robot
from app.controller import Controller, build_reference
from app.kinematics import ArmKinematics
from app.sim import Plant
from app import fastpath
robot = Robot()
n = 5
t = np.arange(n) * 0.001
q = np.tile(robot.q_home, (n, 1))
z = np.zeros_like(q)
ref = build_reference(ArmKinematics(robot), t, q, z, z, z)
plant = Plant(robot)
meas = plant.reset(ref.q_d[0])
plant.step(Controller(robot, ref).step(meas.t_s, meas.q, meas.qd, meas.tau_measured).tau_u)
kernels = (fastpath.controller_tick, fastpath.rigid_body, fastpath.plant_pre, fastpath.plant_post)
misses = {f.__name__: sum(f.stats.cache_misses.values()) for f in kernels}
hits = sum(sum(f.stats.cache_hits.values()) for f in kernels[:1] + kernels[2:])
print(misses, hits)
assert not any(misses.values()) and hits >= 3, (misses, hits)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("which", ["robot", "robot_redundant"])
def test_build_reference_matches_its_row_by_row_reference(which: str, request: pytest.FixtureRequest, rng) -> None:  # type: ignore[no-untyped-def]
    from app.controller import _build_reference_rows

    robot: Robot = request.getfixturevalue(which)
    fast = synthetic_reference(robot, rng, n=200)
    kin = ArmKinematics(robot)
    slow = _build_reference_rows(kin, fast.dt_s, fast.t_s, fast.q_d, fast.qd_d, fast.qdd_d, fast.tau_rec)
    for name in Reference._fields:
        np.testing.assert_allclose(getattr(fast, name), getattr(slow, name), rtol=TOL, atol=TOL, err_msg=name)
    # a load too light to have a lever, and a singular posture's damped solve, take the same branches
    tau = np.zeros_like(fast.tau_rec)
    q_d = fast.q_d.copy()
    q_d[:, robot.arm_slice("left")] = 0.0  # the arm stretched out: its Jacobian is singular
    a = build_reference(kin, fast.t_s, q_d, fast.qd_d, fast.qdd_d, tau)
    b = _build_reference_rows(kin, fast.dt_s, fast.t_s, q_d, fast.qd_d, fast.qdd_d, tau)
    for name in Reference._fields:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=TOL, atol=TOL, err_msg=name)
