"""What the live loop publishes: snapshots at the scene rate, the plots' history, run-log rows.

Everything here reads a LiveSession's state after a tick and turns it into typed values: a Snapshot
(app.server.protocol), a History of structured numpy rows (decimated, no per-tick dicts), and a LogRow
(one recorded row, by field) that the run layout (app.server.columns) flattens into the CSV's numbers.
In compare mode (app.server.compare) also each rig's RigState in the snapshot and the rigs' errors in
a RigsHistory; a follower's run-log row is a LogRow of its own rig.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import mujoco
import numpy as np

from app.control import PAPER_TERMS, TAU_TERM_NAMES, VFT_TRANSLATIONS, ControlTerms, variant_of
from app.kinematics import ArmKinematics, hand_distance_error_m, tcp_targets
from app.robot import ARMS
from app.server.columns import GAIN_NAMES
from app.server.protocol import RIG_HISTORY_FIELDS, HandleState, HistoryRows, PushPeaks, RigsRows, RigState, Snapshot

if TYPE_CHECKING:
    from app.control import Controller, Reference
    from app.rig import ForceInputs, Rig
    from app.robot import Robot
    from app.sim import Plant


class LiveSession(Protocol):
    """What publishing reads of the live session (app.server.session.LiveSession), named here so that
    this module does not import the session that imports it."""

    robot: Robot
    rig: Rig
    plant: Plant
    controller: Controller
    reference: Reference
    forces: ForceInputs
    cmp_name: str
    run_t_s: float

    @property
    def ticks(self) -> int: ...
    @property
    def paused(self) -> bool: ...
    @property
    def episode(self) -> int: ...
    @property
    def history_joint(self) -> int: ...
    @property
    def recording_id(self) -> str | None: ...
    @property
    def commands_applied(self) -> int: ...

SNAPSHOT_EVERY_TICKS = 16  # about 60 Hz
HISTORY_EVERY_TICKS = 20  # 50 Hz
HISTORY_SECONDS = 20.0
#: The torque terms a snapshot carries (and the run log records), in this order.
TERM_NAMES = TAU_TERM_NAMES

#: The torque terms the plots' history keeps for one joint (tau_hold, when on, is inside tau_ff).
HISTORY_TERMS = PAPER_TERMS
#: One row of the plots' history: the errors' norms [m], the applied and estimated force magnitudes per
#: arm [N], and tau_rec, tau_biman, tau_vft of the history's joint [Nm].
HISTORY_ROW = np.dtype(
    [
        ("t_s", np.float64),
        ("e_abs_m", np.float64),
        ("e_rel_m", np.float64),
        ("applied_n", np.float64, (2,)),
        ("estimated_n", np.float64, (2,)),
        ("terms_joint", np.float64, (len(HISTORY_TERMS),)),
    ]
)


HISTORY_FIELDS: tuple[str, ...] = tuple(HISTORY_ROW.fields or ())


class History:
    """The last HISTORY_SECONDS of the plots' rows, in a preallocated ring of HISTORY_ROW (thread-safe)."""

    def __init__(self) -> None:
        self._rows = np.zeros(round(HISTORY_SECONDS * 1000 / HISTORY_EVERY_TICKS), HISTORY_ROW)
        self._written = 0
        self._lock = threading.Lock()

    def append(self, t_s: float, terms: ControlTerms, applied_n: np.ndarray, joint: int) -> None:
        """One row from a tick's terms and the applied forces (2, 3) [N]."""
        with self._lock:
            row = self._rows[self._written % len(self._rows)]
            row["t_s"] = t_s
            row["e_abs_m"] = np.linalg.norm(terms.e_task[0:3])
            row["e_rel_m"] = np.linalg.norm(terms.e_task[6:9])
            row["applied_n"] = np.linalg.norm(applied_n, axis=1)
            row["estimated_n"] = np.linalg.norm(terms.wrench_est[:, :3], axis=1)
            row["terms_joint"] = tuple(getattr(terms, name)[joint] for name in HISTORY_TERMS)
            self._written += 1

    def rows(self) -> np.ndarray:
        """The kept rows, oldest first (a copy)."""
        with self._lock:
            n = len(self._rows)
            if self._written <= n:
                return self._rows[: self._written].copy()
            k = self._written % n
            return np.concatenate([self._rows[k:], self._rows[:k]])

    def clear(self) -> None:
        with self._lock:
            self._written = 0


def history_series(rows: np.ndarray) -> dict[str, list[Any]]:
    """History rows (HISTORY_ROW) by field, as lists (what /api/history serves)."""
    return {name: rows[name].tolist() for name in HISTORY_FIELDS}


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def applied_forces(plant: Plant) -> np.ndarray:
    """The force on each arm of a plant at the last tick [N], (2, 3)."""
    return np.array([plant.push_force_n(a) for a in ARMS])


