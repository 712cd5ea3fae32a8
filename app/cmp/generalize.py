"""Generalisation of CMPs over the task parameter (the load) by Gaussian-process regression.

As in Denisa et al. 2016, a set of CMPs learned for loads ``m_1 .. m_M`` [kg] is turned into
a model of the CMP as a function of the load: the flattened parameter vectors
(``CMP.weights_vector``: DMP weights, y0, g and torque weights) are the outputs of one
multi-output ``sklearn.gaussian_process.GaussianProcessRegressor`` whose input is the load,
standardised to zero mean and unit spread.  Kernel:
``ConstantKernel * RBF + WhiteKernel``, ``normalize_y=True`` (each output standardised).
The RBF length scale is bounded to [0.1, 10] standardised load units: longer scales add
nothing (the function is already almost polynomial over the data) but make the kernel
matrix ill-conditioned.  ``predict_std`` includes the learned white noise, so with few,
slightly non-linear training CMPs it is nearly flat over the learned range.

Extrapolation policy: the GP reverts to the training mean away from the data, so a query
outside ``[m_min, m_max]`` is unreliable.  A query within ``margin * (m_max - m_min)`` of
the range (default margin 0.1) emits a ``UserWarning``; a query further out raises
:class:`~app.errors.InputError`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from app.cmp.primitive import CMP
from app.errors import InputError

if TYPE_CHECKING:
    from sklearn.gaussian_process import GaussianProcessRegressor

DEFAULT_MARGIN = 0.1
"""Allowed extrapolation beyond the learned load range, as a fraction of the range's width [-]."""


def _check_load(load_kg: float) -> float:
    try:
        v = float(load_kg)
    except (TypeError, ValueError) as exc:
        raise InputError(f"load_kg must be a real number [kg], got {load_kg!r}") from exc
    if not math.isfinite(v):
        raise InputError(f"load_kg must be finite [kg], got {load_kg!r}")
    return v


