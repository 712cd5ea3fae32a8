"""Discrete dynamic movement primitives and normalised Gaussian RBF regression.

Pure functions on numpy arrays; the only "object" is the immutable :class:`DMPParams`.

Canonical system (one phase shared by every joint and by the torque):
    tau_s * x' = -alpha_x * x,   x(0) = 1      ->   x(t) = exp(-alpha_x * t / tau_s)

Transformation system (per dimension, started at rest at y0):
    tau_s * z' = alpha_z * (beta_z * (g - y) - z) + f(x)
    tau_s * y' = z

Forcing term.  The classic form is ``f(x) = (sum_i psi_i w_i / sum_i psi_i) * x * (g - y0)``;
its amplitude scaling by ``(g - y0)`` makes the fit ill-posed when a joint returns to its
start (``g == y0``), which our task trajectories do.  We therefore use the scaling-free form

    f(x) = (sum_i psi_i(x) w_i / sum_i psi_i(x)) * x,     psi_i(x) = exp(-h_i (x - c_i)^2)

which still vanishes as x -> 0 (so the system converges to g), at the price of not
re-scaling the shape when the goal is moved (we never move the goal: generalisation over
the task parameter is done by a Gaussian process on the weights, see ``app.cmp.generalize``).

Task torque (no DMP dynamics, same phase x):
    tau_f(x) = sum_i psi_i(x) w_i / sum_i psi_i(x)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from app.errors import InputError

DEFAULT_ALPHA_Z = 48.0
"""Default spring gain alpha_z [-] of the transformation system (critically damped with beta_z = alpha_z/4)."""

DEFAULT_ALPHA_X = 4.0
"""Default decay alpha_x [-] of the canonical system: x(tau_s) = exp(-4) ~ 0.018."""

_FORCING_CHUNK = 65536
"""Phase samples per chunk when evaluating the forcing term on the fine substep grid."""


class DMPParams(NamedTuple):
    """Learned parameters of a D-dimensional discrete DMP (one DMP per joint, shared phase).

    Attributes:
        w: forcing-term weights, shape (D, K) [same unit as y, scaled by 1/s^2 * tau_s^2].
        y0: start positions, shape (D,) [rad].
        g: goal positions, shape (D,) [rad].
        tau_s: time scale tau_s [s] (the demonstration's duration when fitted).
        alpha_z: spring gain alpha_z [-].
        beta_z: damping ratio term beta_z [-].
        alpha_x: canonical-system decay alpha_x [-].
    """

    w: np.ndarray
    y0: np.ndarray
    g: np.ndarray
    tau_s: float
    alpha_z: float
    beta_z: float
    alpha_x: float


# ---------------------------------------------------------------------------- validation


def _check_positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a positive real number, got {value!r}") from exc
    if not math.isfinite(v) or v <= 0.0:
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _check_nonnegative(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a real number >= 0, got {value!r}") from exc
    if not math.isfinite(v) or v < 0.0:
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def _as_finite(name: str, a: object, ndim: int | tuple[int, ...]) -> np.ndarray:
    """Return ``a`` as a float64 array of the given rank(s), all finite, else InputError."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a numeric array, got {type(a).__name__}") from exc
    ranks = (ndim,) if isinstance(ndim, int) else ndim
    if arr.ndim not in ranks:
        want = " or ".join(f"{r}-D" for r in ranks)
        raise InputError(f"{name} must be {want}, got shape {arr.shape}")
    if arr.size == 0:
        raise InputError(f"{name} must not be empty, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains non-finite values (NaN or inf)")
    return arr


def _check_kernels(c: object, h: object) -> tuple[np.ndarray, np.ndarray]:
    c_arr = _as_finite("c", c, 1)
    h_arr = _as_finite("h", h, 1)
    if c_arr.shape != h_arr.shape:
        raise InputError(f"c and h must have the same shape (K,), got {c_arr.shape} and {h_arr.shape}")
    if np.any(h_arr <= 0.0):
        raise InputError("kernel widths h must all be > 0")
    return c_arr, h_arr


def _check_time(t_s: object, *, uniform_from_zero: bool) -> np.ndarray:
    t = _as_finite("t_s", t_s, 1)
    if t.shape[0] < 2:
        raise InputError(f"t_s needs at least 2 samples, got {t.shape[0]}")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        raise InputError("t_s must be strictly increasing")
    if uniform_from_zero:
        if t[0] != 0.0:
            raise InputError(f"t_s must start at 0 [s], got t_s[0] = {t[0]!r}")
        if np.max(np.abs(dt - dt[0])) > 1e-6 * dt[0]:
            raise InputError("t_s must be uniformly spaced (relative spacing deviation <= 1e-6)")
    return t


# ---------------------------------------------------------------------------- canonical system


