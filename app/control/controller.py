"""The controller: pinocchio's rigid-body quantities each tick, fed to the compiled law (app.control.laws).

The controller sees only what a real robot's controller sees: time, q, qd and measured torques.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin

from app.control.config import ACCEL_CUTOFF_HZ, VFT_TRANSLATIONS, ControllerConfig
from app.control.laws import (
    ALIGNED_FORCE_CUTOFF_HZ,
    ControlTerms,
    LawParams,
    RigidBodyViews,
    TermsTable,
    TickContext,
    control_tick,
    saturate_into,
)
from app.control.reference import Reference
from app.errors import InputError
from app.kinematics import SIGMA_MIN, ArmKinematics
from app.robot import ARMS, Robot

#: pinocchio's enum, looked up once (the tick passes it every call).
WORLD = pin.Convention.WORLD


class Controller:
    """Holds the pinocchio workspace, the reference and the law's parameters; ``step`` is one tick.

    Each tick it asks pinocchio for M(q) with the joint placements and Jacobians (crba in the WORLD
    convention computes all three) and the nonlinear effects, and hands them to ``laws.control_tick``
    through views into its pinocchio Data (laws.RigidBodyViews); the tick reads the TCPs off their joints.
    """

    def __init__(
        self, robot: Robot, reference: Reference, config: ControllerConfig | None = None, dt_s: float | None = None
    ) -> None:
        """dt_s: the control period [s] (default: the reference's sample interval, one physics step)."""
        self.robot = robot
        self.kin = ArmKinematics(robot)
        self.reference = reference
        self.config = config or ControllerConfig()
        self._model, self._data = self.kin.model, self.kin.data
        self._frames = tuple(robot.tcp_frame_id[a] for a in ARMS)
        joints = [self._data.oMi[self._model.frames[f].parentJoint] for f in self._frames]
        # the frames' fixed placements on their joints, copied (constants of the model)
        local = [self._model.frames[f].placement for f in self._frames]
        self._rigid = RigidBodyViews(
            self._data.M.T,  # C-ordered: pinocchio's crba fills both triangles, so this is M, read without a copy
            self._data.nle,
            self._data.J,
            joints[0].translation,
            joints[0].rotation,
            local[0].translation.copy(order="C"),
            local[0].rotation.copy(order="C"),
            joints[1].translation,
            joints[1].rotation,
            local[1].translation.copy(order="C"),
            local[1].rotation.copy(order="C"),
        )
        M = pin.crba(robot.pin_model, robot.pin_model.createData(), robot.q_home)
        self._M_home_diag = np.diag(M).copy()
        self.dt_s = reference.dt_s if dt_s is None else float(dt_s)
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise InputError(f"the control period must be a positive time [s], got {dt_s!r}")
        self._accel_state = np.zeros(1 + 2 * robot.n_q)
        self._force_state = np.zeros(6)
        self._own = TermsTable.zeros(1, robot.n_q)
        self._own_rows = {s: self._own.row(0)._replace(saturated=s) for s in (False, True)}
        self._table = self._own
        self._params = self._law_params(self.config)
        self._set_context()

    def _set_context(self) -> None:
        """The compiled tick's context from the current reference, parameters, states and table; its
        compiled version is looked up again on the next tick (_first_tick)."""
        self._ctx = TickContext(
            self.reference, self._params, self._accel_state, self._force_state, self._rigid, self._table
        )
        self._tick: Callable[..., bool] = self._first_tick

    def _law_params(self, config: ControllerConfig) -> LawParams:
        g, robot, sw = config.gains, self.robot, config.switches
        return LawParams(
            robot.n_arm,
            float(g.K_q_nm_per_rad),
            2.0 * g.damping_ratio * np.sqrt(g.K_q_nm_per_rad * self._M_home_diag),
            g.K_task(),
            g.D_task(),
            bool(sw.tau_rec),
            bool(sw.tau_biman),
            bool(sw.tau_vft),
            bool(sw.tau_hold),
            config.expected_torque == "posture",
            VFT_TRANSLATIONS.index(config.vft_translation),
            robot.config.redundant,
            float(config.K_s1),
            robot.damping.astype(float),
            robot.armature.astype(float),
            robot.tau_max_nm.astype(float),
            float(1.0 - np.exp(-2.0 * np.pi * ACCEL_CUTOFF_HZ * self.dt_s)),
            float(1.0 - np.exp(-2.0 * np.pi * ALIGNED_FORCE_CUTOFF_HZ * self.dt_s)),
            float(self.dt_s),
            SIGMA_MIN,
            -1 if config.vft_pause is None else ARMS.index(config.vft_pause.arm),
            0.0 if config.vft_pause is None else float(config.vft_pause.start_s),
            0.0 if config.vft_pause is None else float(config.vft_pause.end_s),
        )

    def set_config(self, config: ControllerConfig) -> None:
        """Switch gains, switches or options; takes effect on the next tick."""
        old = self.config
        if (old.vft_translation, old.switches.tau_vft) != (config.vft_translation, config.switches.tau_vft):
            self._force_state[:] = 0.0  # the filter updates only while it is in use: no stale force
        self._params = self._law_params(config)
        self.config = config
        self._set_context()

    def set_reference(self, reference: Reference) -> None:
        """Follow another reference from the next tick (e.g. one instant held at rest, app.server.hold)."""
        steps = self.dt_s / reference.dt_s  # a 500 Hz controller follows a 1 kHz reference every other row
        if not (round(steps) >= 1 and abs(steps - round(steps)) < 1e-9):
            raise InputError(
                f"the controller's period {self.dt_s} s is not a whole number of the reference's steps "
                f"({reference.dt_s} s)"
            )
        self.reference = reference
        self._set_context()

    def reset(self) -> None:
        """Forget the acceleration filter's state (call when the plant is reset)."""
        self._accel_state[:] = 0.0
        self._force_state[:] = 0.0

    def step(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray) -> ControlTerms:
        """One control tick: measured state in, every torque term out (limits applied to tau_u).

        The terms are views into the controller's own one-row table: the next ``step`` overwrites
        them (copy what must outlive it, or give ``step_into`` a table of your own).
        """
        saturated = self.step_into(self._own, 0, t_s, q, qd, tau_measured)
        return self._own_rows[saturated]

    def _use_table(self, table: TermsTable) -> None:
        self._table = table
        self._set_context()

    def step_into(
        self, table: TermsTable, row: int, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray
    ) -> bool:
        """One tick with its terms written into ``table`` at ``row``; returns whether tau_u was clamped.

        Raises:
            InputError: q, qd or tau_measured is not an array of shape (n_q,).
        """
        n = (self.robot.n_q,)
        if q.shape != n or qd.shape != n or tau_measured.shape != n:
            raise InputError(f"q, qd and tau_measured must have the shape {n}")
        q, qd, tau_measured = (np.ascontiguousarray(a, dtype=float) for a in (q, qd, tau_measured))
        return self.step_into_measured(table, int(row), float(t_s), q, qd, tau_measured)

    def step_into_measured(
        self, table: TermsTable, row: int, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray
    ) -> bool:
        """step_into for the types a Rig ticks with, not checked: row an int, t_s a float, and q, qd and
        tau_measured as a Plant's Measurement holds them, float64, C-ordered, of shape (n_q,) (the compiled
        tick is called for exactly these types, see _first_tick)."""
        if table is not self._table:
            self._use_table(table)
        model, data = self._model, self._data
        # into data, which the tick reads through self._rigid: M, the joint placements and Jacobians (crba in
        # the WORLD convention computes all three; the tick reads the TCPs off their joints), and nle
        pin.crba(model, data, q, WORLD)
        pin.nonLinearEffects(model, data, q, qd)
        return self._tick(self._ctx, row, t_s, q, qd, tau_measured)

    def _first_tick(self, *args: Any) -> bool:
        """The first tick of a context, through numba's dispatcher (which loads or compiles the version for
        its arguments' types); later ticks call that version directly (compiled_version)."""
        saturated: bool = control_tick(*args)
        self._tick = compiled_version(control_tick, args) or control_tick
        return saturated


def compiled_version(dispatcher: Any, args: tuple[Any, ...]) -> Callable[..., Any] | None:
    """A numba dispatcher's compiled version for the types of ``args`` (None if it has none), to be called
    with arguments of exactly these types: it skips the dispatcher's resolution of their types, about 1 us
    of each tick's call (the TickContext's type is not cached by the dispatcher, it is asked for each call)."""
    compiled = dispatcher.overloads.get(tuple(dispatcher.typeof_pyval(a) for a in args))
    return None if compiled is None else compiled.entry_point  # type: ignore[no-any-return]


def compiled_for(dispatcher: Any, *args: Any) -> Callable[..., Any]:
    """A numba dispatcher's compiled version for the types of ``args``, loaded or compiled now by calling it
    once with them (compiled_version; the dispatcher itself if it has none)."""
    dispatcher(*args)
    return compiled_version(dispatcher, args) or dispatcher


def safety_torque(robot: Robot, pin_data: pin.Data, q: np.ndarray, qd: np.ndarray, tau_rec: np.ndarray) -> np.ndarray:
    """The safe stop: gravity of the robot, the learned load torque held, and strong joint damping [Nm]."""
    g = pin.computeGeneralizedGravity(robot.pin_model, pin_data, q)
    tau = g + tau_rec - 20.0 * qd
    saturate_into(tau, robot.tau_max_nm)
    return tau
