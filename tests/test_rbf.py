"""Normalised RBF torque model, its consistency with the DMP phase, and CMP.sample."""

from __future__ import annotations

import numpy as np
import pytest

from app.cmp import CMP, SAMPLE_DT_S, eval_rbf, fit_rbf, kernel_centers_widths, phase
from app.errors import InputError

DURATION_S = 10.0
ALPHA_X = 4.0


def _torque(t: np.ndarray) -> np.ndarray:
    """A smooth 3-joint torque signal [N m] of amplitude ~ 10 N m, shape (N, 3)."""
    s = np.asarray(t) / DURATION_S
    return np.stack(
        [
            8.0 + 3.0 * np.sin(2 * np.pi * s),
            -5.0 * np.cos(np.pi * s) + 2.0 * np.sin(5 * np.pi * s) * s,
            10.0 * np.exp(-((s - 0.4) ** 2) / 0.02),
        ],
        axis=-1,
    )


def _positions(t: np.ndarray) -> np.ndarray:
    s = t / DURATION_S
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    return np.stack([0.3 * mj, 0.1 + 0.2 * np.sin(np.pi * s) ** 4, -0.4 * mj], axis=1)


@pytest.fixture(scope="module")
def cmp() -> CMP:
    t = np.arange(1001) * 0.01
    return CMP.fit(
        t, _positions(t), _torque(t), load_kg=1.0, model_hash="m0", joint_names=("j1", "j2", "j3"), n_kernels_q=30
    )


def test_fit_reproduces_smooth_torque() -> None:
    t = np.linspace(0.0, DURATION_S, 2001)
    tau = _torque(t)
    c, h = kernel_centers_widths(50, ALPHA_X)
    x = phase(t, DURATION_S, ALPHA_X)
    w = fit_rbf(x, tau, c, h)
    assert w.shape == (3, 50)
    rms = np.sqrt(np.mean((eval_rbf(w, x, c, h) - tau) ** 2, axis=0))
    amplitude = np.max(np.abs(tau), axis=0)
    assert np.all(rms < 1e-3 * amplitude), rms / amplitude


def test_too_few_kernels_do_not_fit_a_fast_signal() -> None:
    """Guard that the accuracy test above is not vacuous: 5 kernels cannot follow the bump."""
    t = np.linspace(0.0, DURATION_S, 2001)
    tau = _torque(t)
    c, h = kernel_centers_widths(5, ALPHA_X)
    x = phase(t, DURATION_S, ALPHA_X)
    rms = np.sqrt(np.mean((eval_rbf(fit_rbf(x, tau, c, h), x, c, h) - tau) ** 2, axis=0))
    assert rms[2] > 1e-2 * 10.0


def test_evaluation_at_phase_of_time_equals_torque_at_that_time() -> None:
    t_fit = np.linspace(0.0, DURATION_S, 1001)
    c, h = kernel_centers_widths(50, ALPHA_X)
    w = fit_rbf(phase(t_fit, DURATION_S, ALPHA_X), _torque(t_fit), c, h)
    rng = np.random.default_rng(3)
    for t in rng.uniform(0.0, DURATION_S, size=20):  # off the fitting grid
        got = eval_rbf(w, phase(t, DURATION_S, ALPHA_X), c, h)
        assert got.shape == (3,)
        np.testing.assert_allclose(got, _torque(np.array([t]))[0], atol=0.01)


def test_scalar_and_vector_evaluation_agree_and_stay_finite() -> None:
    c, h = kernel_centers_widths(20, ALPHA_X)
    w = np.random.default_rng(0).normal(size=(2, 20))
    xs = np.array([1.0, 0.5, 0.02, 0.0, 1e-300, 2.0])
    vec = eval_rbf(w, xs, c, h)
    assert vec.shape == (6, 2) and np.all(np.isfinite(vec))
    for i, x in enumerate(xs):
        np.testing.assert_allclose(eval_rbf(w, float(x), c, h), vec[i], rtol=1e-12)
    # a convex combination of the weights: never outside their range
    assert np.all(vec <= w.max(axis=1) + 1e-12) and np.all(vec >= w.min(axis=1) - 1e-12)


def test_cmp_fit_rms_is_small(cmp: CMP) -> None:
    assert set(cmp.fit_rms) == {"q_rad", "tau_nm"}
    assert np.all(np.array(cmp.fit_rms["q_rad"]) < 1e-3)
    assert np.all(np.array(cmp.fit_rms["tau_nm"]) < 0.01)