def make_snapshot(s: LiveSession, terms: ControlTerms | None) -> Snapshot:
    """An immutable copy of the session's state after its last tick (terms None: before the first)."""
    d, robot, reference, config = s.plant.data, s.robot, s.reference, s.controller.config
    zeros = np.zeros(robot.n_q)
    tcp = s.plant.tcp_m()
    clock = s.rig.clock
    k = reference.row(clock.t_s)
    e = terms.e_task if terms is not None else np.zeros(12)
    meas = s.rig.meas
    forces = s.forces
    return Snapshot(
        tick=s.ticks,
        sim_t_s=s.plant.t_s,
        run_t_s=s.run_t_s,
        traj_t_s=clock.t_s,
        paused=s.paused,
        playing=clock.playing,
        safety_stop=s.rig.safety_stop,
        switches=config.switches,
        gains=config.gains,
        body_pos=d.xpos.copy(),
        body_quat=d.xquat.copy(),
        tcp_m=tcp,
        applied_n=applied_forces(s.plant),
        estimated_n=terms.wrench_est[:, :3].copy() if terms is not None else np.zeros((2, 3)),
        abs_pose=s.plant.absolute_pose(),
        abs_pose_d=(reference.p_absd[k].copy(), reference.R_absd[k].copy()),
        e_abs_m=float(np.linalg.norm(e[0:3])),
        e_rel_m=float(np.linalg.norm(e[6:9])),
        e_rel_rot_rad=float(np.linalg.norm(e[9:12])),
        terms={name: (getattr(terms, name).copy() if terms is not None else zeros) for name in TERM_NAMES}
        | {"tau_measured": meas.tau_measured.copy()},
        q=meas.q.copy(),
        q_d=terms.q_d.copy() if terms is not None else reference.q_d[0].copy(),
        recording=s.recording_id,
        vft_translation=config.vft_translation,
        expected_torque=config.expected_torque,
        task_duration_s=reference.duration_s,
        commands_applied=s.commands_applied,
        history_joint=s.history_joint,
        tcp_d_m=np.array(tcp_targets(reference.target(k))),
        load_kg=s.plant.load_kg(),
        cmp=s.cmp_name,
        handles=tuple(
            HandleState(c, b, _vec3(forces.spring_points[(c, b)]), _vec3(spring.target_world_m), _vec3(f))
            for (c, b), spring in forces.springs.items()
            if (f := forces.spring_forces.get((c, b))) is not None
        ),
    )


@dataclass
class LogRow:
    """One recorded tick of a run log, by field (app.server.columns names the CSV columns of each)."""

    t_s: float
    episode: int
    episode_t_s: float
    traj_t_s: float
    q: np.ndarray
    qd: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    tau_measured: np.ndarray
    tcp: np.ndarray
    tcp_quat: np.ndarray
    tcp_d: np.ndarray
    hand_distance_m: float
    hand_distance_d_m: float
    applied_n: np.ndarray
    estimated_n: np.ndarray
    drag_on: list[bool]
    push_on: list[bool]
    e_abs: np.ndarray
    e_rel: np.ndarray
    switch: list[bool]
    vft_translation: int
    safety_stop: bool
    playing: bool
    gain: list[float]
    tau_rec: np.ndarray
    tau_biman: np.ndarray
    tau_vft: np.ndarray
    tau_ff: np.ndarray
    tau_u: np.ndarray

    def values(self) -> dict[str, Any]:
        """By column group name, as app.server.columns.RunLayout.row takes them (no copies of arrays)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


def log_row(rig: Rig, episode: int, kin: ArmKinematics, terms: ControlTerms, t_s: float) -> LogRow:
    """The run-log row of a rig's last tick (the session's, or a compare follower's), at recording time
    t_s [s]; episode: the session's count of resets."""
    config, meas, reference, plant = rig.controller.config, rig.meas, rig.reference, rig.plant
    # the TCPs at the logged q (MuJoCo's site poses after mj_step still belong to the previous state)
    states = kin.tcp_states(meas.q, check=False)
    tcp = np.array([st.p for st in states])
    tcp_quat = np.zeros((2, 4))
    for i, st in enumerate(states):
        mujoco.mju_mat2Quat(tcp_quat[i], st.R.ravel())
    clock = rig.clock
    k = reference.row(clock.t_s)
    tcp_d = np.array(tcp_targets(reference.target(k)))
    dragged = {ARMS[i] for i in rig.forces.dragged_arms()}
    scripted = rig.forces.scripted
    t_applied = plant.t_s - plant.dt_s  # this row's forces were set at the start of its step
    acting = scripted is not None and scripted[0].magnitude_n(t_applied - scripted[1]) > 0.0
    pushed = scripted[0].arm if scripted is not None and acting else None
    return LogRow(
        t_s=t_s,
        episode=episode,
        episode_t_s=plant.t_s,
        traj_t_s=clock.t_s,
        q=meas.q,
        qd=meas.qd,
        q_d=terms.q_d,
        qd_d=reference.qd_d[k],
        tau_measured=meas.tau_measured,
        tcp=tcp,
        tcp_quat=tcp_quat,
        tcp_d=tcp_d,
        hand_distance_m=float(np.linalg.norm(tcp[1] - tcp[0])),
        hand_distance_d_m=float(np.linalg.norm(tcp_d[1] - tcp_d[0])),
        applied_n=applied_forces(plant),
        estimated_n=terms.wrench_est[:, :3],
        drag_on=[a in dragged for a in ARMS],
        push_on=[a == pushed for a in ARMS],
        e_abs=terms.e_task[0:6],
        e_rel=terms.e_task[6:12],
        switch=list(config.switches),
        vft_translation=VFT_TRANSLATIONS.index(config.vft_translation),
        safety_stop=rig.safety_stop,
        playing=clock.playing,
        gain=[getattr(config.gains, name) for name in GAIN_NAMES],
        tau_rec=terms.tau_rec,
        tau_biman=terms.tau_biman,
        tau_vft=terms.tau_vft,
        tau_ff=terms.tau_ff,
        tau_u=terms.tau_u,
    )


