"""Gaussian-process generalisation of CMPs over the load."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.cmp import CMP, CMPGeneralizer
from app.errors import InputError

GRAVITY = 9.81
DURATION_S = 12.0
JOINTS = ("a1", "a2", "a4")
TRAIN_LOADS = (0.5, 1.5, 2.5, 3.5)


def _demo(load_kg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Synthetic recording whose q varies smoothly with the load and tau = load * g * lever(t)."""
    t = np.arange(1201) * 0.01
    s = t / DURATION_S
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    bump = np.sin(np.pi * s) ** 4
    q = np.stack(
        [
            0.1 + 0.6 * mj + 0.03 * load_kg * bump,
            -0.3 + 0.2 * bump * (1.0 + 0.1 * load_kg),
            0.5 - 0.4 * mj * (1.0 + 0.05 * load_kg**2 / 4.0),
        ],
        axis=1,
    )
    lever = np.stack(
        [0.4 + 0.2 * np.cos(q[:, 0]), 0.5 + 0.3 * np.sin(2 * np.pi * s), 0.2 + 0.1 * np.cos(q[:, 2])], axis=1
    )  # [m]
    return t, q, load_kg * GRAVITY * lever


def _fit(load_kg: float, **kwargs: object) -> CMP:
    t, q, tau = _demo(load_kg)
    options: dict[str, object] = {
        "model_hash": "model-1",
        "joint_names": JOINTS,
        "n_kernels_q": 30,
        "n_kernels_tau": 30,
    }
    options.update(kwargs)
    return CMP.fit(t, q, tau, load_kg=load_kg, **options)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def training() -> list[CMP]:
    return [_fit(m) for m in TRAIN_LOADS]


@pytest.fixture(scope="module")
def generalizer(training: list[CMP]) -> CMPGeneralizer:
    return CMPGeneralizer().fit(training)


def test_predicts_intermediate_load(generalizer: CMPGeneralizer) -> None:
    predicted = generalizer.predict(2.0)
    direct = _fit(2.0)
    assert predicted.load_kg == 2.0
    assert predicted.meta["generalized"] is True
    assert predicted.meta["training_loads_kg"] == list(TRAIN_LOADS)
    tab_p, tab_d = predicted.tabulate(0.01), direct.tabulate(0.01)
    peak = np.max(np.abs(tab_d.tau_f))
    tau_err = np.max(np.abs(tab_p.tau_f - tab_d.tau_f))
    assert tau_err < 0.02 * peak, (tau_err, peak)
    q_err = np.max(np.abs(tab_p.q_d - tab_d.q_d))
    assert q_err < 1e-3, q_err
    # and against the synthetic ground truth itself
    _, _, tau_true = _demo(2.0)
    assert np.max(np.abs(tab_p.tau_f - tau_true)) < 0.02 * peak


def test_prediction_is_not_just_a_neighbour(generalizer: CMPGeneralizer, training: list[CMP]) -> None:
    """The 2 kg torque differs from its 1.5 and 2.5 kg neighbours by far more than the tolerance above."""
    tab_p = generalizer.predict(2.0).tabulate(0.01)
    for neighbour in (training[1], training[2]):
        tab_n = neighbour.tabulate(0.01)
        assert np.max(np.abs(tab_p.tau_f - tab_n.tau_f)) > 0.1 * np.max(np.abs(tab_p.tau_f))


def test_reproduces_training_points(generalizer: CMPGeneralizer, training: list[CMP]) -> None:
    for cmp in training:
        v = generalizer.predict(cmp.load_kg).weights_vector()
        ref = cmp.weights_vector()
        assert np.max(np.abs(v - ref)) < 1e-3 * np.max(np.abs(ref))


def test_predict_std(generalizer: CMPGeneralizer, training: list[CMP]) -> None:
    std = generalizer.predict_std(2.0)
    assert std.shape == training[0].weights_vector().shape
    assert np.all(np.isfinite(std)) and np.all(std >= 0.0)
    # not over-confident: the error against the directly fitted 2 kg CMP is within 3 sigma
    err = np.abs(generalizer.predict(2.0).weights_vector() - _fit(2.0).weights_vector())
    assert np.all(err <= 3.0 * std + 1e-9), np.max(err / (std + 1e-12))
    # extrapolating (inside the allowed margin) is less certain than interpolating
    with pytest.warns(UserWarning):
        std_out = generalizer.predict_std(3.8)
    assert np.max(std_out) > np.max(std)


def test_out_of_range_policy(generalizer: CMPGeneralizer) -> None:
    with pytest.warns(UserWarning, match="outside the learned range"):
        generalizer.predict(3.7)  # 0.2 kg beyond, within 10 % of the 3 kg range
    with pytest.raises(InputError, match="outside the learned range"):
        generalizer.predict(5.0)
    with pytest.raises(InputError, match="outside the learned range"):
        generalizer.predict_std(-1.0)
    with pytest.raises(InputError, match="finite"):
        generalizer.predict(float("nan"))


def test_needs_two_cmps(training: list[CMP]) -> None:
    with pytest.raises(InputError, match="at least 2"):
        CMPGeneralizer().fit(training[:1])
    with pytest.raises(InputError, match="at least 2"):
        CMPGeneralizer().fit([])
    with pytest.raises(InputError, match="distinct loads"):
        CMPGeneralizer().fit([training[0], training[0]])


def test_predict_before_fit() -> None:
    with pytest.raises(InputError, match="fit"):
        CMPGeneralizer().predict(1.0)


@pytest.mark.parametrize(
    ("odd_one", "words"),
    [
        (lambda: _fit(1.0, model_hash="model-2"), "model hash"),
        (lambda: _fit(1.0, n_kernels_tau=20), "kernel counts"),
        (lambda: _fit(1.0, joint_names=("b1", "b2", "b4")), "joint names"),
        (lambda: _fit(1.0, alpha_x=3.0), "alpha_x|kernel"),
    ],
)
def test_mismatched_cmps(training: list[CMP], odd_one: object, words: str) -> None:
    with pytest.raises(InputError, match=words):
        CMPGeneralizer().fit([training[0], odd_one()])  # type: ignore[operator]


def test_mismatched_duration(training: list[CMP]) -> None:
    longer = dataclasses.replace(training[1], duration_s=training[0].duration_s + 1.0)
    with pytest.raises(InputError, match="duration"):
        CMPGeneralizer().fit([training[0], longer])
