"""The plant: MuJoCo stepping at 1 kHz, pushes, emulated joint torque sensors, divergence detection.

This module is the only owner of ``MjData``. The controller never sees it: it gets a ``Measurement``
(what the LWR-4's own controller sees: q, qd, link-side joint torques, time) and returns torques.

Torque sensing (the LWR-4 has a link-side torque sensor in every joint): after a step, MuJoCo's
``mj_rnePostConstraint`` gives ``cfrc_int``, the spatial force each body receives from its parent,
expressed about the centre of mass of its kinematic tree. The torque that joint j transmits to its
child body is the joint axis dotted with that torque moved to the joint anchor. It excludes what
happens on the motor side (rotor inertia, viscous friction), as a link-side sensor does. The reading
describes the state the step started from (it is read between MuJoCo's forward dynamics and its
integration), so it is one tick old, as a sampled sensor would be.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from app.errors import DivergenceError, InputError
from app.kinematics import cross3, cross_rows
from app.robot import ARMS, Robot, check_arm

_INSTABILITY_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)
#: Pushes above this magnitude are refused [N] (a person pushes a robot with tens of newtons).
MAX_PUSH_N = 200.0


class Measurement(NamedTuple):
    """What the robot's controller sees: time [s], q [rad], qd [rad/s], link-side torques [Nm]."""

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    tau_measured: np.ndarray


@dataclass(frozen=True)
class SensorConfig:
    """Torque sensor emulation.

    Args:
        noise_std_nm: standard deviation of white noise added to each joint torque [Nm].
        cutoff_hz: first-order low-pass cut-off [Hz]; 0 disables the filter.
        seed: seed of the noise generator.
    """

    noise_std_nm: float = 0.0
    cutoff_hz: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.noise_std_nm) and 0.0 <= self.noise_std_nm <= 10.0):
            raise InputError(f"noise_std_nm must be in [0, 10] Nm, got {self.noise_std_nm}")
        if not (np.isfinite(self.cutoff_hz) and 0.0 <= self.cutoff_hz <= 500.0):
            raise InputError(f"cutoff_hz must be in [0, 500] Hz, got {self.cutoff_hz}")


def link_side_joint_torques(
    axis_world: np.ndarray,
    anchor_world: np.ndarray,
    cfrc_int: np.ndarray,
    reference_point_world: np.ndarray,
) -> np.ndarray:
    """Torque each joint transmits to its child body [Nm].

    Args:
        axis_world: joint axes (n, 3), unit vectors in the world.
        anchor_world: joint anchors (n, 3) [m].
        cfrc_int: the child bodies' interaction spatial forces (n, 6): [torque; force] about
            ``reference_point_world``.
        reference_point_world: the point each cfrc_int row is expressed about (n, 3) [m].

    Returns:
        (n,) the torques along the joint axes.
    """
    torque_ref, force = cfrc_int[:, :3], cfrc_int[:, 3:]
    torque_anchor = torque_ref + cross_rows(reference_point_world - anchor_world, force)
    return np.einsum("ij,ij->i", axis_world, torque_anchor)


def push_wrench_at_com(force_world_n: np.ndarray, point_world_m: np.ndarray, com_world_m: np.ndarray) -> np.ndarray:
    """The ``xfrc_applied`` row (force, torque about the body's centre of mass) for a force at a point."""
    return np.concatenate((force_world_n, cross3(point_world_m - com_world_m, force_world_n)))


