"""The bimanual task of the experiments: the absolute frame travels, the relative pose is held.

Like the paper's task, the motion is slow and nearly static: the absolute frame visits a few waypoints
(offsets from the home pose) along minimum-jerk segments, keeping its orientation, while the relative
position and orientation of the two TCPs stay as they are at home.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.errors import InputError
from app.kinematics import TaskPose, TaskTarget

#: Absolute-frame offsets from home [m] visited in order (a closed loop of a few tens of cm).
DEFAULT_WAYPOINTS_M: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (0.0, 0.12, 0.08),
    (0.06, -0.12, 0.04),
    (0.0, 0.0, 0.0),
)


@dataclass(frozen=True)
class TaskSpec:
    """The task: its duration [s] and the waypoints of the absolute position [m]."""

    duration_s: float = 20.0
    waypoints_m: tuple[tuple[float, float, float], ...] = DEFAULT_WAYPOINTS_M

    def __post_init__(self) -> None:
        if not np.isfinite(self.duration_s) or not 1.0 <= self.duration_s <= 600.0:
            raise InputError(f"duration_s must be in [1, 600] s, got {self.duration_s}")
        w = np.asarray(self.waypoints_m, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
            raise InputError("waypoints_m must be at least two finite (x, y, z) offsets")


def minimum_jerk(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 and its derivative d/ds, for s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s), 30.0 * s * s * (1.0 - s) ** 2


def absolute_offset(spec: TaskSpec, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offset of the absolute position [m] and its velocity [m/s] at times t_s (N,): (N, 3) each."""
    w = np.asarray(spec.waypoints_m, dtype=float)
    n_seg = w.shape[0] - 1
    seg_s = spec.duration_s / n_seg
    t = np.clip(np.asarray(t_s, dtype=float), 0.0, spec.duration_s)
    i = np.minimum((t // seg_s).astype(int), n_seg - 1)
    s = (t - i * seg_s) / seg_s
    h, dh = minimum_jerk(s)
    delta = w[i + 1] - w[i]
    return w[i] + h[:, None] * delta, (dh / seg_s)[:, None] * delta


def task_targets(spec: TaskSpec, home: TaskPose, t_s: np.ndarray) -> list[TaskTarget]:
    """The task targets at times t_s, built around the home task pose."""
    offset, velocity = absolute_offset(spec, t_s)
    p_reld_abs = home.R_abs.T @ home.p_rel
    zero = np.zeros(3)
    return [
        TaskTarget(
            home.p_abs + o,
            home.R_abs,
            p_reld_abs,
            home.R_rel,
            np.concatenate((v, zero)),
            zero,
            zero,
        )
        for o, v in zip(offset, velocity, strict=False)
    ]