def phase(t_s: np.ndarray | float, tau_s: float, alpha_x: float) -> np.ndarray:
    """Phase of the canonical system, x(t) = exp(-alpha_x * t / tau_s).

    Args:
        t_s: time(s) since the start of the movement [s], scalar or any shape.
        tau_s: time scale tau_s [s], > 0.
        alpha_x: decay alpha_x [-], > 0.

    Returns:
        x [-], same shape as ``t_s`` (a 0-d array for a scalar), in (0, 1] for t >= 0.
    """
    tau = _check_positive("tau_s", tau_s)
    ax = _check_positive("alpha_x", alpha_x)
    t = np.asarray(t_s, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise InputError("t_s contains non-finite values (NaN or inf)")
    return np.exp(-ax * t / tau)


def kernel_centers_widths(n_kernels: int, alpha_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian kernel centres spread evenly in time and widths from the neighbour spacing.

    Centres ``c_i = exp(-alpha_x * i / (K-1))`` are the phase at times ``i/(K-1) * tau_s``.
    Widths ``h_i = 1 / (c_i - c_{i+1})^2`` (the last kernel reuses its neighbour's spacing),
    so that neighbouring kernels overlap at exp(-1/4) ~ 0.78 of their peak at the midpoint.

    Args:
        n_kernels: number of kernels K, >= 2.
        alpha_x: canonical-system decay alpha_x [-], > 0.

    Returns:
        (c, h): centres [-] and widths [-] (in phase units, 1/x^2), each shape (K,);
        c is decreasing from 1 to exp(-alpha_x).
    """
    if isinstance(n_kernels, bool) or not isinstance(n_kernels, (int, np.integer)):
        raise InputError(f"n_kernels must be an integer >= 2, got {n_kernels!r}")
    if n_kernels < 2:
        raise InputError(f"n_kernels must be >= 2, got {n_kernels}")
    ax = _check_positive("alpha_x", alpha_x)
    k = int(n_kernels)
    c = np.exp(-ax * np.arange(k, dtype=np.float64) / (k - 1))
    spacing = c[:-1] - c[1:]
    spacing = np.append(spacing, spacing[-1])
    h = 1.0 / spacing**2
    return c, h


def gaussian_basis(x: np.ndarray | float, c: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Un-normalised Gaussian kernels psi_i(x) = exp(-h_i (x - c_i)^2).

    Args:
        x: phase values [-], scalar or shape (N,).
        c: kernel centres [-], shape (K,).
        h: kernel widths [-], shape (K,).

    Returns:
        psi [-], shape (N, K) (N = 1 for a scalar x).
    """
    c_arr, h_arr = _check_kernels(c, h)
    x_arr = _as_finite("x", np.atleast_1d(np.asarray(x, dtype=np.float64)), 1)
    return np.exp(-h_arr[None, :] * (x_arr[:, None] - c_arr[None, :]) ** 2)


def _normalized_basis(x: np.ndarray, c: np.ndarray, h: np.ndarray) -> np.ndarray:
    """psi_i(x) / sum_j psi_j(x), computed in log space so it never becomes 0/0.

    Args:
        x: phase [-], shape (N,) (already validated).
        c, h: kernel centres and widths, shape (K,) (already validated).

    Returns:
        Normalised kernel activations [-], shape (N, K), each row summing to 1.
    """
    log_psi = -h[None, :] * (x[:, None] - c[None, :]) ** 2
    log_psi -= np.max(log_psi, axis=1, keepdims=True)
    psi = np.exp(log_psi)
    psi /= np.sum(psi, axis=1, keepdims=True)
    return psi


def _ridge_solve(phi: np.ndarray, targets: np.ndarray, ridge: float) -> np.ndarray:
    """Solve min_W |phi W - targets|^2 + ridge |W|^2 for all columns at once.

    Args:
        phi: design matrix, shape (N, K).
        targets: shape (N, D).
        ridge: Tikhonov weight >= 0 (0 -> plain least squares via lstsq).

    Returns:
        W, shape (D, K).
    """
    if ridge == 0.0:
        sol, *_ = np.linalg.lstsq(phi, targets, rcond=None)
        return np.ascontiguousarray(sol.T)
    gram = phi.T @ phi
    gram[np.diag_indices_from(gram)] += ridge
    sol = np.linalg.solve(gram, phi.T @ targets)
    return np.ascontiguousarray(sol.T)


# ---------------------------------------------------------------------------- DMP fit / rollout


def fit_dmp(
    t_s: np.ndarray,
    y: np.ndarray,
    n_kernels: int,
    alpha_z: float = DEFAULT_ALPHA_Z,
    beta_z: float | None = None,
    alpha_x: float = DEFAULT_ALPHA_X,
    ridge: float = 1e-8,
) -> DMPParams:
    """Learn a D-dimensional DMP from one demonstration.

    Velocities and accelerations of the demonstration are estimated with ``np.gradient``
    (second-order accurate, also at the edges).  The target forcing term of the
    transformation system is ``f = tau^2 ydd - alpha_z (beta_z (g - y) - tau yd)`` with
    ``tau = t_s[-1] - t_s[0]``, ``y0 = y[0]`` and ``g = y[-1]``; it is regressed on the
    scaling-free model ``f(x) = (sum psi w / sum psi) * x`` (see the module docstring) by
    ridge least squares, all dimensions at once.

    Args:
        t_s: sample times [s], shape (N,), strictly increasing (need not start at 0 or be uniform).
        y: demonstrated positions [rad], shape (N, D), N >= 2.
        n_kernels: number of kernels K, >= 2.
        alpha_z: spring gain alpha_z [-], > 0.
        beta_z: beta_z [-], > 0; default alpha_z / 4 (critical damping).
        alpha_x: canonical-system decay alpha_x [-], > 0.
        ridge: Tikhonov regularisation weight [-], >= 0.

    Returns:
        The fitted :class:`DMPParams` with ``tau_s`` equal to the demonstration's duration.
    """
    t = _check_time(t_s, uniform_from_zero=False)
    y_arr = _as_finite("y", y, 2)
    if y_arr.shape[0] != t.shape[0]:
        raise InputError(f"y must have shape (N, D) with N = len(t_s) = {t.shape[0]}, got {y_arr.shape}")
    if t.shape[0] < 3:
        raise InputError(f"fit_dmp needs at least 3 samples for the derivatives, got {t.shape[0]}")
    az = _check_positive("alpha_z", alpha_z)
    bz = az / 4.0 if beta_z is None else _check_positive("beta_z", beta_z)
    ax = _check_positive("alpha_x", alpha_x)
    lam = _check_nonnegative("ridge", ridge)
    c, h = kernel_centers_widths(n_kernels, ax)

    t_rel = t - t[0]
    tau = float(t_rel[-1])
    yd = np.gradient(y_arr, t_rel, axis=0, edge_order=2)
    ydd = np.gradient(yd, t_rel, axis=0, edge_order=2)
    y0 = y_arr[0].copy()
    g = y_arr[-1].copy()
    f_target = tau**2 * ydd - az * (bz * (g[None, :] - y_arr) - tau * yd)

    x = np.exp(-ax * t_rel / tau)
    phi = _normalized_basis(x, c, h) * x[:, None]
    w = _ridge_solve(phi, f_target, lam)
    return DMPParams(w=w, y0=y0, g=g, tau_s=tau, alpha_z=az, beta_z=bz, alpha_x=ax)


def _check_params(params: DMPParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = _as_finite("params.w", params.w, 2)
    y0 = _as_finite("params.y0", params.y0, 1)
    g = _as_finite("params.g", params.g, 1)
    d = w.shape[0]
    if y0.shape != (d,) or g.shape != (d,):
        raise InputError(
            f"params.y0 and params.g must have shape ({d},) to match w {w.shape}, got {y0.shape} and {g.shape}"
        )
    if w.shape[1] < 2:
        raise InputError(f"params.w must have K >= 2 kernels, got shape {w.shape}")
    for name in ("tau_s", "alpha_z", "beta_z", "alpha_x"):
        _check_positive(f"params.{name}", getattr(params, name))
    return w, y0, g


def rollout_dmp(params: DMPParams, t_s: np.ndarray, substeps: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate the DMP from rest at y0 and sample it on a uniform time grid.

    Integration: semi-implicit (symplectic) Euler on the transformation system with
    ``substeps`` steps per sample interval, the phase taken exactly from the canonical
    system.  One step of size ``dt`` is

        z_{k+1} = z_k + dt/tau * (alpha_z (beta_z (g - y_k) - z_k) + f(x_k))
        y_{k+1} = y_k + dt/tau * z_{k+1}

    which is executed as the equivalent second-order linear recurrence in y
    (``scipy.signal.lfilter``), so the cost is one vectorised pass instead of a Python loop.
    A ``params.tau_s`` other than the fitted duration slows down (larger) or speeds up
    (smaller) the motion; after ``t = tau_s`` the system converges to g.

    Args:
        params: DMP parameters (D dimensions, K kernels).
        t_s: sample times [s], shape (N,), uniformly spaced, starting at 0, N >= 2.
        substeps: Euler steps per sample interval, >= 1.

    Returns:
        (y [rad], yd [rad/s], ydd [rad/s^2]), each shape (N, D); ydd is the transformation
        system's right-hand side evaluated at the sampled state.
    """
    w, y0, g = _check_params(params)
    t = _check_time(t_s, uniform_from_zero=True)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise InputError(f"substeps must be an integer >= 1, got {substeps!r}")
    tau = float(params.tau_s)
    az, bz, ax = float(params.alpha_z), float(params.beta_z), float(params.alpha_x)
    c, h = kernel_centers_widths(w.shape[1], ax)

    n = t.shape[0]
    s = int(substeps)
    dt_sample = (t[-1] - t[0]) / (n - 1)
    dt = dt_sample / s
    hh = dt / tau  # dimensionless step
    n_steps = (n - 1) * s
    d = w.shape[0]

    # Forcing term at the start of every substep k = 0 .. n_steps-1 (chunked to bound memory).
    f = np.empty((n_steps, d))
    for start in range(0, n_steps, _FORCING_CHUNK):
        stop = min(start + _FORCING_CHUNK, n_steps)
        x = np.exp(-ax * (np.arange(start, stop, dtype=np.float64) * hh))
        f[start:stop] = (_normalized_basis(x, c, h) @ w.T) * x[:, None]

    # y_{k+1} = a1 y_k + a2 y_{k-1} + hh^2 (alpha_z beta_z g + f_k),  with y_{-1} = y_0 (rest).
    a1 = 2.0 - hh * az - hh * hh * az * bz
    a2 = -(1.0 - hh * az)
    den = np.array([1.0, -a1, -a2])
    num = np.array([1.0])
    u = hh * hh * (az * bz * g[None, :] + f)
    import scipy.signal  # here, not at the top: a second of import, which processes that roll out no DMP skip

    zi = np.stack([scipy.signal.lfiltic(num, den, [y0[j], y0[j]]) for j in range(d)], axis=1)
    y_fine = np.empty((n_steps + 1, d))
    y_fine[0] = y0
    y_fine[1:], _ = scipy.signal.lfilter(num, den, u, axis=0, zi=zi)

    y_out = y_fine[::s]
    # z_k = (y_k - y_{k-1}) / hh for k >= 1, z_0 = 0 (start at rest).
    z_out = np.zeros((n, d))
    idx = np.arange(1, n) * s
    z_out[1:] = (y_fine[idx] - y_fine[idx - 1]) / hh
    x_out = np.exp(-ax * t / tau)
    f_out = (_normalized_basis(x_out, c, h) @ w.T) * x_out[:, None]
    yd_out = z_out / tau
    ydd_out = (az * (bz * (g[None, :] - y_out) - z_out) + f_out) / tau**2
    return np.ascontiguousarray(y_out), yd_out, ydd_out


# ---------------------------------------------------------------------------- torque RBF


def fit_rbf(x: np.ndarray, f: np.ndarray, c: np.ndarray, h: np.ndarray, ridge: float = 1e-6) -> np.ndarray:
    """Fit the normalised RBF model f(x) = sum_i psi_i(x) w_i / sum_i psi_i(x) by ridge least squares.

    Args:
        x: phase samples [-], shape (N,).
        f: signal to encode (e.g. joint torques [N m]), shape (N, D).
        c: kernel centres [-], shape (K,).
        h: kernel widths [-], shape (K,).
        ridge: Tikhonov weight [-], >= 0.

    Returns:
        w, shape (D, K), in the unit of ``f``.
    """
    c_arr, h_arr = _check_kernels(c, h)
    x_arr = _as_finite("x", x, 1)
    f_arr = _as_finite("f", f, 2)
    if f_arr.shape[0] != x_arr.shape[0]:
        raise InputError(f"f must have shape (N, D) with N = len(x) = {x_arr.shape[0]}, got {f_arr.shape}")
    lam = _check_nonnegative("ridge", ridge)
    phi = _normalized_basis(x_arr, c_arr, h_arr)
    return _ridge_solve(phi, f_arr, lam)


def eval_rbf(w: np.ndarray, x: np.ndarray | float, c: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Evaluate the normalised RBF model sum_i psi_i(x) w_i / sum_i psi_i(x).

    Args:
        w: weights, shape (D, K).
        x: phase [-], scalar or shape (N,).
        c: kernel centres [-], shape (K,).
        h: kernel widths [-], shape (K,).

    Returns:
        Shape (D,) for a scalar x, (N, D) for x of shape (N,), in the unit of ``w``.
    """
    c_arr, h_arr = _check_kernels(c, h)
    w_arr = _as_finite("w", w, 2)
    if w_arr.shape[1] != c_arr.shape[0]:
        raise InputError(f"w must have shape (D, K) with K = len(c) = {c_arr.shape[0]}, got {w_arr.shape}")
    x_in = np.asarray(x, dtype=np.float64)
    scalar = x_in.ndim == 0
    x_arr = _as_finite("x", np.atleast_1d(x_in), 1)
    out = _normalized_basis(x_arr, c_arr, h_arr) @ w_arr.T
    return out[0] if scalar else out