class CMPGeneralizer:
    """Predict a CMP for a new load from CMPs learned at other loads.

    Usage: ``gen = CMPGeneralizer().fit(cmps); cmp_2kg = gen.predict(2.0)``.

    Args:
        margin: allowed extrapolation beyond the learned load range, as a fraction of its
            width [-], >= 0 (see the module docstring).
        n_restarts_optimizer: restarts of the GP hyper-parameter optimisation, >= 0.
        random_state: seed of those restarts (for reproducible fits).
    """

    def __init__(self, margin: float = DEFAULT_MARGIN, n_restarts_optimizer: int = 3, random_state: int = 0) -> None:
        m = float(margin)
        if not math.isfinite(m) or m < 0.0:
            raise InputError(f"margin must be a finite number >= 0, got {margin!r}")
        if n_restarts_optimizer < 0:
            raise InputError(f"n_restarts_optimizer must be >= 0, got {n_restarts_optimizer}")
        self.margin = m
        self.n_restarts_optimizer = int(n_restarts_optimizer)
        self.random_state = int(random_state)
        self._template: CMP | None = None
        self._gp: GaussianProcessRegressor | None = None
        self._x_mean = 0.0
        self._x_scale = 1.0
        self._loads: tuple[float, ...] = ()

    # ------------------------------------------------------------------ learning

    @staticmethod
    def _check_compatible(cmps: Sequence[CMP]) -> None:
        ref = cmps[0]
        for i, c in enumerate(cmps[1:], start=1):
            problems = []
            if c.joint_names != ref.joint_names:
                problems.append(f"joint names {c.joint_names} != {ref.joint_names}")
            if c.n_kernels_q != ref.n_kernels_q or c.n_kernels_tau != ref.n_kernels_tau:
                problems.append(
                    f"kernel counts (K_q, K_tau) = ({c.n_kernels_q}, {c.n_kernels_tau}) "
                    f"!= ({ref.n_kernels_q}, {ref.n_kernels_tau})"
                )
            if not math.isclose(c.duration_s, ref.duration_s, rel_tol=1e-9, abs_tol=1e-12):
                problems.append(f"duration {c.duration_s} s != {ref.duration_s} s")
            if c.model_hash != ref.model_hash:
                problems.append(f"model hash {c.model_hash} != {ref.model_hash}")
            gains = (c.dmp.tau_s, c.dmp.alpha_z, c.dmp.beta_z, c.dmp.alpha_x)
            ref_gains = (ref.dmp.tau_s, ref.dmp.alpha_z, ref.dmp.beta_z, ref.dmp.alpha_x)
            if not np.allclose(gains, ref_gains, rtol=1e-9, atol=0.0):
                problems.append(f"DMP (tau_s, alpha_z, beta_z, alpha_x) {gains} != {ref_gains}")
            if c.n_kernels_tau == ref.n_kernels_tau and not (
                np.allclose(c.torque_c, ref.torque_c, rtol=1e-9, atol=0.0)
                and np.allclose(c.torque_h, ref.torque_h, rtol=1e-9, atol=0.0)
            ):
                problems.append("torque kernel centres/widths differ")
            if problems:
                raise InputError(f"CMP #{i} does not match CMP #0: " + "; ".join(problems))

    def fit(self, cmps: Sequence[CMP]) -> CMPGeneralizer:
        """Learn the GP from CMPs recorded at different loads.

        Args:
            cmps: at least 2 CMPs with the same joints, kernel counts, duration, DMP gains and
                model hash, covering at least 2 distinct loads.

        Returns:
            ``self`` (fitted).
        """
        items = list(cmps)
        if len(items) < 2:
            raise InputError(f"need at least 2 CMPs to generalise, got {len(items)}")
        if not all(isinstance(c, CMP) for c in items):
            raise InputError("cmps must all be CMP instances")
        self._check_compatible(items)
        loads = np.array([c.load_kg for c in items], dtype=np.float64)
        if np.unique(loads).size < 2:
            raise InputError(f"need CMPs for at least 2 distinct loads, got loads {loads.tolist()} [kg]")

        x_mean = float(np.mean(loads))
        x_scale = float(np.std(loads))
        x = ((loads - x_mean) / x_scale)[:, None]
        y = np.stack([c.weights_vector() for c in items])

        # scikit-learn here, not at the top: a second of import, which every process that imports app.cmp would
        # pay (the control loop's, the compiler's), and only a fit needs it
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        signal = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(length_scale=1.0, length_scale_bounds=(1e-1, 1e1))
        kernel = signal + WhiteKernel(noise_level=1e-6, noise_level_bounds=(1e-10, 1e-1))
        gp = GaussianProcessRegressor(
            kernel=kernel,
            normalize_y=True,
            n_restarts_optimizer=self.n_restarts_optimizer,
            random_state=self.random_state,
        )
        with warnings.catch_warnings():
            # Hyper-parameters ending on a bound (e.g. a near-zero noise level) are expected with few CMPs.
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit(x, y)

        self._template = items[0]
        self._gp = gp
        self._x_mean = x_mean
        self._x_scale = x_scale
        self._loads = tuple(float(v) for v in np.sort(loads))
        return self

    @property
    def loads_kg(self) -> tuple[float, ...]:
        """The training loads [kg], sorted (empty before :meth:`fit`)."""
        return self._loads

    @property
    def kernel(self) -> str:
        """The GP kernel with its learned hyper-parameters, as text."""
        if self._gp is None:
            return ""
        return str(self._gp.kernel_)

    # ------------------------------------------------------------------ prediction

    def _query(self, load_kg: float) -> tuple[GaussianProcessRegressor, CMP, np.ndarray, float]:
        if self._gp is None or self._template is None:
            raise InputError("CMPGeneralizer.fit must be called before predicting")
        load = _check_load(load_kg)
        lo, hi = self._loads[0], self._loads[-1]
        allowance = self.margin * (hi - lo)
        if load < lo - allowance or load > hi + allowance:
            raise InputError(
                f"load {load} kg is outside the learned range [{lo}, {hi}] kg by more than "
                f"{self.margin:.0%} of its width; record a CMP closer to this load"
            )
        if load < lo or load > hi:
            warnings.warn(
                f"load {load} kg is outside the learned range [{lo}, {hi}] kg; the prediction is an extrapolation",
                UserWarning,
                stacklevel=3,
            )
        x = np.array([[(load - self._x_mean) / self._x_scale]])
        return self._gp, self._template, x, load

    def predict(self, load_kg: float) -> CMP:
        """The GP-mean CMP for a load.

        Args:
            load_kg: the task's load [kg], inside the learned range (see the margin policy).

        Returns:
            A CMP shaped like the training CMPs, with ``meta`` recording its provenance.
        """
        gp, template, x, load = self._query(load_kg)
        v = np.asarray(gp.predict(x), dtype=np.float64).reshape(-1)
        meta = {
            "generalized": True,
            "training_loads_kg": list(self._loads),
            "gp_kernel": str(gp.kernel_),
        }
        return CMP.from_weights_vector(template, v, load, meta=meta)

    def predict_std(self, load_kg: float) -> np.ndarray:
        """Posterior standard deviation of the flattened CMP parameters at a load.

        Args:
            load_kg: the task's load [kg].

        Returns:
            Standard deviation per entry of ``CMP.weights_vector()`` (same units),
            shape (n*K_q + 2n + n*K_tau,).
        """
        gp, template, x, _ = self._query(load_kg)
        _, std = gp.predict(x, return_std=True)
        std_arr = np.asarray(std, dtype=np.float64).reshape(-1)
        size = template.weights_vector().shape[0]
        if std_arr.shape[0] != size:  # single-output sklearn shape quirk: broadcast
            std_arr = np.broadcast_to(std_arr, (size,)).copy()
        return std_arr
