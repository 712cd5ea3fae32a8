"""The Compliant Movement Primitive h(t) = [q_d(t), tau_f(t)] and its on-disk format.

A :class:`CMP` bundles one discrete DMP per joint (desired joint positions q_d) and a
normalised Gaussian RBF model of the task torque tau_f, both driven by the same phase
``x = exp(-alpha_x t / tau_s)`` (Denisa et al. 2016).  It is immutable; the tabulated
trajectories used by the 1 kHz controller are memoised inside the instance.

File format (``CMP.save`` / ``CMP.load``): one ``.npz`` archive (no pickles) holding

    dmp_w        float64 (n, K_q)      forcing-term weights
    dmp_y0       float64 (n,)          start positions [rad]
    dmp_g        float64 (n,)          goal positions [rad]
    dmp_scalars  float64 (4,)          tau_s [s], alpha_z, beta_z, alpha_x
    torque_w     float64 (n, K_tau)    torque RBF weights [N m]
    torque_c     float64 (K_tau,)      torque kernel centres [-]
    torque_h     float64 (K_tau,)      torque kernel widths [-]
    metadata     unicode 0-d           JSON: schema_version, n_joints, n_kernels_q,
                                       n_kernels_tau, duration_s, load_kg, model_hash,
                                       created_utc, joint_names, fit_rms, meta
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from app.cmp.dmp import (
    DEFAULT_ALPHA_X,
    DEFAULT_ALPHA_Z,
    DMPParams,
    eval_rbf,
    fit_dmp,
    fit_rbf,
    kernel_centers_widths,
    phase,
    rollout_dmp,
)
from app.errors import InputError, ModelMismatchError, StorageError

SCHEMA_VERSION = 1
"""Version of the ``.npz`` layout written by :meth:`CMP.save`; :meth:`CMP.load` accepts only this one."""

SAMPLE_DT_S = 1e-3
"""Grid step [s] of the table behind :meth:`CMP.sample` (the controller runs at 1 kHz)."""

_ARRAY_KEYS = ("dmp_w", "dmp_y0", "dmp_g", "dmp_scalars", "torque_w", "torque_c", "torque_h")


class CMPTable(NamedTuple):
    """A CMP tabulated on a uniform time grid.

    Attributes:
        t_s: grid times [s], shape (N,), from 0 in steps of dt_s (last point >= duration_s).
        q_d: desired joint positions [rad], shape (N, n).
        qd_d: desired joint velocities [rad/s], shape (N, n).
        qdd_d: desired joint accelerations [rad/s^2], shape (N, n).
        tau_f: task torque [N m], shape (N, n).
    """

    t_s: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    tau_f: np.ndarray


class _Sampler(NamedTuple):
    """Pre-computed data for :meth:`CMP.sample`: stacked values and forward differences."""

    inv_dt: float
    last: int
    duration_s: float
    values: np.ndarray  # (N, 4, n): q_d, qd_d, qdd_d, tau_f
    deltas: np.ndarray  # (N, 4, n): values[i+1] - values[i] (zero on the last row)


def _now_utc_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _readonly_copy(name: str, a: object, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a numeric array of shape {shape}") from exc
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains non-finite values (NaN or inf)")
    arr.setflags(write=False)
    return arr


def _finite_float(name: str, value: object, *, positive: bool = False, nonnegative: bool = False) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(v):
        raise InputError(f"{name} must be finite, got {value!r}")
    if positive and v <= 0.0:
        raise InputError(f"{name} must be > 0, got {v!r}")
    if nonnegative and v < 0.0:
        raise InputError(f"{name} must be >= 0, got {v!r}")
    return v


def _grid(duration_s: float, dt_s: float) -> np.ndarray:
    """Uniform grid 0, dt, 2 dt, ... whose last point is the first one >= duration_s."""
    ratio = duration_s / dt_s
    n_int = round(ratio)
    n_steps = n_int if abs(ratio - n_int) <= 1e-9 * max(1.0, ratio) else math.ceil(ratio)
    return np.arange(n_steps + 1, dtype=np.float64) * dt_s


def _rms(err: np.ndarray) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean(err**2, axis=0))]


@dataclass(frozen=True, eq=False)
class CMP:
    """A Compliant Movement Primitive for ``n`` joints (immutable).

    Attributes:
        dmp: joint-position DMP for all n joints (``w`` (n, K_q), ``y0``/``g`` (n,) [rad]).
        torque_w: task-torque RBF weights [N m], shape (n, K_tau).
        torque_c: torque kernel centres [-], shape (K_tau,).
        torque_h: torque kernel widths [-], shape (K_tau,).
        duration_s: duration of the movement [s] (the phase's tau_s when fitted).
        load_kg: task parameter, the carried load [kg].
        model_hash: hash of the robot model the CMP was recorded with.
        created_utc: creation time, ISO 8601.
        joint_names: n joint names.
        fit_rms: per-joint RMS of the reproduction, e.g. {"q_rad": [...], "tau_nm": [...]}.
        meta: extra JSON-serialisable facts (recording settings, provenance).
    """

    dmp: DMPParams
    torque_w: np.ndarray
    torque_c: np.ndarray
    torque_h: np.ndarray
    duration_s: float
    load_kg: float
    model_hash: str
    created_utc: str
    joint_names: tuple[str, ...]
    fit_rms: dict[str, list[float]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    # Memo of tabulations (dt_s -> table) and of the 1 kHz sampler; not part of the value.
    _tables: dict[float, CMPTable] = field(init=False, repr=False, compare=False, default_factory=dict)
    _sampler: _Sampler | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        names = tuple(self.joint_names)
        if not names or not all(isinstance(nm, str) and nm for nm in names):
            raise InputError(f"joint_names must be a non-empty sequence of non-empty strings, got {self.joint_names!r}")
        if len(set(names)) != len(names):
            raise InputError(f"joint_names must be unique, got {names!r}")
        n = len(names)
        if not isinstance(self.dmp, DMPParams):
            raise InputError(f"dmp must be a DMPParams, got {type(self.dmp).__name__}")
        w_q = np.asarray(self.dmp.w)
        if w_q.ndim != 2 or w_q.shape[0] != n or w_q.shape[1] < 2:
            raise InputError(f"dmp.w must have shape ({n}, K_q) with K_q >= 2 (one row per joint), got {w_q.shape}")
        k_q = w_q.shape[1]
        dmp = DMPParams(
            w=_readonly_copy("dmp.w", self.dmp.w, (n, k_q)),
            y0=_readonly_copy("dmp.y0", self.dmp.y0, (n,)),
            g=_readonly_copy("dmp.g", self.dmp.g, (n,)),
            tau_s=_finite_float("dmp.tau_s", self.dmp.tau_s, positive=True),
            alpha_z=_finite_float("dmp.alpha_z", self.dmp.alpha_z, positive=True),
            beta_z=_finite_float("dmp.beta_z", self.dmp.beta_z, positive=True),
            alpha_x=_finite_float("dmp.alpha_x", self.dmp.alpha_x, positive=True),
        )
        w_t = np.asarray(self.torque_w)
        if w_t.ndim != 2 or w_t.shape[0] != n or w_t.shape[1] < 2:
            raise InputError(f"torque_w must have shape ({n}, K_tau) with K_tau >= 2, got {w_t.shape}")
        k_t = w_t.shape[1]
        torque_w = _readonly_copy("torque_w", self.torque_w, (n, k_t))
        torque_c = _readonly_copy("torque_c", self.torque_c, (k_t,))
        torque_h = _readonly_copy("torque_h", self.torque_h, (k_t,))
        if np.any(torque_h <= 0.0):
            raise InputError("torque_h (kernel widths) must all be > 0")
        duration = _finite_float("duration_s", self.duration_s, positive=True)
        load = _finite_float("load_kg", self.load_kg, nonnegative=True)
        if not isinstance(self.model_hash, str) or not self.model_hash:
            raise InputError(f"model_hash must be a non-empty string, got {self.model_hash!r}")
        if not isinstance(self.created_utc, str):
            raise InputError(f"created_utc must be an ISO 8601 string, got {self.created_utc!r}")
        try:
            datetime.fromisoformat(self.created_utc)
        except ValueError as exc:
            raise InputError(f"created_utc must be an ISO 8601 date-time, got {self.created_utc!r}") from exc
        fit_rms: dict[str, list[float]] = {}
        for key, vals in dict(self.fit_rms).items():
            arr = np.asarray(vals, dtype=np.float64)
            if not isinstance(key, str) or arr.shape != (n,):
                raise InputError(
                    f"fit_rms[{key!r}] must be a list of {n} floats (one per joint), got shape {arr.shape}"
                )
            fit_rms[key] = [float(v) for v in arr]
        meta = dict(self.meta)
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise InputError(f"meta must be JSON-serialisable (finite numbers, strings, lists, dicts): {exc}") from exc

        set_ = object.__setattr__
        set_(self, "dmp", dmp)
        set_(self, "torque_w", torque_w)
        set_(self, "torque_c", torque_c)
        set_(self, "torque_h", torque_h)
        set_(self, "duration_s", duration)
        set_(self, "load_kg", load)
        set_(self, "joint_names", names)
        set_(self, "fit_rms", fit_rms)
        set_(self, "meta", meta)

    # ------------------------------------------------------------------ shape facts

    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return len(self.joint_names)

    @property
    def n_kernels_q(self) -> int:
        """Number of DMP kernels K_q."""
        return int(self.dmp.w.shape[1])

    @property
    def n_kernels_tau(self) -> int:
        """Number of torque kernels K_tau."""
        return int(self.torque_w.shape[1])

    # ------------------------------------------------------------------ learning

    @classmethod
    def fit(
        cls,
        t_s: np.ndarray,
        q: np.ndarray,
        tau_f: np.ndarray,
        *,
        load_kg: float,
        model_hash: str,
        joint_names: tuple[str, ...] | list[str],
        n_kernels_q: int = 50,
        n_kernels_tau: int = 50,
        alpha_z: float = DEFAULT_ALPHA_Z,
        alpha_x: float = DEFAULT_ALPHA_X,
        meta: dict[str, Any] | None = None,
    ) -> CMP:
        """Learn a CMP from one recorded execution.

        The joint positions are fitted as DMPs and the torque as a normalised RBF model on
        the same phase (tau_s = the recording's duration).  ``fit_rms`` is filled with the
        per-joint RMS of the DMP rollout against ``q`` ("q_rad") and of the RBF model against
        ``tau_f`` ("tau_nm") on the recording's own time grid.

        Args:
            t_s: sample times [s], shape (N,), uniformly spaced (may start at any time).
            q: joint positions [rad], shape (N, n).
            tau_f: task torques [N m], shape (N, n).
            load_kg: carried load [kg], >= 0.
            model_hash: hash of the robot model used for the recording.
            joint_names: n joint names.
            n_kernels_q: DMP kernels K_q, >= 2.
            n_kernels_tau: torque kernels K_tau, >= 2.
            alpha_z: DMP spring gain alpha_z [-] (beta_z = alpha_z / 4).
            alpha_x: canonical-system decay alpha_x [-].
            meta: extra JSON-serialisable facts to store.

        Returns:
            The fitted CMP.
        """
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 3:
            raise InputError(f"t_s must have shape (N,) with N >= 3, got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError("t_s contains non-finite values (NaN or inf)")
        q_arr = np.asarray(q, dtype=np.float64)
        tau_arr = np.asarray(tau_f, dtype=np.float64)
        n = len(tuple(joint_names))
        if q_arr.shape != (t.shape[0], n):
            raise InputError(f"q must have shape (N, n) = ({t.shape[0]}, {n}), got {q_arr.shape}")
        if tau_arr.shape != (t.shape[0], n):
            raise InputError(f"tau_f must have shape (N, n) = ({t.shape[0]}, {n}), got {tau_arr.shape}")
        if not np.all(np.isfinite(tau_arr)):
            raise InputError("tau_f contains non-finite values (NaN or inf)")
        t_rel = t - t[0]
        dt = np.diff(t_rel)
        if np.any(dt <= 0.0) or np.max(np.abs(dt - dt[0])) > 1e-6 * dt[0]:
            raise InputError("t_s must be strictly increasing and uniformly spaced (relative deviation <= 1e-6)")
        # Re-grid exactly (arange-based) so the rollout sees a perfectly uniform grid.
        t_grid = np.arange(t.shape[0], dtype=np.float64) * ((t_rel[-1]) / (t.shape[0] - 1))

        dmp = fit_dmp(t_grid, q_arr, n_kernels_q, alpha_z=alpha_z, alpha_x=alpha_x)
        c_t, h_t = kernel_centers_widths(n_kernels_tau, dmp.alpha_x)
        x = phase(t_grid, dmp.tau_s, dmp.alpha_x)
        w_t = fit_rbf(x, tau_arr, c_t, h_t)

        q_rep, _, _ = rollout_dmp(dmp, t_grid)
        tau_rep = eval_rbf(w_t, x, c_t, h_t)
        fit_rms = {"q_rad": _rms(q_rep - q_arr), "tau_nm": _rms(tau_rep - tau_arr)}
        return cls(
            dmp=dmp,
            torque_w=w_t,
            torque_c=c_t,
            torque_h=h_t,
            duration_s=dmp.tau_s,
            load_kg=load_kg,
            model_hash=model_hash,
            created_utc=_now_utc_iso(),
            joint_names=tuple(joint_names),
            fit_rms=fit_rms,
            meta=dict(meta) if meta is not None else {},
        )

    # ------------------------------------------------------------------ execution

    def tabulate(self, dt_s: float = SAMPLE_DT_S) -> CMPTable:
        """Tabulate q_d, qd_d, qdd_d and tau_f on the grid 0, dt_s, ... covering duration_s.

        Computed once per ``dt_s`` (memoised in the instance); the returned arrays are read-only.

        Args:
            dt_s: grid step [s], > 0 and <= duration_s.

        Returns:
            A :class:`CMPTable`; the last grid point is the first multiple of dt_s >= duration_s.
        """
        dt = _finite_float("dt_s", dt_s, positive=True)
        if dt > self.duration_s:
            raise InputError(f"dt_s must be <= duration_s = {self.duration_s} [s], got {dt}")
        tables = self._tables
        cached = tables.get(dt)
        if cached is not None:
            return cached
        t = _grid(self.duration_s, dt)
        q_d, qd_d, qdd_d = rollout_dmp(self.dmp, t)
        x = phase(t, self.dmp.tau_s, self.dmp.alpha_x)
        tau = eval_rbf(self.torque_w, x, self.torque_c, self.torque_h)
        arrays = [np.ascontiguousarray(a) for a in (t, q_d, qd_d, qdd_d, tau)]
        for a in arrays:
            a.setflags(write=False)
        table = CMPTable(*arrays)
        tables[dt] = table
        return table

    def _get_sampler(self) -> _Sampler:
        sampler = self._sampler
        if sampler is None:
            tab = self.tabulate(SAMPLE_DT_S)
            values = np.ascontiguousarray(np.stack([tab.q_d, tab.qd_d, tab.qdd_d, tab.tau_f], axis=1))
            deltas = np.zeros_like(values)
            deltas[:-1] = values[1:] - values[:-1]
            values.setflags(write=False)
            deltas.setflags(write=False)
            sampler = _Sampler(1.0 / SAMPLE_DT_S, values.shape[0] - 1, self.duration_s, values, deltas)
            object.__setattr__(self, "_sampler", sampler)
        return sampler

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Desired state and task torque at one time, from the 1 ms table.

        Linear interpolation between table rows; times before 0 give the start values and
        times after duration_s hold the values at duration_s (the CMP stops there).

        Args:
            t_s: time since the start of the CMP [s].

        Returns:
            (q_d [rad], qd_d [rad/s], qdd_d [rad/s^2], tau_f [N m]), each shape (n,)
            (views of one fresh (4, n) array, safe to modify).
        """
        sp = self._sampler
        if sp is None:
            sp = self._get_sampler()
        t = float(t_s)
        if not (t > 0.0):  # also catches NaN
            if t != t:
                raise InputError("t_s must be a finite time [s], got NaN")
            t = 0.0
        elif t > sp.duration_s:
            t = sp.duration_s
        pos = t * sp.inv_dt
        i = int(pos)
        if i >= sp.last:
            i = sp.last
        row = sp.values[i] + (pos - i) * sp.deltas[i]
        return row[0], row[1], row[2], row[3]

    # ------------------------------------------------------------------ generalisation support

    def weights_vector(self) -> np.ndarray:
        """Flatten the learned parameters into one vector.

        Returns:
            ``[dmp.w.ravel(), dmp.y0, dmp.g, torque_w.ravel()]``, shape
            (n*K_q + 2n + n*K_tau,), a fresh writable array.
        """
        return np.concatenate([self.dmp.w.ravel(), self.dmp.y0, self.dmp.g, self.torque_w.ravel()])

    @classmethod
    def from_weights_vector(
        cls, template: CMP, v: np.ndarray, load_kg: float, *, meta: dict[str, Any] | None = None
    ) -> CMP:
        """Inverse of :meth:`weights_vector`: a CMP shaped like ``template`` with the weights ``v``.

        Kernels, duration, DMP gains, model hash and joint names are taken from the template;
        ``fit_rms`` is empty (there is no demonstration to compare with).

        Args:
            template: a CMP with the same layout.
            v: flattened weights, shape (n*K_q + 2n + n*K_tau,).
            load_kg: the new CMP's load [kg].
            meta: extra facts for the new CMP (default: empty).

        Returns:
            A new CMP.
        """
        n, kq, kt = template.n_joints, template.n_kernels_q, template.n_kernels_tau
        size = n * kq + 2 * n + n * kt
        vec = np.asarray(v, dtype=np.float64)
        if vec.shape != (size,):
            raise InputError(f"v must have shape ({size},) = n*K_q + 2n + n*K_tau for this template, got {vec.shape}")
        if not np.all(np.isfinite(vec)):
            raise InputError("v contains non-finite values (NaN or inf)")
        i0, i1, i2 = n * kq, n * kq + n, n * kq + 2 * n
        dmp = template.dmp._replace(w=vec[:i0].reshape(n, kq), y0=vec[i0:i1], g=vec[i1:i2])
        return cls(
            dmp=dmp,
            torque_w=vec[i2:].reshape(n, kt),
            torque_c=template.torque_c,
            torque_h=template.torque_h,
            duration_s=template.duration_s,
            load_kg=load_kg,
            model_hash=template.model_hash,
            created_utc=_now_utc_iso(),
            joint_names=template.joint_names,
            fit_rms={},
            meta=dict(meta) if meta is not None else {},
        )

    # ------------------------------------------------------------------ storage

    def _metadata(self) -> dict[str, Any]:
        return {
            "schema_version": SCHEMA_VERSION,
            "n_joints": self.n_joints,
            "n_kernels_q": self.n_kernels_q,
            "n_kernels_tau": self.n_kernels_tau,
            "duration_s": self.duration_s,
            "load_kg": self.load_kg,
            "model_hash": self.model_hash,
            "created_utc": self.created_utc,
            "joint_names": list(self.joint_names),
            "fit_rms": self.fit_rms,
            "meta": self.meta,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the CMP to ``path`` (exactly that name) as one ``.npz`` archive, atomically.

        The archive is written to a temporary file in the same folder, flushed to disk and
        then renamed over ``path`` with ``os.replace``; a failure at any point removes the
        temporary file and leaves an existing ``path`` untouched.

        Args:
            path: destination file; its folder must exist.

        Raises:
            StorageError: the file cannot be written.
        """
        dest = Path(path)
        folder = dest.parent
        arrays: dict[str, Any] = {
            "dmp_w": self.dmp.w,
            "dmp_y0": self.dmp.y0,
            "dmp_g": self.dmp.g,
            "dmp_scalars": np.array(
                [self.dmp.tau_s, self.dmp.alpha_z, self.dmp.beta_z, self.dmp.alpha_x], dtype=np.float64
            ),
            "torque_w": self.torque_w,
            "torque_c": self.torque_c,
            "torque_h": self.torque_h,
            "metadata": np.array(json.dumps(self._metadata(), allow_nan=False, sort_keys=True)),
        }
        tmp_name: str | None = None
        try:
            fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=folder)
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)  # (no allow_pickle kwarg: numpy < 2.1 would store it as an array)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp_name, dest)
            tmp_name = None
        except (OSError, ValueError) as exc:
            raise StorageError(f"cannot write CMP file {dest}: {exc}") from exc
        finally:
            if tmp_name is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp_name)
        with contextlib.suppress(OSError):  # make the rename durable (best effort, POSIX only)
            dir_fd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)

    @classmethod
    def load(cls, path: str | os.PathLike[str], expected_model_hash: str | None = None) -> CMP:
        """Read and validate a CMP written by :meth:`save`.

        Every array must be present, float64, finite and of a shape consistent with the
        metadata; the schema version must be :data:`SCHEMA_VERSION`.  Arrays round-trip
        bit for bit.

        Args:
            path: the ``.npz`` file.
            expected_model_hash: if given, the hash of the robot model in use.

        Returns:
            The stored CMP.

        Raises:
            StorageError: missing, unreadable or corrupt file (the message names the path and reason).
            ModelMismatchError: the CMP was recorded for another model than ``expected_model_hash``.
        """
        src = Path(path)

        def bad(reason: str) -> StorageError:
            return StorageError(f"corrupt CMP file {src}: {reason}")

        if not src.is_file():
            raise StorageError(f"no CMP file at {src} (missing or not a regular file)")
        try:
            with np.load(src, allow_pickle=False) as npz:
                missing = [k for k in (*_ARRAY_KEYS, "metadata") if k not in npz.files]
                if missing:
                    raise bad(f"missing array(s) {', '.join(missing)}")
                data = {k: npz[k] for k in (*_ARRAY_KEYS, "metadata")}
        except StorageError:
            raise
        except (zipfile.BadZipFile, ValueError, EOFError, NotImplementedError, OSError, KeyError) as exc:
            # a failure to parse the untrusted bytes is corruption (what zipfile and np.lib.format raise)
            raise bad(f"not a readable .npz archive ({type(exc).__name__}: {exc})") from exc

        meta_arr = data["metadata"]
        if meta_arr.shape != () or meta_arr.dtype.kind != "U":
            raise bad("'metadata' must be a 0-d unicode string holding JSON")
        try:
            md = json.loads(str(meta_arr))
        except ValueError as exc:
            raise bad(f"'metadata' is not valid JSON ({exc})") from exc
        if not isinstance(md, dict):
            raise bad("'metadata' JSON must be an object")
        version = md.get("schema_version")
        if version != SCHEMA_VERSION:
            raise bad(f"schema_version is {version!r}, this program reads version {SCHEMA_VERSION}")

        def md_int(key: str) -> int:
            v = md.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise bad(f"metadata {key!r} must be a positive integer, got {v!r}")
            return v

        def md_float(key: str) -> float:
            v = md.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(f"metadata {key!r} must be a finite number, got {v!r}")
            return float(v)

        def md_str(key: str) -> str:
            v = md.get(key)
            if not isinstance(v, str) or not v:
                raise bad(f"metadata {key!r} must be a non-empty string, got {v!r}")
            return v

        n, kq, kt = md_int("n_joints"), md_int("n_kernels_q"), md_int("n_kernels_tau")
        duration, load = md_float("duration_s"), md_float("load_kg")
        model_hash, created = md_str("model_hash"), md_str("created_utc")
        names = md.get("joint_names")
        if not isinstance(names, list) or not all(isinstance(s, str) for s in names) or len(names) != n:
            raise bad(f"metadata 'joint_names' must be a list of {n} strings, got {names!r}")
        fit_rms = md.get("fit_rms")
        if not isinstance(fit_rms, dict):
            raise bad("metadata 'fit_rms' must be an object")
        for key, vals in fit_rms.items():
            if (
                not isinstance(vals, list)
                or len(vals) != n
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals)
            ):
                raise bad(f"metadata fit_rms[{key!r}] must be a list of {n} finite numbers")
        extra = md.get("meta")
        if not isinstance(extra, dict):
            raise bad("metadata 'meta' must be an object")

        expected_shapes = {
            "dmp_w": (n, kq),
            "dmp_y0": (n,),
            "dmp_g": (n,),
            "dmp_scalars": (4,),
            "torque_w": (n, kt),
            "torque_c": (kt,),
            "torque_h": (kt,),
        }
        for key, shape in expected_shapes.items():
            arr = data[key]
            if arr.dtype != np.float64:
                raise bad(f"array {key!r} has dtype {arr.dtype}, expected float64")
            if arr.shape != shape:
                raise bad(f"array {key!r} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise bad(f"array {key!r} contains non-finite values (NaN or inf)")
        tau_s, alpha_z, beta_z, alpha_x = (float(v) for v in data["dmp_scalars"])
        if min(tau_s, alpha_z, beta_z, alpha_x) <= 0.0:
            raise bad("dmp_scalars (tau_s, alpha_z, beta_z, alpha_x) must all be > 0")
        if np.any(data["torque_h"] <= 0.0):
            raise bad("torque_h (kernel widths) must all be > 0")

        if expected_model_hash is not None and model_hash != expected_model_hash:
            raise ModelMismatchError(
                f"CMP file {src} was recorded for model {model_hash}, this model is {expected_model_hash}; "
                "relearn with `python -m app learn`"
            )
        try:
            return cls(
                dmp=DMPParams(
                    w=data["dmp_w"],
                    y0=data["dmp_y0"],
                    g=data["dmp_g"],
                    tau_s=tau_s,
                    alpha_z=alpha_z,
                    beta_z=beta_z,
                    alpha_x=alpha_x,
                ),
                torque_w=data["torque_w"],
                torque_c=data["torque_c"],
                torque_h=data["torque_h"],
                duration_s=duration,
                load_kg=load,
                model_hash=model_hash,
                created_utc=created,
                joint_names=tuple(names),
                fit_rms=fit_rms,
                meta=extra,
            )
        except InputError as exc:
            raise bad(str(exc)) from exc
