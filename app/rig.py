"""The rig: one stepping core for the live demo, the offline episodes and the bench.

A :class:`Rig` holds the plant, the controller, the trajectory clock (play, hold, loop), the force
inputs (a scripted push, constant handle forces and drag springs, with their clamps), the control
decimation and one :class:`SafetyPolicy`. ``step_into(table, row)`` is one physics tick: the
controller's terms go into a row of a TermsTable (on control ticks; the rows in between hold the last
control tick's, a zero-order hold), the forces are applied, the plant steps, the policy judges the new
state and the clock advances. ``reset`` puts everything back at the start.

Where the live demo and the offline runs must differ, the policy names both cases (see SafetyPolicy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import numpy as np
from numba import njit

from app.control import Controller, ControllerConfig, Reference, TermsTable, safety_torque
from app.control.controller import compiled_for
from app.errors import DivergenceError, InputError, UnknownNameError
from app.robot import ARMS, Robot, check_arm
from app.sim import MAX_PUSH_N, Measurement, Plant, PushProfile, SensorConfig

#: One drag handle's force is clamped to this magnitude [N] before it reaches the plant.
MAX_HANDLE_FORCE_N = 60.0
#: The drag springs' stiffness [N/m]: the default and the accepted range.
HANDLE_STIFFNESS_N_PER_M = 200.0
HANDLE_STIFFNESS_RANGE_N_PER_M = (10.0, 1000.0)
#: A clamped force is scaled to this fraction of its limit, so that the rounding of the scaling (a few
#: ulp: 200 N came out as 200.00000000000003 N) never lands above the limit the plant checks again.
CLAMP_MARGIN = 1.0 - 1e-12
#: The live safety stop: the arms count as at rest below this joint speed [rad/s] ...
REST_QD_RAD_S = 0.05
#: ... held for this long [s] with no force input acting, before control resumes ...
REST_HOLD_S = 0.5
#: ... and the controller's torque is then blended in over this long [s] (from the safe stop's torque).
RESUME_RAMP_S = 2.0
#: Offline, a joint faster than this multiple of its speed limit ends the episode as diverged.
OFFLINE_DIVERGENCE_SPEED_FACTOR = 3.0


Vec3 = tuple[float, float, float]


def clamp_force(force_n: np.ndarray, limit_n: float) -> np.ndarray:
    """Scale a force down to at most limit_n [N] (with CLAMP_MARGIN); non-finite forces are refused
    with InputError."""
    f = np.asarray(force_n, dtype=float)
    if f.shape != (3,) or not np.all(np.isfinite(f)):
        raise InputError(f"force must be three finite numbers in N, got {force_n!r}")
    norm = float(np.linalg.norm(f))
    return f * (limit_n * CLAMP_MARGIN / norm) if norm > limit_n * CLAMP_MARGIN else f


class SafetyPolicy(Enum):
    """What the rig does when a joint moves too fast; the two cases differ on purpose.

    OFFLINE: a joint beyond OFFLINE_DIVERGENCE_SPEED_FACTOR (3x) its speed limit raises DivergenceError
        and the episode ends as diverged. An experiment measures whether a variant stays stable under
        a push: stopping it safely at 1x would hide the very instability the table reports.
    LIVE: a joint beyond 1x its speed limit puts the arms into the safety stop (gravity compensation,
        the learned load torque and strong damping). A demo never loses its arms; it resumes (one
        "resumed" event) only once they are at rest for REST_HOLD_S and no force input acts, and then
        blends the controller back in over RESUME_RAMP_S, so a stop never oscillates with a resume.
        A live plant also steps MuJoCo holding the GIL (app.sim.gil_holding_mj_step): its loop shares a
        process with a publishing thread, and the bindings' step handed that thread the GIL every step.
        The state is the same bit for bit; a MuJoCo fatal error ends the loop process, which its
        supervisor restarts, where offline it raises mujoco.FatalError.
    """

    OFFLINE = "offline"
    LIVE = "live"


@dataclass
class Spring:
    """A drag spring: from a point of a body to a target in the world, with its stiffness."""

    body_id: int
    arm: int
    point_body_m: np.ndarray
    target_world_m: np.ndarray
    stiffness_n_per_m: float


def check_stiffness(value: float) -> float:
    lo, hi = HANDLE_STIFFNESS_RANGE_N_PER_M
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and lo <= value <= hi)
    ):
        raise InputError(f"handle stiffness must be a finite number in [{lo:g}, {hi:g}] N/m, got {value!r}")
    return float(value)


def tcp_handle_point(robot: Robot, arm: str) -> tuple[str, tuple[float, float, float]]:
    """The body and the point in it [m] of an arm's TCP (where the scene's TCP handles pull)."""
    m = robot.mj_model
    site = robot.tcp_site_id[check_arm(arm)]
    body = int(m.site_bodyid[site])
    p = m.site_pos[site]
    return m.body(body).name, (float(p[0]), float(p[1]), float(p[2]))


class PackedSprings(NamedTuple):
    """The drag springs as arrays, one row each (spring_forces_n's inputs)."""

    body_ids: np.ndarray  # (n,) int
    points_body_m: np.ndarray  # (n, 3)
    targets_world_m: np.ndarray  # (n, 3)
    stiffness_n_per_m: np.ndarray  # (n,)
    spring_arm: np.ndarray  # (n,) int: the arm's index in ARMS


@njit(cache=True)
def spring_forces_n(
    xpos: np.ndarray,
    xmat: np.ndarray,
    body_ids: np.ndarray,
    points_body_m: np.ndarray,
    targets_world_m: np.ndarray,
    stiffness_n_per_m: np.ndarray,
    spring_arm: np.ndarray,
    flange_n: np.ndarray,
    handle_limit_n: float,
    arm_limit_n: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The drag springs' forces for one tick, clamped, at their points' current placement (compiled: it
    runs every tick of a drag).

    Spring i pulls its point (points_body_m[i] in body body_ids[i], placed by MuJoCo's xpos and xmat
    rows) towards targets_world_m[i] with stiffness_n_per_m[i]; each force is clamped to
    handle_limit_n, then all forces on one arm (flange_n[a], the flange's own force, and its springs'
    magnitudes, spring_arm[i] = a) are scaled together to arm_limit_n in sum.

    Returns:
        the springs' forces [N] (n, 3) and world points [m] (n, 3), and the flange forces scaled (2, 3).
    """
    n = body_ids.shape[0]
    forces, points = np.empty((n, 3)), np.empty((n, 3))
    total = np.empty(flange_n.shape[0])
    for a in range(flange_n.shape[0]):
        total[a] = math.sqrt(flange_n[a, 0] ** 2 + flange_n[a, 1] ** 2 + flange_n[a, 2] ** 2)
    for i in range(n):
        b, pb = body_ids[i], points_body_m[i]
        for r in range(3):
            points[i, r] = xpos[b, r] + xmat[b, 3 * r] * pb[0] + xmat[b, 3 * r + 1] * pb[1] + xmat[b, 3 * r + 2] * pb[2]
            forces[i, r] = stiffness_n_per_m[i] * (targets_world_m[i, r] - points[i, r])
        norm = math.sqrt(forces[i, 0] ** 2 + forces[i, 1] ** 2 + forces[i, 2] ** 2)
        if norm > handle_limit_n:
            for r in range(3):  # element by element: no slice assignment (see app.linalg.copy_into)
                forces[i, r] *= handle_limit_n / norm
            norm = handle_limit_n
        total[spring_arm[i]] += norm
    scale = np.ones(total.shape[0])
    for a in range(total.shape[0]):
        if total[a] > arm_limit_n:
            scale[a] = arm_limit_n / total[a]
    for i in range(n):
        for r in range(3):
            forces[i, r] *= scale[spring_arm[i]]
    flange = flange_n.copy()
    for a in range(flange.shape[0]):
        for r in range(3):
            flange[a, r] *= scale[a]
    return forces, points, flange


class ForceInputs:
    """Every force on the arms: one scripted push, constant handle forces and drag springs.

    apply() computes them for one tick (the springs from that tick's placement of their points) and
    hands them to the plant, clamped: each handle to MAX_HANDLE_FORCE_N, and all forces on one arm
    together (the sum of their magnitudes) to MAX_PUSH_N.
    """

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.scripted: tuple[PushProfile, float] | None = None  # (profile, its start in plant time)
        self.constant: dict[tuple[str, str], np.ndarray] = {}  # (client, arm) -> force [N] (clamped)
        self.springs: dict[tuple[str, str], Spring] = {}  # (client, body name) -> spring
        self.spring_forces: dict[tuple[str, str], np.ndarray] = {}  # as applied at the last tick
        self.spring_points: dict[tuple[str, str], np.ndarray] = {}
        self._on = False
        self._scripted_on = False
        self._general = False  # whether the last tick set drag forces (the general case of apply)
        self._flange_on = [False] * len(ARMS)  # per arm: whether the last general tick set a flange force
        self._points_on = False  # whether the last general tick set spring forces at link points
        # the springs _packed was packed from, held: a freed Spring's id() can be a new one's, so ids alone
        # let a spring added after another was removed reuse the removed one's pack (its body, its target)
        self._packed_from: tuple[Spring, ...] | None = None
        self._packed: PackedSprings | None = None
        m = robot.mj_model
        self._arm_of_body = {
            m.body(b).name: (b, i)
            for i, arm in enumerate(ARMS)
            for b in range(m.nbody)
            if m.body(b).name.startswith(f"{arm}/")
        }

    @property
    def on(self) -> bool:
        """Whether the plant still holds forces from the last tick (cleared once when they all end)."""
        return self._on

    @property
    def active(self) -> bool:
        return bool(self.constant or self.springs or self.scripted is not None)

    def dragged_arms(self) -> set[int]:
        return {ARMS.index(a) for (_, a) in self.constant} | {s.arm for s in self.springs.values()}

    def clear(self) -> None:
        self._scripted_on = False
        self.scripted = None
        self.constant.clear()
        self.springs.clear()
        self.spring_forces.clear()
        self.spring_points.clear()

    def set_spring(
        self,
        client: str,
        body: str,
        point_body_m: tuple[float, float, float],
        target_world_m: tuple[float, float, float],
        k: float,
    ) -> bool:
        """Place or move one client's spring on a body; True if it is new. InputError for bad values."""
        if body not in self._arm_of_body:
            raise UnknownNameError("link", body, sorted(self._arm_of_body))
        p, t = np.asarray(point_body_m, dtype=float), np.asarray(target_world_m, dtype=float)
        if p.shape != (3,) or t.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(t).all()):
            raise InputError("a handle's point and target must be three finite numbers in m each")
        if np.linalg.norm(p) > 0.5 or np.linalg.norm(t) > 5.0:
            raise InputError(
                "a handle's point must lie within 0.5 m of its body and its target within 5 m of the world"
            )
        b, arm = self._arm_of_body[body]
        new = (client, body) not in self.springs
        self.springs[(client, body)] = Spring(b, arm, p, t, check_stiffness(k))
        return new

    def apply(self, plant: Plant, t_s: float) -> None:
        """Set this tick's forces in the plant (nothing to do, the usual case, when none acts)."""
        if not self.active:
            if self._on:  # the last force was just released
                plant.clear_pushes()
                self._on = False
                self._general = False
                self._flange_on = [False] * len(ARMS)
                self._points_on = False
            return
        self._on = True
        if not (self.constant or self.springs):  # a scripted push alone (every tick of an offline push)
            if self._general:  # the last drag just ended while the push goes on: remove the drags' forces
                plant.clear_pushes()
                self._general = False
                self._flange_on = [False] * len(ARMS)
                self._points_on = False
                self._scripted_on = True  # and set the push again at once
            self._apply_scripted(plant, t_s)
            return
        self._general = True
        # the flange forces on Python floats, and spring_forces_n only where it has something to do:
        # springs to place and clamp, or flange forces beyond the limit to scale (a compare follower
        # feels the main rig's drag as constant flange forces, every tick)
        flange = [[0.0, 0.0, 0.0] for _ in ARMS]
        for (_, arm), f in self.constant.items():
            row, (fx, fy, fz) = flange[ARMS.index(arm)], f.tolist()
            row[0], row[1], row[2] = row[0] + fx, row[1] + fy, row[2] + fz
        scripted = self.scripted
        if scripted is not None:
            push, start = scripted
            m = push.magnitude_n(t_s - start)
            row, (ux, uy, uz) = flange[ARMS.index(push.arm)], push.unit().tolist()
            row[0], row[1], row[2] = row[0] + ux * m, row[1] + uy * m, row[2] + uz * m
            if t_s - start > push.start_s + push.duration_s:
                self.scripted = None
        arm_limit = MAX_PUSH_N * CLAMP_MARGIN
        points = bool(self.springs) or self._points_on  # springs now, or their forces of the last tick to remove
        if points or any(math.hypot(*row) > arm_limit for row in flange):
            k = self._packed_springs()
            forces, at, scaled = spring_forces_n(
                plant.body_xpos,
                plant.body_xmat,
                k.body_ids,
                k.points_body_m,
                k.targets_world_m,
                k.stiffness_n_per_m,
                k.spring_arm,
                np.array(flange),
                MAX_HANDLE_FORCE_N * CLAMP_MARGIN,
                arm_limit,
            )
            flange = scaled.tolist()
        for i, (arm, row) in enumerate(zip(ARMS, flange, strict=True)):
            on = row != [0.0, 0.0, 0.0]
            if on or self._flange_on[i]:  # an arm with no flange force and none left over: no call
                plant.set_push(arm, row)  # first: set_point_forces checks each arm's sum with it
                self._flange_on[i] = on
        if points:  # (spring_forces_n ran above)
            plant.set_point_forces(k.body_ids, forces, at)
            self._points_on = bool(self.springs)
            keys = list(self.springs)
            self.spring_forces = dict(zip(keys, forces, strict=True))
            self.spring_points = dict(zip(keys, at, strict=True))

    def _packed_springs(self) -> PackedSprings:
        """The springs as spring_forces_n's arrays, packed again only when a spring changed."""
        springs = tuple(self.springs.values())
        packed_from = self._packed_from
        if (
            packed_from is None
            or len(springs) != len(packed_from)
            or any(new is not old for new, old in zip(springs, packed_from, strict=True))
        ):
            self._packed = PackedSprings(
                np.array([s.body_id for s in springs], dtype=np.int64),
                np.array([s.point_body_m for s in springs], dtype=float).reshape(-1, 3),
                np.array([s.target_world_m for s in springs], dtype=float).reshape(-1, 3),
                np.array([s.stiffness_n_per_m for s in springs], dtype=float),
                np.array([s.arm for s in springs], dtype=np.int64),
            )
            self._packed_from = springs
        assert self._packed is not None
        return self._packed

    def _apply_scripted(self, plant: Plant, t_s: float) -> None:
        assert self.scripted is not None
        push, start = self.scripted
        m = push.magnitude_n(t_s - start)
        if m != 0.0 or self._scripted_on:  # outside the bump the force stays zero: no call needed
            plant.set_push(push.arm, push.unit() * m)
            self._scripted_on = m != 0.0
        if t_s - start > push.start_s + push.duration_s:
            self.scripted = None

    def scripted_magnitude_n(self, t_s: float) -> float:
        """The scripted push's magnitude at plant time t_s [N] (0 without one)."""
        if self.scripted is None:
            return 0.0
        push, start = self.scripted
        return push.magnitude_n(t_s - start)


class TrajectoryClock:
    """The task time [s]: it advances while playing (from the start again at the end when looping) and
    stands while held. Rig.step_into advances it (inline: it runs every tick)."""

    def __init__(self, duration_s: float, looping: bool) -> None:
        self.duration_s = duration_s
        self.looping = looping
        self.t_s = 0.0
        self.playing = True


#: Rows of a held reference (build_reference's consumers expect at least two samples).
HELD_ROWS = 2


def held_reference(reference: Reference, k: int) -> Reference:
    """Row k of a reference, at rest: the same targets and tau_rec, zero desired velocities and
    accelerations (the clock's hold; see app.server.hold for why).

    Raises:
        IndexError: k is not a row of the reference.
    """
    if not 0 <= k < len(reference.t_s):
        raise IndexError(f"row {k} is not in the reference's {len(reference.t_s)} rows")

    def rows(a: np.ndarray) -> np.ndarray:
        return np.repeat(a[k : k + 1], HELD_ROWS, axis=0)

    return reference._replace(
        t_s=np.arange(HELD_ROWS) * reference.dt_s,
        q_d=rows(reference.q_d),
        qd_d=np.zeros_like(rows(reference.qd_d)),
        qdd_d=np.zeros_like(rows(reference.qdd_d)),
        tau_rec=rows(reference.tau_rec),
        p_absd=rows(reference.p_absd),
        R_absd=rows(reference.R_absd),
        p_reld_abs=rows(reference.p_reld_abs),
        R_reld=rows(reference.R_reld),
        v_d=np.zeros_like(rows(reference.v_d)),
        wrench_d=rows(reference.wrench_d),
        r_flange=rows(reference.r_flange),
    )


class Rig:
    """Plant, controller, clock, forces and safety, stepped one physics tick at a time (see the module).

    Args:
        robot, reference, config, sensor: the arms, the task, the controller's options, the sensors.
        rate_hz: the control rate (None: every physics tick; e.g. 500 for the paper's loop).
        policy: SafetyPolicy.OFFLINE or LIVE.
        looping: whether the trajectory starts again at its end (the live demo) or runs once.
    """

    def __init__(
        self,
        robot: Robot,
        reference: Reference,
        config: ControllerConfig | None = None,
        sensor: SensorConfig | None = None,
        rate_hz: float | None = None,
        policy: SafetyPolicy = SafetyPolicy.OFFLINE,
        looping: bool = False,
    ) -> None:
        self.robot = robot
        self.reference = reference
        self.plant = Plant(robot, sensor, hold_gil=policy is SafetyPolicy.LIVE)
        self.decimation = control_decimation(rate_hz, self.plant.dt_s)
        self.controller = Controller(robot, reference, config, dt_s=self.decimation * self.plant.dt_s)
        self.forces = ForceInputs(robot)
        self.clock = TrajectoryClock(reference.duration_s, looping)
        self.policy = policy
        self._live = policy is SafetyPolicy.LIVE
        self._dt = self.plant.dt_s
        self._pin_data = robot.pin_model.createData()
        self._qd_limit = robot.qd_max_rad_s
        self._divergence_speed = OFFLINE_DIVERGENCE_SPEED_FACTOR * float(robot.qd_max_rad_s.max())
        self.events: list[tuple[str, str]] = []  # (kind, message) since the caller last took them
        self._last_row = 0
        self.meas = self.reset()
        # the safety policy's per-tick checks, called as their compiled versions (no dispatcher per tick)
        self._fastest = compiled_for(fastest_joint_speed, self.meas.qd)
        self._over_limit = compiled_for(joint_over_limit, self.meas.qd, self._qd_limit)

    # -- state -------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> Measurement:
        """The arms at rest at the task's start (or q), no forces, the clock at 0, the safety stop off."""
        self.forces.clear()
        self.clock.t_s = 0.0
        self.safety_stop = False
        self._rest_s = 0.0
        self._ramp = 1.0  # the controller's share of the torque (below 1 while resuming)
        self._ticks = 0
        self.controller.reset()
        self.meas = self.plant.reset(self.reference.q_d[0] if q is None else q)
        self.hold_or_play()
        return self.meas

    def set_reference(self, reference: Reference) -> Measurement:
        """Run another task (another CMP's reference) from its start: a reset onto it."""
        self.reference = reference
        self.clock.duration_s = reference.duration_s
        self.controller.set_reference(reference)
        return self.reset()

    def play(self, playing: bool) -> None:
        self.clock.playing = playing
        self.hold_or_play()

    def hold_or_play(self) -> None:
        """Give the controller the task's reference, or, while the trajectory is stopped, the current
        instant held at rest (app.server.hold: without it the instant's desired velocity leaves an error)."""
        if self.clock.playing:
            self.controller.set_reference(self.reference)
        else:
            self.controller.set_reference(held_reference(self.reference, self.reference.row(self.clock.t_s)))

    # -- stepping ----------------------------------------------------------------------------------
    def step_into(self, table: TermsTable, row: int) -> Measurement:
        """One physics tick, its control terms written into ``table`` at ``row`` (see the module).

        Written flat (no helper calls for the clock or an idle force input): it is every loop's tick.

        Raises:
            DivergenceError: the plant diverged, or (OFFLINE) a joint ran beyond 3x its speed limit.
        """
        meas, clock = self.meas, self.clock
        if self._ticks % self.decimation == 0:
            t_control = clock.t_s if clock.playing else 0.0
            self.controller.step_into_measured(table, row, t_control, meas.q, meas.qd, meas.tau_measured)
        elif row != self._last_row:  # the zero-order hold: the last control tick's terms, tau_u among them
            for column in table:
                column[row] = column[self._last_row]
        self._last_row = row
        tau_u = table.tau_u[row]
        if self._live and (self.safety_stop or self._ramp < 1.0):
            tau_safe = safety_torque(self.robot, self._pin_data, meas.q, meas.qd, table.tau_rec[row])
            tau_u = tau_safe if self.safety_stop else self._ramp * tau_u + (1.0 - self._ramp) * tau_safe
        self.apply_forces()
        self.meas = meas = self.plant.step(tau_u)
        self._ticks += 1
        if clock.playing:  # the clock advances; a looping task starts again at its end
            t = clock.t_s + self._dt
            clock.t_s = 0.0 if clock.looping and t >= clock.duration_s else t
        if self._live:
            self._judge_live(meas)
        elif self._fastest(meas.qd) > self._divergence_speed:
            raise DivergenceError(f"joint speed beyond 3x the LWR-4's limit at t = {meas.t_s:.3f} s")
        return meas

    def apply_forces(self) -> None:
        """Set the forces of the coming step in the plant, from the current pose (every tick, and while
        paused after each command, so what the plant reports as applied is what acts when it steps)."""
        forces = self.forces
        if forces.scripted is not None or forces.constant or forces.springs or forces.on:
            forces.apply(self.plant, self.meas.t_s)

    def _judge_live(self, meas: Measurement) -> None:
        """The live safety stop with its hysteresis (see SafetyPolicy.LIVE)."""
        dt = self.plant.dt_s
        if not self.safety_stop:
            joint = self._over_limit(meas.qd, self._qd_limit)
            if joint >= 0:
                self.safety_stop = True
                self._rest_s = 0.0
                self._ramp = 1.0
                name = self.robot.joint_names[joint]
                self.events.append(
                    ("safety_stop", f"velocity limit exceeded at {name}: gravity compensation and damping")
                )
            elif self._ramp < 1.0:
                self._ramp = min(1.0, self._ramp + dt / RESUME_RAMP_S)
            return
        at_rest = self._fastest(meas.qd) < REST_QD_RAD_S and not self.forces.active
        self._rest_s = self._rest_s + dt if at_rest else 0.0
        if self._rest_s >= REST_HOLD_S:
            self.safety_stop = False
            self._ramp = 0.0
            self.events.append(
                ("resumed", f"at rest for {REST_HOLD_S:g} s, no force acting: control resumes towards the trajectory")
            )


@njit(cache=True)
def joint_over_limit(qd: np.ndarray, limit: np.ndarray) -> int:
    """The joint furthest beyond its speed limit (by |qd| / limit), or -1 when none is; compiled: the live
    policy checks it every tick."""
    worst, ratio = -1, 1.0
    for i in range(len(qd)):
        r = abs(qd[i]) / limit[i]
        if np.isnan(r):  # NaN counts as beyond
            return i
        if r > ratio:
            worst, ratio = i, r
    return worst


@njit(cache=True)
def fastest_joint_speed(qd: np.ndarray) -> float:
    """max |qd| [rad/s] (NaN if any is), compiled: the offline policy checks it every tick."""
    return np.abs(qd).max()


def control_decimation(rate_hz: float | None, physics_dt_s: float) -> int:
    """Physics ticks per control tick for a control rate [Hz] (None: every tick).

    Raises:
        InputError: the rate is not the physics rate divided by a whole number.
    """
    if rate_hz is None:
        return 1
    physics_hz = 1.0 / physics_dt_s
    ratio = physics_hz / rate_hz if math.isfinite(rate_hz) and rate_hz > 0.0 else math.nan
    if not (ratio >= 1.0 and abs(ratio - round(ratio)) < 1e-9):
        raise InputError(f"the control rate must be {physics_hz:g} Hz divided by a whole number, got {rate_hz!r}")
    return round(ratio)