# -- compare mode ----------------------------------------------------------------------------------
def rig_errors(terms: ControlTerms, tcp_m: np.ndarray) -> tuple[float, float, float]:
    """|e_abs|, |e_rel| (positions) and the hands' distance error [m] of a rig's tick (RIG_HISTORY_FIELDS)."""
    e, tcp = terms.e_task.tolist(), tcp_m.tolist()
    return (
        math.hypot(e[0], e[1], e[2]),
        math.hypot(e[6], e[7], e[8]),
        hand_distance_error_m(tcp[0], tcp[1], e[6:9]),
    )


def rig_tcp_m(rig: Rig) -> np.ndarray:
    """A rig's TCP positions after its last tick [m], (2, 3) (a copy)."""
    return rig.plant.tcp_m()


def rig_state(
    name: str,
    rig: Rig,
    terms: ControlTerms | None,
    peaks: PushPeaks,
    pushes: int,
    paper: Mapping[str, dict[str, float | None]],
) -> RigState:
    """One rig of compare mode for the snapshot (terms None: it has not ticked since its reset); paper:
    the paper's Table I by variant (app.report), its row for the rig's variant goes with it."""
    d = rig.plant.data
    tcp = rig_tcp_m(rig)
    e = terms.e_task if terms is not None else np.zeros(12)
    variant = variant_of(rig.controller.config.switches)
    return RigState(
        name=name,
        variant=variant,
        e_abs_m=float(np.linalg.norm(e[0:3])),
        e_rel_m=float(np.linalg.norm(e[6:9])),
        e_rel_rot_rad=float(np.linalg.norm(e[9:12])),
        hand_distance_error_m=rig_errors(terms, tcp)[2] if terms is not None else 0.0,
        applied_n=applied_forces(rig.plant),
        estimated_n=terms.wrench_est[:, :3].copy() if terms is not None else np.zeros((2, 3)),
        tcp_m=tcp,
        safety_stop=rig.safety_stop,
        body_pos=d.xpos.copy(),
        body_quat=d.xquat.copy(),
        last_push=peaks,
        pushes=pushes,
        paper=paper.get(variant) if variant is not None else None,
    )


def rigs_series(rows: RigsRows) -> list[dict[str, Any]]:
    """Compare mode's history per rig: ``{name, variant, t_s: [...], e_abs_m: [...], ...}``."""
    t = rows.t_s.tolist()
    return [
        {"name": name, "variant": variant, "t_s": t}
        | {f: rows.values[:, i, j].tolist() for j, f in enumerate(RIG_HISTORY_FIELDS)}
        for i, (name, variant) in enumerate(zip(rows.names, rows.variants, strict=True))
    ]


def history_series_of(rows: HistoryRows) -> dict[str, list[Any]]:
    """The plots' history by field, as lists; in compare mode also ``rigs`` (rigs_series)."""
    series = history_series(rows.main)
    if rows.rigs is not None:
        series["rigs"] = rigs_series(rows.rigs)
    return series


class RigsHistory:
    """The last HISTORY_SECONDS of every rig's errors (RIG_HISTORY_FIELDS), one preallocated ring of
    rows (t_s and a value per rig and field) at the history's rate (thread-safe)."""

    def __init__(self, names: tuple[str, ...], variants: tuple[str, ...]) -> None:
        self.names, self.variants = names, variants
        n = round(HISTORY_SECONDS * 1000 / HISTORY_EVERY_TICKS)
        self._t = np.zeros(n)
        self._rows = np.zeros((n, len(names), len(RIG_HISTORY_FIELDS)))
        self._written = 0
        self._lock = threading.Lock()

    def append(self, t_s: float, errors: list[tuple[float, float, float]]) -> None:
        """One row: every rig's rig_errors, in the rigs' order."""
        with self._lock:
            k = self._written % len(self._t)
            self._t[k] = t_s
            self._rows[k] = errors
            self._written += 1

    def rows(self) -> RigsRows:
        """The kept rows, oldest first (copies)."""
        with self._lock:
            n = len(self._t)
            order = np.arange(max(0, self._written - n), self._written) % n
            return RigsRows(self.names, self.variants, self._t[order], self._rows[order])

    def clear(self) -> None:
        with self._lock:
            self._written = 0