def test_cmp_table_torque_matches_recorded_torque(cmp: CMP) -> None:
    table = cmp.tabulate(0.002)
    np.testing.assert_allclose(table.tau_f, _torque(table.t_s), atol=0.05)  # 0.5 % of 10 N m
    np.testing.assert_allclose(table.q_d, _positions(table.t_s), atol=1e-3)
    assert table.t_s[0] == 0.0 and table.t_s[-1] == pytest.approx(DURATION_S)
    assert cmp.tabulate(0.002) is table  # memoised


def test_sample_matches_table(cmp: CMP) -> None:
    table = cmp.tabulate(SAMPLE_DT_S)
    for i in (0, 1, 777, 5000, table.t_s.shape[0] - 1):
        q, qd, qdd, tau = cmp.sample(float(table.t_s[i]))
        np.testing.assert_allclose(q, table.q_d[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(qd, table.qd_d[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(qdd, table.qdd_d[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(tau, table.tau_f[i], rtol=0, atol=1e-12)
    # halfway between two rows: the mean of both rows
    q, _, _, tau = cmp.sample(float(table.t_s[1234] + 0.5 * SAMPLE_DT_S))
    np.testing.assert_allclose(q, 0.5 * (table.q_d[1234] + table.q_d[1235]), atol=1e-12)
    np.testing.assert_allclose(tau, 0.5 * (table.tau_f[1234] + table.tau_f[1235]), atol=1e-12)


def test_sample_clamps_and_returns_fresh_arrays(cmp: CMP) -> None:
    table = cmp.tabulate(SAMPLE_DT_S)
    end = cmp.sample(cmp.duration_s)
    for late in (cmp.duration_s + 0.1, 1e6):
        for a, b in zip(cmp.sample(late), end, strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(end[0], table.q_d[-1], atol=1e-12)
    start = cmp.sample(-1.0)
    np.testing.assert_array_equal(start[0], table.q_d[0])
    start[0][:] = 99.0  # caller may scribble on the result
    np.testing.assert_array_equal(cmp.sample(0.0)[0], table.q_d[0])
    with pytest.raises(InputError):
        cmp.sample(float("nan"))


def test_weights_vector_round_trip(cmp: CMP) -> None:
    v = cmp.weights_vector()
    assert v.shape == (3 * 30 + 2 * 3 + 3 * 50,)
    again = CMP.from_weights_vector(cmp, v, load_kg=cmp.load_kg)
    np.testing.assert_array_equal(again.weights_vector(), v)
    np.testing.assert_array_equal(again.tabulate(0.01).tau_f, cmp.tabulate(0.01).tau_f)
    with pytest.raises(InputError, match="shape"):
        CMP.from_weights_vector(cmp, v[:-1], load_kg=1.0)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ((np.linspace(1, 0, 10), np.zeros((9, 2))), "shape"),
        ((np.linspace(1, 0, 10), np.zeros((10, 2)) + np.inf), "non-finite"),
    ],
)
def test_fit_rbf_bad_inputs(args: tuple[np.ndarray, np.ndarray], words: str) -> None:
    c, h = kernel_centers_widths(5, ALPHA_X)
    with pytest.raises(InputError, match=words):
        fit_rbf(*args, c, h)


def test_eval_rbf_bad_inputs() -> None:
    c, h = kernel_centers_widths(5, ALPHA_X)
    with pytest.raises(InputError, match="K = len"):
        eval_rbf(np.zeros((2, 4)), 0.5, c, h)
    with pytest.raises(InputError, match="widths"):
        eval_rbf(np.zeros((2, 5)), 0.5, c, -h)


def test_sample_holds_value_at_duration_between_grid_points() -> None:
    """A duration that is not a multiple of 1 ms: the last table row lies past it; sample stops at it."""
    t = np.linspace(0.0, 6.0004, 601)
    s = t / t[-1]
    q = np.stack([0.4 * (10 * s**3 - 15 * s**4 + 6 * s**5), 0.2 * np.sin(2 * np.pi * s)], axis=1)
    tau = np.stack([3.0 + np.sin(np.pi * s), 2.0 * s], axis=1)
    short = CMP.fit(t, q, tau, load_kg=0.0, model_hash="m0", joint_names=("p", "r"), n_kernels_q=15, n_kernels_tau=15)
    table = short.tabulate(SAMPLE_DT_S)
    assert table.t_s[-1] > short.duration_s > table.t_s[-2]
    frac = (short.duration_s - table.t_s[-2]) / SAMPLE_DT_S
    at_end = short.sample(short.duration_s)
    np.testing.assert_allclose(at_end[3], table.tau_f[-2] + frac * (table.tau_f[-1] - table.tau_f[-2]), atol=1e-12)
    for late in (short.duration_s + 0.0003, short.duration_s + 5.0):
        for a, b in zip(short.sample(late), at_end, strict=True):
            np.testing.assert_array_equal(a, b)
