"""The plant: MuJoCo stepping at 1 kHz, pushes, MuJoCo's own joint torque sensors, divergence detection.

This module is the only owner of ``MjData``. The controller never sees it: it gets a ``Measurement``
(what the LWR-4's own controller sees: q, qd, link-side joint torques, time) and returns torques.

Torque sensing: the model declares one ``<torque>`` sensor per joint (models/lwr4/lwr4.xml), at a site
on the joint's anchor in the child body whose z axis is the joint axis. The sensor reads the torque the
parent exerts on the child's subtree there, in the site frame, so its z component is the torque the
joint transmits to its link: it excludes the motor side (rotor inertia, viscous friction), as a
link-side sensor does. ``mj_step`` computes sensors before it integrates, so the reading after a step
describes the state the step started from: one tick old, as a sampled sensor would be.
"""

from __future__ import annotations

import copy
import ctypes
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np
from numba import njit

from app.errors import DivergenceError, InputError
from app.kinematics import absolute_position, absolute_rotation
from app.linalg import copy_into, cross3
from app.robot import ARMS, MAX_LOAD_KG, Robot, check_arm

#: Pushes above this magnitude are refused [N] (a person pushes a robot with tens of newtons).
MAX_PUSH_N = 200.0
#: The latest start of a scripted push [s] (a task lasts tens of seconds; the live demo loops it).
MAX_PUSH_START_S = 600.0
#: numpy's float64 dtype (one object: ``is`` compares with it cheaply).
FLOAT64 = np.dtype(np.float64)


class Measurement(NamedTuple):
    """What the robot's controller sees: time [s], q [rad], qd [rad/s], link-side torques [Nm]."""

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    tau_measured: np.ndarray


@dataclass(frozen=True)
class SensorConfig:
    """Torque sensor emulation, as on the real robot.

    Args:
        noise_std_nm: standard deviation of white noise added to each joint torque [Nm].
        bias_nm: a constant offset added to each joint torque [Nm].
        cutoff_hz: first-order low-pass cut-off [Hz]; 0 disables the filter.
        seed: seed of the noise generator.
    """

    noise_std_nm: float = 0.0
    bias_nm: float = 0.0
    cutoff_hz: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_std_nm) and 0.0 <= self.noise_std_nm <= 10.0):
            raise InputError(f"noise_std_nm must be in [0, 10] Nm, got {self.noise_std_nm}")
        if not (math.isfinite(self.bias_nm) and abs(self.bias_nm) <= 10.0):
            raise InputError(f"bias_nm must be in [-10, 10] Nm, got {self.bias_nm}")
        if not (math.isfinite(self.cutoff_hz) and 0.0 <= self.cutoff_hz <= 500.0):
            raise InputError(f"cutoff_hz must be in [0, 500] Hz, got {self.cutoff_hz}")

    @property
    def ideal(self) -> bool:
        return self.noise_std_nm == 0.0 and self.bias_nm == 0.0 and self.cutoff_hz == 0.0


