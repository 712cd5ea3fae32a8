"""Discrete DMP: reproduction, convergence, time scaling and input validation."""

from __future__ import annotations

import numpy as np
import pytest

from app.cmp.dmp import (
    DMPParams,
    fit_dmp,
    gaussian_basis,
    kernel_centers_widths,
    phase,
    rollout_dmp,
)
from app.errors import InputError

DURATION_S = 15.0
DT_S = 0.005


def _demo(duration_s: float = DURATION_S, dt_s: float = DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Smooth 4-joint demonstration: min-jerk moves plus sine bumps; joint 1 returns to its start.

    The bump sin^4 (like min-jerk) starts and ends with zero velocity and acceleration, so the
    demonstration ends at rest and the DMP must settle on its goal.
    """
    t = np.arange(round(duration_s / dt_s) + 1) * dt_s
    s = t / duration_s
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    bump = np.sin(np.pi * s) ** 4
    y = np.stack(
        [
            0.2 + 0.8 * mj + 0.1 * bump * np.sin(2 * np.pi * s),
            -0.3 + 0.45 * bump,  # returns exactly to its start: g == y0
            -0.5 + 1.3 * mj,
            1.0 - 0.6 * mj + 0.05 * bump * np.cos(3 * np.pi * s),
        ],
        axis=1,
    )
    return t, y


def _rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(a**2, axis=0))


def test_reproduces_demonstration() -> None:
    t, y = _demo()
    params = fit_dmp(t, y, 50)
    assert params.w.shape == (4, 50)
    assert params.y0[1] == params.g[1]  # the classic (g - y0) scaling would be degenerate here
    assert params.tau_s == pytest.approx(DURATION_S)
    y_rep, yd_rep, _ = rollout_dmp(params, t)
    assert y_rep.shape == y.shape and yd_rep.shape == y.shape
    rms = _rms(y_rep - y)
    assert np.all(rms < 1e-3), rms
    yd_demo = np.gradient(y, t, axis=0, edge_order=2)
    assert np.all(_rms(yd_rep - yd_demo) < 1e-3)


def test_rollout_accelerations_match_velocity_derivative() -> None:
    t, y = _demo()
    params = fit_dmp(t, y, 40)
    _, yd, ydd = rollout_dmp(params, t)
    ydd_num = np.gradient(yd, t, axis=0, edge_order=2)
    scale = np.max(np.abs(ydd), axis=0)
    assert np.all(np.max(np.abs(ydd_num - ydd)[5:-5], axis=0) < 0.02 * scale)


def test_converges_to_goal() -> None:
    t, y = _demo()
    params = fit_dmp(t, y, 50)
    n_long = round(1.5 * DURATION_S / DT_S) + 1
    t_long = np.arange(n_long) * DT_S
    y_long, yd_long, _ = rollout_dmp(params, t_long)
    assert np.all(np.abs(y_long[-1] - params.g) < 1e-3)
    assert np.all(np.abs(yd_long[-1]) < 1e-3)
    # the goal is the demonstration's last sample
    np.testing.assert_array_equal(params.g, y[-1])


def test_time_scaling() -> None:
    t, y = _demo()
    params = fit_dmp(t, y, 50)
    y1, yd1, ydd1 = rollout_dmp(params, t)
    slow = params._replace(tau_s=2.0 * params.tau_s)
    n2 = 2 * (t.shape[0] - 1) + 1
    t2 = np.arange(n2) * DT_S  # same sample step, twice as long
    y2, yd2, ydd2 = rollout_dmp(slow, t2)
    np.testing.assert_allclose(y2[::2], y1, rtol=0.0, atol=1e-4)
    np.testing.assert_allclose(2.0 * yd2[::2], yd1, rtol=0.0, atol=1e-4)
    np.testing.assert_allclose(4.0 * ydd2[::2], ydd1, rtol=0.0, atol=1e-3)


def test_constant_demonstration_stays_constant() -> None:
    t = np.arange(401) * 0.01
    y = np.full((401, 2), 0.7)
    params = fit_dmp(t, y, 10)
    y_rep, yd_rep, _ = rollout_dmp(params, t)
    np.testing.assert_allclose(y_rep, 0.7, atol=1e-12)
    np.testing.assert_allclose(yd_rep, 0.0, atol=1e-12)


def test_phase_and_kernels() -> None:
    alpha_x = 3.0
    x = phase(np.array([0.0, 5.0, 10.0]), 10.0, alpha_x)
    np.testing.assert_allclose(x, [1.0, np.exp(-1.5), np.exp(-3.0)])
    c, h = kernel_centers_widths(11, alpha_x)
    assert c.shape == h.shape == (11,)
    times = -np.log(c) / alpha_x  # in units of tau_s
    np.testing.assert_allclose(np.diff(times), 0.1)
    assert c[0] == 1.0 and np.all(h > 0)
    psi = gaussian_basis(c, c, h)
    assert psi.shape == (11, 11)
    np.testing.assert_allclose(np.diag(psi), 1.0)
    # neighbours overlap, but not completely
    assert np.all((psi[np.arange(10), np.arange(1, 11)] > 0.1) & (psi[np.arange(10), np.arange(1, 11)] < 0.9))
    assert gaussian_basis(0.5, c, h).shape == (1, 11)


def _good_params() -> DMPParams:
    t, y = _demo(4.0, 0.01)
    return fit_dmp(t, y, 10)


@pytest.mark.parametrize(
    ("call", "words"),
    [
        (lambda: kernel_centers_widths(1, 4.0), "n_kernels"),
        (lambda: kernel_centers_widths(5, -1.0), "alpha_x"),
        (lambda: phase(1.0, 0.0, 4.0), "tau_s"),
        (lambda: phase(np.nan, 1.0, 4.0), "non-finite"),
        (lambda: fit_dmp(np.arange(10.0), np.zeros((9, 2)), 5), "shape"),
        (lambda: fit_dmp(np.arange(10.0), np.zeros(10), 5), "2-D"),
        (lambda: fit_dmp(np.arange(10.0), np.full((10, 2), np.nan), 5), "non-finite"),
        (lambda: fit_dmp(np.arange(10.0)[::-1], np.zeros((10, 2)), 5), "increasing"),
        (lambda: fit_dmp(np.arange(10.0), np.zeros((10, 2)), 1), "n_kernels"),
        (lambda: fit_dmp(np.arange(10.0), np.zeros((10, 2)), 5, alpha_z=0.0), "alpha_z"),
        (lambda: fit_dmp(np.arange(10.0), np.zeros((10, 2)), 5, ridge=-1.0), "ridge"),
        (lambda: rollout_dmp(_good_params(), np.arange(1.0, 5.0)), "start at 0"),
        (lambda: rollout_dmp(_good_params(), np.array([0.0, 0.1, 0.3])), "uniformly"),
        (lambda: rollout_dmp(_good_params(), np.arange(5.0), substeps=0), "substeps"),
        (lambda: rollout_dmp(_good_params()._replace(tau_s=-1.0), np.arange(5.0)), "tau_s"),
        (lambda: rollout_dmp(_good_params()._replace(y0=np.zeros(3)), np.arange(5.0)), "y0"),
        (lambda: gaussian_basis(0.5, np.ones(3), np.ones(2)), "same shape"),
    ],
)
def test_bad_inputs_raise_input_error(call: object, words: str) -> None:
    with pytest.raises(InputError, match=words):
        call()  # type: ignore[operator]