class Plant:
    """Two LWR-4 arms in MuJoCo, stepped one control tick (1 ms) at a time."""

    def __init__(self, robot: Robot, sensor: SensorConfig | None = None) -> None:
        self.robot = robot
        self.model = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self.sensor = sensor or SensorConfig()
        self.dt_s = float(self.model.opt.timestep)
        m = self.model
        self._joint_ids = robot.joint_ids
        self._child_bodies = m.jnt_bodyid[self._joint_ids]
        self._tree_roots = m.body_rootid[self._child_bodies]
        self._qpos_adr = m.jnt_qposadr[self._joint_ids]
        self._dof_adr = robot.dof_ids
        self._push_force_n = {a: np.zeros(3) for a in ARMS}
        self._push_point_local_m = {a: np.zeros(3) for a in ARMS}
        self._rng = np.random.default_rng(self.sensor.seed)
        self._tau_filtered: np.ndarray | None = None
        self._tau_last = np.zeros(robot.n_q)
        self.reset()

    # -- state -------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> Measurement:
        """Put the arms at rest at q (default: home), remove pushes, and return the first measurement."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        if q is not None:
            self.data.qpos[self._qpos_adr] = self.robot.check_q(q)
        self.clear_pushes()
        mujoco.mj_forward(self.model, self.data)
        # at rest the sensors read the static torques (gravity of links and load)
        self._tau_last = self.data.qfrc_bias[self._dof_adr].copy()
        self._tau_filtered = None
        return self.measure()

    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def measure(self) -> Measurement:
        """The controller's view of the current state."""
        return Measurement(
            self.t_s,
            self.data.qpos[self._qpos_adr].copy(),
            self.data.qvel[self._dof_adr].copy(),
            self._tau_last.copy(),
        )

    # -- pushes ------------------------------------------------------------------------------------
    def set_push(self, arm: str, force_world_n: np.ndarray, point_local_m: np.ndarray | None = None) -> None:
        """Apply a force [N] (world frame) to an arm at a point given in its flange frame [m] (TCP: 0).

        Non-finite forces are refused; forces above MAX_PUSH_N are refused too (the caller clamps).
        """
        arm = check_arm(arm)
        f = np.asarray(force_world_n, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise InputError(f"push force must be 3 finite numbers in N, got {force_world_n!r}")
        if np.linalg.norm(f) > MAX_PUSH_N:
            raise InputError(f"push force {np.linalg.norm(f):.1f} N exceeds the {MAX_PUSH_N:.0f} N safety limit")
        p = np.zeros(3) if point_local_m is None else np.asarray(point_local_m, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or np.linalg.norm(p) > 0.5:
            raise InputError("push point must be 3 finite numbers within 0.5 m of the flange")
        self._push_force_n[arm] = f.copy()
        self._push_point_local_m[arm] = p.copy()

    def clear_pushes(self) -> None:
        for a in ARMS:
            self._push_force_n[a][:] = 0.0
        self.data.xfrc_applied[:] = 0.0

    def push_force_n(self, arm: str) -> np.ndarray:
        """The force currently applied to an arm [N], world frame."""
        return self._push_force_n[check_arm(arm)].copy()

    def _apply_pushes(self) -> None:
        d = self.data
        for a in ARMS:
            body = self.robot.flange_body_id[a]
            f = self._push_force_n[a]
            if not f.any():
                d.xfrc_applied[body] = 0.0
                continue
            point = d.xpos[body] + d.xmat[body].reshape(3, 3) @ self._push_point_local_m[a]
            d.xfrc_applied[body] = push_wrench_at_com(f, point, d.xipos[body])

    # -- stepping ----------------------------------------------------------------------------------
    def step(self, tau_u: np.ndarray) -> Measurement:
        """Apply the joint torques [Nm] for one tick and return the new measurement.

        Raises:
            DivergenceError: the state became non-finite or MuJoCo reported an instability.
        """
        d = self.data
        if not np.all(np.isfinite(tau_u)):
            raise DivergenceError(f"non-finite torque command at t = {d.time:.3f} s")
        d.ctrl[:] = tau_u  # motors clip to their ctrlrange (the LWR-4 torque limits)
        self._apply_pushes()
        warnings_before = sum(d.warning[w].number for w in _INSTABILITY_WARNINGS)
        # mj_step split in two, so the sensors see one consistent state: forward dynamics, the sensor
        # read-out of that state, then the integration step (implicitfast)
        mujoco.mj_forward(self.model, d)
        mujoco.mj_rnePostConstraint(self.model, d)
        tau = link_side_joint_torques(
            d.xaxis[self._joint_ids],
            d.xanchor[self._joint_ids],
            d.cfrc_int[self._child_bodies],
            d.subtree_com[self._tree_roots],
        )
        mujoco.mj_implicit(self.model, d)
        if sum(d.warning[w].number for w in _INSTABILITY_WARNINGS) != warnings_before or not np.isfinite(d.qvel).all():
            raise DivergenceError(f"simulation diverged at t = {d.time:.3f} s")
        self._tau_last = self._filter(tau)
        return self.measure()

    def _filter(self, tau: np.ndarray) -> np.ndarray:
        s = self.sensor
        if s.noise_std_nm > 0.0:
            tau = tau + s.noise_std_nm * self._rng.standard_normal(tau.shape)
        if s.cutoff_hz <= 0.0:
            return tau
        alpha = 1.0 - np.exp(-2.0 * np.pi * s.cutoff_hz * self.dt_s)
        self._tau_filtered = (
            tau if self._tau_filtered is None else self._tau_filtered + alpha * (tau - self._tau_filtered)
        )
        return self._tau_filtered

    # -- read-outs for logs and the scene (not for the controller) -----------------------------------
    def tcp_positions_m(self) -> dict[str, np.ndarray]:
        return {a: self.data.site_xpos[self.robot.tcp_site_id[a]].copy() for a in ARMS}