@dataclass(frozen=True)
class PushProfile:
    """A smooth force bump F(t) = peak sin^2(pi (t - start) / duration) along a world direction.

    The defaults are the paper's experiment: 20 N on the left TCP along +y, 7 s into the task, for 4 s.

    Args:
        arm: "left" or "right".
        direction: world direction (normalised here).
        peak_n: peak force [N]; 0 means no push.
        start_s: start time [s].
        duration_s: length of the bump [s].
    """

    arm: str = "left"
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    peak_n: float = 20.0
    start_s: float = 7.0
    duration_s: float = 4.0

    def __post_init__(self) -> None:
        check_arm(self.arm)
        d = np.asarray(self.direction, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise InputError(f"push direction must be three finite numbers, not all zero; got {self.direction!r}")
        unit = d / np.linalg.norm(d)
        unit.setflags(write=False)
        object.__setattr__(self, "_unit", unit)  # not a field: unit() runs every tick of a push
        if not (math.isfinite(self.peak_n) and 0.0 <= self.peak_n <= MAX_PUSH_N):
            raise InputError(f"push peak must be in [0, {MAX_PUSH_N:.0f}] N, got {self.peak_n}")
        if not (math.isfinite(self.start_s) and 0.0 <= self.start_s <= MAX_PUSH_START_S):
            raise InputError(f"push start must be a time in [0, {MAX_PUSH_START_S:g}] s, got {self.start_s}")
        if not (math.isfinite(self.duration_s) and 0.01 <= self.duration_s <= 600.0):
            raise InputError(f"push duration must be in [0.01, 600] s, got {self.duration_s}")

    def unit(self) -> np.ndarray:
        """The direction normalised (computed once; read-only)."""
        unit: np.ndarray = self.__dict__["_unit"]
        return unit

    def magnitude_n(self, t_s: float) -> float:
        s = (t_s - self.start_s) / self.duration_s
        return 0.0 if not 0.0 < s < 1.0 else self.peak_n * math.sin(math.pi * s) ** 2  # (math: a float in, no array)


@njit(cache=True)
def push_wrench(f: np.ndarray, point: np.ndarray, com: np.ndarray, out: np.ndarray) -> None:
    """A force f [N] at a point [m] as a row of MuJoCo's xfrc_applied: out = [f; (point - com) x f], the
    moment taken about the body's centre of mass com [m] (all in the world). Compiled: it runs every
    tick of a push."""
    copy_into(out[:3], f)
    copy_into(out[3:], cross3(point - com, f))


def strided_view(array: np.ndarray, index: np.ndarray | list[int], what: str) -> np.ndarray:
    """``array[index]`` as a view, for evenly spaced indices (RuntimeError otherwise).

    The plant reads and writes MjData through such views, made once: MjData's arrays live as long as
    it does, and a view costs no attribute lookup and no indexing per tick.
    """
    index = np.asarray(index)
    steps = np.diff(index)
    if len(index) == 0 or (len(index) > 1 and not (steps[0] > 0 and (steps == steps[0]).all())):
        raise RuntimeError(f"the {what} are not evenly spaced in MjData: {index.tolist()}")
    step = int(steps[0]) if len(index) > 1 else 1
    return array[int(index[0]) : int(index[-1]) + 1 : step]


def gil_holding_mj_step() -> Callable[[int, int], None] | None:
    """MuJoCo's own C ``mj_step`` from the library its bindings loaded, called through ``ctypes.PyDLL``,
    which keeps the GIL during the call (None if the library is not found; the plant then calls
    ``mujoco.mj_step``).

    The bindings' ``mujoco.mj_step`` releases the GIL for the step. In the loop process that cost the
    1 kHz thread a switch interval (5 ms) per step whenever another thread of it had Python to run:
    each of its steps handed the GIL to the publishing thread, and waited for it back (measured: 10 us a
    step alone, 5.2 ms a step beside a thread busy in Python). The step is 10 us of C: holding the GIL for
    it costs the other threads nothing they notice. Called with the addresses of an MjModel and an MjData.

    One thing it loses: the bindings turn MuJoCo's fatal errors (mju_error: an invalid model option, an
    exhausted arena) into ``mujoco.FatalError``; through ctypes MuJoCo's own handler prints the error and
    ends the process. So only the live loop steps this way (``Plant(hold_gil=True)``, app.rig.SafetyPolicy),
    whose process has a supervisor that reports and restarts it; offline runs keep the bindings' step.
    """
    for lib in sorted(Path(mujoco.__file__).parent.glob("libmujoco.so*")):
        try:
            step = ctypes.PyDLL(str(lib)).mj_step
        except (OSError, AttributeError):
            continue
        step.argtypes, step.restype = [ctypes.c_void_p, ctypes.c_void_p], None
        return step  # type: ignore[no-any-return]
    return None


#: See gil_holding_mj_step.
MJ_STEP_HOLDING_GIL = gil_holding_mj_step()


class Plant:
    """Two LWR-4 arms in MuJoCo, stepped one control tick (1 ms) at a time with ``mj_step``."""

    def __init__(self, robot: Robot, sensor: SensorConfig | None = None, hold_gil: bool = False) -> None:
        """hold_gil: step through MJ_STEP_HOLDING_GIL (see gil_holding_mj_step; the live loop's plants)."""
        self.robot = robot
        self.model = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self._step_holding_gil = MJ_STEP_HOLDING_GIL if hold_gil else None
        self._addresses = (self.model._address, self.data._address)  # for _step_holding_gil
        self.sensor = sensor or SensorConfig()
        self.dt_s = float(self.model.opt.timestep)
        m, d = self.model, self.data
        # views into MjData (see strided_view), in the order of q
        self._q = strided_view(d.qpos, m.jnt_qposadr[robot.joint_ids], "joint positions")
        self._qd = strided_view(d.qvel, robot.dof_ids, "joint velocities")
        self._ctrl = d.ctrl
        # the z component of each joint's torque sensor (its site's z axis is the joint axis)
        sensor_z = [m.sensor_adr[m.sensor(name).id] + 2 for name in robot.joint_names]
        self._tau_sensor = strided_view(d.sensordata, sensor_z, "torque sensors")
        # per arm, the flange body's rows: applied force, position, rotation, centre of mass
        self._flange_rows = tuple(
            (d.xfrc_applied[b], d.xpos[b], d.xmat[b].reshape(3, 3), d.xipos[b])
            for b in (robot.flange_body_id[a] for a in ARMS)
        )
        self._tcp_ids = np.array([robot.tcp_site_id[a] for a in ARMS])
        #: the TCPs' positions [m] (2, 3), ARMS order: a view into MjData, which each step overwrites
        self.tcp_now_m = strided_view(d.site_xpos, self._tcp_ids, "TCP sites")
        self._xfrc_applied, self._xipos = d.xfrc_applied, d.xipos  # (MjData's attributes build a view per access)
        #: MjData's body placements, xpos (nbody, 3) [m] and xmat (nbody, 9), as views (read-only by convention)
        self.body_xpos, self.body_xmat = d.xpos, d.xmat
        self._flange_bodies = frozenset(robot.flange_body_id.values())
        self._warning_counts = d.warning.number
        self._warned = b""
        # per arm: the push force [N] (world) and its point [m] (flange frame)
        self._push = np.zeros((len(ARMS), 6))
        self._push_on = [(False, False)] * len(ARMS)
        self._pushing = False
        self._pushed = False  # whether xfrc_applied holds a push from the last step
        self._pointed: list[int] = []  # the bodies whose xfrc_applied rows hold a point force
        # forces at points of any link (drag springs): body ids, world forces [N], world points [m]
        self._point_bodies: list[int] = []
        self._point_forces = np.zeros((0, 3))
        self._point_points = np.zeros((0, 3))
        self._body_arm = {
            b: i
            for i, arm in enumerate(ARMS)
            for b in range(self.model.nbody)
            if self.model.body(b).name.startswith(f"{arm}/")
        }
        self._rng = np.random.default_rng(self.sensor.seed)
        self._ideal = self.sensor.ideal
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.sensor.cutoff_hz * self.dt_s)
        self._tau_filtered: np.ndarray | None = None
        self._tau_last = np.zeros(robot.n_q)
        self.reset()

    # -- state -------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> Measurement:
        """Put the arms at rest at q (default: home), remove pushes, and return the first measurement."""
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        if q is not None:
            self._q[:] = self.robot.check_q(q)
        self.clear_pushes()
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._warned = self._warning_counts.tobytes()
        # at rest the sensors read the static torques (gravity of links and load)
        self._tau_filtered = None
        self._tau_last = self._sensed(self.data.qfrc_bias[self.robot.dof_ids])
        return self.measure()

    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def measure(self) -> Measurement:
        """The controller's view of the current state."""
        return Measurement(self.data.time, self._q.copy(), self._qd.copy(), self._tau_last.copy())

    # -- pushes ------------------------------------------------------------------------------------
    def set_push(
        self, arm: str, force_world_n: np.ndarray | Sequence[float], point_local_m: np.ndarray | None = None
    ) -> None:
        """Apply a force [N] (world frame) to an arm at a point given in its flange frame [m] (TCP: 0).

        Non-finite forces are refused; forces above MAX_PUSH_N are refused too (the caller clamps).
        """
        i = ARMS.index(check_arm(arm))
        try:  # plain floats: this runs every tick of a push (tolist is the fast way out of a float64 array)
            if type(force_world_n) is np.ndarray and force_world_n.dtype == FLOAT64 and force_world_n.shape == (3,):
                fx, fy, fz = force_world_n.tolist()
            else:  # any three numbers (a rig's flange rows are lists of floats)
                fx, fy, fz = map(float, force_world_n)
        except (TypeError, ValueError):
            raise InputError(f"push force must be 3 finite numbers in N, got {force_world_n!r}") from None
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            raise InputError(f"push force must be 3 finite numbers in N, got {force_world_n!r}")
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if norm > MAX_PUSH_N:
            raise InputError(f"push force {norm:.1f} N exceeds the {MAX_PUSH_N:.0f} N safety limit")
        if point_local_m is None:
            row = self._push[i]  # element by element: numpy converts a tuple assigned to a row slowly
            row[0], row[1], row[2], row[3], row[4], row[5] = fx, fy, fz, 0.0, 0.0, 0.0
            point_on = False
        else:
            p = np.asarray(point_local_m, dtype=float)
            if p.shape != (3,) or not np.isfinite(p).all() or np.linalg.norm(p) > 0.5:
                raise InputError("push point must be 3 finite numbers within 0.5 m of the flange")
            self._push[i] = (fx, fy, fz, *p.tolist())
            point_on = bool(p.any())
        self._push_on[i] = (fx != 0.0 or fy != 0.0 or fz != 0.0, point_on)
        self._pushing = bool(self._point_bodies) or any([force_on for force_on, _ in self._push_on])

    def set_point_forces(
        self, body_ids: Sequence[int] | np.ndarray, forces_world_n: np.ndarray, points_world_m: np.ndarray
    ) -> None:
        """Apply forces [N, world] at points [m, world] of arm links for the next step (the last call
        holds until the next one; an empty list removes them). Each is added to its body's row of
        xfrc_applied with its moment about the body's centre of mass. The caller clamps: the forces on
        one arm, flange push included, must stay within MAX_PUSH_N in sum (InputError otherwise)."""
        f = np.array(forces_world_n, dtype=float).reshape(-1, 3)  # copies: the plant keeps them
        p = np.array(points_world_m, dtype=float).reshape(-1, 3)
        bodies = [int(b) for b in body_ids]
        if len(f) != len(bodies) or len(p) != len(bodies):
            raise InputError("point forces need one finite force and one finite point per body")
        per_arm = [0.0] * len(ARMS)
        for b, (fx, fy, fz), point in zip(bodies, f.tolist(), p.tolist(), strict=True):
            # on Python floats (this runs every tick of a drag: numpy's isfinite and all cost more for a few rows)
            if not all(map(math.isfinite, (fx, fy, fz, *point))):
                raise InputError("point forces need one finite force and one finite point per body")
            if b not in self._body_arm:
                raise InputError(f"body {b} is not a link of either arm")
            per_arm[self._body_arm[b]] += math.sqrt(fx * fx + fy * fy + fz * fz)
        for total, (fx, fy, fz) in zip(per_arm, self._push[:, :3].tolist(), strict=True):
            if total + math.sqrt(fx * fx + fy * fy + fz * fz) > MAX_PUSH_N:
                raise InputError(f"the forces on one arm exceed the {MAX_PUSH_N:.0f} N safety limit in sum")
        self._point_bodies, self._point_forces, self._point_points = bodies, f, p
        self._pushing = bool(bodies) or any([force_on for force_on, _ in self._push_on])

    def set_load(self, arm: str, kg: float) -> None:
        """Change the payload on "left", "right" or "both" arms [kg] (mass and inertia, scaled from the
        model's); the plant gets its own copy of the model for it, the robot's stays as built.

        Raises:
            InputError: a mass outside [0, MAX_LOAD_KG], or a model built without payloads (0 kg).
        """
        arms = ARMS if arm == "both" else (check_arm(arm),)
        number = isinstance(kg, int | float) and not isinstance(kg, bool)
        if not (number and math.isfinite(kg) and 0.0 <= kg <= MAX_LOAD_KG):
            raise InputError(f"a load must be a finite mass in [0, {MAX_LOAD_KG:g}] kg, got {kg!r}")
        built = self.robot.mj_model
        ids = []
        for a in arms:
            try:
                ids.append(built.body(f"{a}/payload").id)
            except KeyError:
                raise InputError("this model was built without payloads (load 0 kg): no load can be set") from None
        if self.model is built:
            self.model = copy.deepcopy(built)
            self._addresses = (self.model._address, self.data._address)
        for b in ids:
            self.model.body_mass[b] = kg
            self.model.body_inertia[b] = built.body_inertia[b] * (kg / built.body_mass[b])

    def load_kg(self) -> tuple[float, float]:
        """The payload on each arm (left, right) [kg]."""
        out = []
        for a in ARMS:
            try:
                out.append(float(self.model.body_mass[self.model.body(f"{a}/payload").id]))
            except KeyError:
                out.append(0.0)
        return out[0], out[1]

    def clear_pushes(self) -> None:
        self._point_bodies = []
        self._point_forces = np.zeros((0, 3))
        self._point_points = np.zeros((0, 3))
        self._push[:] = 0.0
        self._push_on = [(False, False)] * len(ARMS)  # per arm: a force, a point off the flange origin
        self._pushing = False
        self._pointed = []
        self.data.xfrc_applied[:] = 0.0

    def tcp_m(self) -> np.ndarray:
        """The TCPs' positions in the world after the last step [m], (2, 3) in ARMS order (a copy)."""
        return self.tcp_now_m.copy()

    def tcp_R(self) -> np.ndarray:
        """The TCPs' rotations in the world after the last step, (2, 3, 3) in ARMS order (a copy)."""
        return self.data.site_xmat[self._tcp_ids].reshape(len(ARMS), 3, 3)

    def absolute_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The absolute pose of the two TCPs after the last step (paper eq. 2): position [m] (3,), rotation (3, 3)."""
        p, R = self.tcp_m(), self.tcp_R()
        return absolute_position(p[0], p[1]), absolute_rotation(R[0], R[1])

    def push_force_n(self, arm: str) -> np.ndarray:
        """The force currently applied to an arm [N], world frame (at its flange and its other links)."""
        i = ARMS.index(check_arm(arm))
        total = self._push[i, :3].copy()
        for b, f in zip(self._point_bodies, self._point_forces, strict=True):
            if self._body_arm[b] == i:
                total += f
        return total

    def _apply_pushes(self) -> None:
        """Write the pushes into ``xfrc_applied`` (force, and its moment about the body's centre of mass),
        at the bodies' current placement: an external force on the link, which the joint sensors feel."""
        for (row, xpos, xmat, xipos), push, (force_on, point_on) in zip(
            self._flange_rows, self._push, self._push_on, strict=True
        ):
            if not force_on:
                row[:] = 0.0
                continue
            push_wrench(push[:3], xpos + xmat @ push[3:] if point_on else xpos, xipos, row)
        if self._point_bodies or self._pointed:
            self._apply_point_forces()

    def _apply_point_forces(self) -> None:
        xfrc_applied, xipos, wrench = self._xfrc_applied, self._xipos, np.zeros(6)
        for b in self._pointed:  # rows the point forces of the last step wrote (flange rows were rewritten)
            if b not in self._flange_bodies:
                xfrc_applied[b] = 0.0
        for b, f, p in zip(self._point_bodies, self._point_forces, self._point_points, strict=True):
            push_wrench(f, p, xipos[b], wrench)
            xfrc_applied[b] += wrench
        self._pointed = list(self._point_bodies)

    # -- stepping ----------------------------------------------------------------------------------
    def step(self, tau_u: np.ndarray) -> Measurement:
        """Apply the joint torques [Nm] for one tick (``mj_step``) and return the new measurement.

        Raises:
            DivergenceError: a non-finite command, a non-finite state or an instability MuJoCo reported.
        """
        d = self.data
        self._ctrl[:] = tau_u  # motors clip to their ctrlrange (the LWR-4 torque limits)
        if self._pushing or self._pushed:
            self._apply_pushes()
            self._pushed = self._pushing
        if self._step_holding_gil is None:
            mujoco.mj_step(self.model, d)
        else:
            self._step_holding_gil(self._addresses[0], self._addresses[1])
        # MuJoCo warns (and resets the state) on a non-finite or huge command, velocity, position or
        # acceleration; this plant has no contacts, so any warning at all is a fault
        warned = self._warning_counts.tobytes()  # comparing bytes is the cheapest test for any change
        if warned != self._warned:
            self._warned = warned
            raise DivergenceError(f"simulation diverged at t = {d.time:.3f} s (MuJoCo warned: {self._warning_names()})")
        tau = self._tau_sensor.copy()
        self._tau_last = tau if self._ideal else self._sensed(tau)
        # tuple.__new__: the NamedTuple's own constructor is a Python function, a call more every tick
        return tuple.__new__(Measurement, (d.time, self._q.copy(), self._qd.copy(), self._tau_last))

    def _warning_names(self) -> str:
        return ", ".join(mujoco.mjtWarning(i).name for i, n in enumerate(self._warning_counts) if n > 0)

    def _sensed(self, tau: np.ndarray) -> np.ndarray:
        """The sensor's non-idealities: bias, noise, then the low-pass filter."""
        s = self.sensor
        if s.bias_nm != 0.0:
            tau = tau + s.bias_nm
        if s.noise_std_nm > 0.0:
            tau = tau + s.noise_std_nm * self._rng.standard_normal(tau.shape)
        if s.cutoff_hz <= 0.0:
            return tau
        f = self._tau_filtered
        self._tau_filtered = tau if f is None else f + self._alpha * (tau - f)
        return self._tau_filtered
