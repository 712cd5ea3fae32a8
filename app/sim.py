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

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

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
    """Two LWR-4 arms in MuJoCo, stepped one control tick (1 ms) at a time.

    ``step`` runs its arithmetic (pushes, sensors, checks) in compiled kernels (app.fastpath) where
    numba is available; ``_step_reference`` is the same step written with numpy, the kernels' reference.
    """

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
        self._flange_bodies = tuple(robot.flange_body_id[a] for a in ARMS)
        # per arm: the push force [N] (world) and its point [m] (flange frame)
        self._push = np.zeros((len(ARMS), 6))
        self._rng = np.random.default_rng(self.sensor.seed)
        self._tau_filtered: np.ndarray | None = None
        self._tau_last = np.zeros(robot.n_q)
        self._fast = _FastPlant.create(self)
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
        i = ARMS.index(check_arm(arm))
        f = np.asarray(force_world_n, dtype=float)
        if f.shape != (3,):
            raise InputError(f"push force must be 3 finite numbers in N, got {force_world_n!r}")
        fx, fy, fz = f.tolist()
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            raise InputError(f"push force must be 3 finite numbers in N, got {force_world_n!r}")
        # clear of the limit the squared sum decides; near it, the norm as the message states it
        if fx * fx + fy * fy + fz * fz > _NEAR_MAX_PUSH_SQ and np.linalg.norm(f) > MAX_PUSH_N:
            raise InputError(f"push force {np.linalg.norm(f):.1f} N exceeds the {MAX_PUSH_N:.0f} N safety limit")
        if point_local_m is None:
            self._push[i] = (fx, fy, fz, 0.0, 0.0, 0.0)
            return
        p = np.asarray(point_local_m, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or np.linalg.norm(p) > 0.5:
            raise InputError("push point must be 3 finite numbers within 0.5 m of the flange")
        self._push[i, :3] = f
        self._push[i, 3:] = p

    def clear_pushes(self) -> None:
        self._push[:, :3] = 0.0
        self.data.xfrc_applied[:] = 0.0

    def push_force_n(self, arm: str) -> np.ndarray:
        """The force currently applied to an arm [N], world frame."""
        return self._push[ARMS.index(check_arm(arm)), :3].copy()

    def _apply_pushes(self) -> None:
        d = self.data
        for body, push in zip(self._flange_bodies, self._push, strict=True):
            f = push[:3]
            if not f.any():
                d.xfrc_applied[body] = 0.0
                continue
            point = d.xpos[body] + d.xmat[body].reshape(3, 3) @ push[3:]
            d.xfrc_applied[body] = push_wrench_at_com(f, point, d.xipos[body])

    # -- stepping ----------------------------------------------------------------------------------
    def step(self, tau_u: np.ndarray) -> Measurement:
        """Apply the joint torques [Nm] for one tick and return the new measurement.

        Raises:
            DivergenceError: the state became non-finite or MuJoCo reported an instability.
        """
        if self._fast is None:
            return self._step_reference(tau_u)
        out = np.empty(self._fast.out_size)
        self._step_into(tau_u, out)
        s_q, s_qd, s_tau = self._fast.out_slices
        return Measurement(self.data.time, out[s_q], out[s_qd], out[s_tau])

    def _step_into(self, tau_u: np.ndarray, out: np.ndarray) -> float:
        """``step`` with the measurement [q, qd, tau_measured] written into out; returns max |qd|."""
        fast = self._fast
        if fast is None or type(tau_u) is not np.ndarray or tau_u.shape != fast.ctrl_shape:
            meas = self._step_reference(tau_u)
            n = self.robot.n_q
            out[:n], out[n : 2 * n], out[2 * n :] = meas.q, meas.qd, meas.tau_measured
            return float(np.abs(meas.qd).max())
        fp, model, d = fast.fastpath, self.model, self.data
        if not fp.plant_pre(tau_u, *fast.pre_args):
            raise DivergenceError(f"non-finite torque command at t = {d.time:.3f} s")
        mujoco.mj_forward(model, d)
        mujoco.mj_rnePostConstraint(model, d)
        mujoco.mj_implicit(model, d)
        if fast.filtered:
            top = fp.plant_post(*fast.post_args, fast.tau_raw, out)
        else:
            top = fp.plant_post(*fast.post_args, self._tau_last, out)
        if top < 0.0:
            raise DivergenceError(f"simulation diverged at t = {d.time:.3f} s")
        if fast.filtered:
            s_tau = fast.out_slices[2]
            self._tau_last = self._filter(out[s_tau].copy())
            out[s_tau] = self._tau_last
        return top

    def _step_reference(self, tau_u: np.ndarray) -> Measurement:
        """``step`` written with numpy: the reference of the compiled kernels."""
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


#: Below this squared magnitude [N^2] a push is within MAX_PUSH_N whatever the rounding of its norm.
_NEAR_MAX_PUSH_SQ = (MAX_PUSH_N * (1.0 - 1e-9)) ** 2


class _FastPlant:
    """The views into MjData and the index tables the compiled step reads (see app.fastpath)."""

    @staticmethod
    def create(plant: Plant) -> _FastPlant | None:
        from app import fastpath

        return _FastPlant(plant, fastpath) if fastpath.AVAILABLE else None

    def __init__(self, plant: Plant, fastpath: Any) -> None:
        d = plant.data
        self.fastpath = fastpath
        # MjData's arrays are allocated once: these views stay valid for the plant's life
        self.ctrl, self.xfrc, self.xpos, self.xmat, self.xipos = d.ctrl, d.xfrc_applied, d.xpos, d.xmat, d.xipos
        self.xaxis, self.xanchor, self.cfrc_int, self.subtree_com = d.xaxis, d.xanchor, d.cfrc_int, d.subtree_com
        self.qpos, self.qvel = d.qpos, d.qvel
        self.warn = d.warning.number
        self.ctrl_shape = d.ctrl.shape
        self.idx = np.array(
            [plant._joint_ids, plant._child_bodies, plant._tree_roots, plant._qpos_adr, plant._dof_adr], dtype=np.int64
        )
        self.bodies = np.array([*plant._flange_bodies, *(int(w) for w in _INSTABILITY_WARNINGS)], dtype=np.int64)
        self.state = np.zeros(1)  # the warning count before the step
        s = plant.sensor
        self.filtered = s.noise_std_nm > 0.0 or s.cutoff_hz > 0.0
        n = plant.robot.n_q
        self.tau_raw = np.zeros(n)
        self.out_size = 3 * n
        self.out_slices = (slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n))
        # the kernels' arguments after the torque command (plant_pre) and before the outputs (plant_post)
        self.pre_args: tuple[np.ndarray, ...] = (
            *(self.ctrl, self.xfrc, self.xpos, self.xmat, self.xipos),
            *(plant._push, self.bodies, self.warn, self.state),
        )
        self.post_args: tuple[np.ndarray, ...] = (
            *(self.xaxis, self.xanchor, self.cfrc_int, self.subtree_com, self.qpos, self.qvel),
            *(self.idx, self.bodies, self.warn, self.state),
        )
