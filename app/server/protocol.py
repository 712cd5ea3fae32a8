"""What passes between the web side (API, scene) and the control loop: commands, results, events, snapshots.

The web side sends *commands*, each numbered by a :class:`SequencedSender`. The loop applies them in
order at the start of a tick and counts them in ``Snapshot.commands_applied``; a command that was
refused, or that has an answer (the run id of a recording it started), leaves a :class:`CommandResult`
under its number. The loop reports what happened (a safety stop, a reset, a recording ended by a
writer error) as :class:`Event` s numbered from 1, so a reader that remembers the last number it saw
never misses one and never sees one twice, however many there were.

Everything here is plain data that pickles, because with :mod:`app.server.remote` it crosses a
process boundary.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from app.control import Gains, Reference, Switches, VftTranslation
from app.control.config import ExpectedTorque
from app.errors import InputError
from app.server.columns import DEFAULT_DECIMATION
from app.sim import PushProfile


# -- commands --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SetSwitches:
    switches: Switches


@dataclass(frozen=True)
class SetGains:
    gains: Gains


@dataclass(frozen=True)
class SetTranslation:
    """Which translation tau_vft uses: one of app.control.VFT_TRANSLATIONS ("force" is the paper's)."""

    vft_translation: VftTranslation


@dataclass(frozen=True)
class SetExpectedTorque:
    """How the expected torque models the load: "posture" (default) or "recorded" (the paper's)."""

    expected_torque: ExpectedTorque


@dataclass(frozen=True)
class SetHandleForce:
    """A force from one client's drag handle [N, world]; None releases it. The loop clamps it."""

    client: str
    arm: str
    force_n: tuple[float, float, float] | None


@dataclass(frozen=True)
class SetHandle:
    """One client's drag handle on a body: a spring from a point fixed on the body to a target in the world.

    The loop computes the force ``stiffness_n_per_m (target_world_m - p_world)`` every tick, from that
    tick's placement of the point, clamps it to MAX_HANDLE_FORCE_N per handle and, with every other
    force on the same arm, to MAX_PUSH_N in sum, and applies it at the point (its moment about the
    body's centre of mass included). Sending it again for the same (client, body) moves the target.

    Attributes:
        client: who drags (one web client; its handles are released together when it leaves).
        body: the MuJoCo body name of a link of either arm (for the TCP handles: the arm's flange
            body, see app.robot.Robot.flange_body_id, with the TCP's point in it).
        point_body_m: the point in the body's frame [m] (within 0.5 m of the body's origin).
        target_world_m: where the spring pulls the point to [m, world].
        stiffness_n_per_m: the spring's stiffness [N/m] (in HANDLE_STIFFNESS_RANGE_N_PER_M).
    """

    client: str
    body: str
    point_body_m: tuple[float, float, float]
    target_world_m: tuple[float, float, float]
    stiffness_n_per_m: float


@dataclass(frozen=True)
class ReleaseHandle:
    """Remove one client's handle on one body (the drag ended)."""

    client: str
    body: str


@dataclass(frozen=True)
class ReleaseClient:
    """Remove every handle (and handle force) of one client (it left)."""

    client: str


@dataclass(frozen=True)
class SetLoad:
    """Change the plant's payload on "left", "right" or "both" arms [kg] (the controller is not told)."""

    arm: str
    kg: float


@dataclass(frozen=True)
class SetCmp:
    """Run another CMP from the next tick: its name, the load it was made for [kg] and its reference,
    built by the web side (building it is too slow for a tick). The arms restart at its start, playing."""

    name: str
    load_kg: float
    reference: Reference


@dataclass(frozen=True)
class StepTick:
    """While paused: run exactly one control tick (ignored with an event when not paused)."""


@dataclass(frozen=True)
class ScriptedPush:
    """A push profile whose start is relative to the moment it is applied."""

    push: PushProfile


@dataclass(frozen=True)
class Pause:
    paused: bool


@dataclass(frozen=True)
class Reset:
    pass


@dataclass(frozen=True)
class PlayTrajectory:
    playing: bool


#: How long the web side waits for the loop to acknowledge a command [s] (a stalled loop queues them).
ACK_WAIT_S = 3.0
#: A start the loop has not made effective this long after it was sent is rolled back (refused with
#: reason "timeout"), before the web side's wait (ACK_WAIT_S) ends, so a start answered 503 never records.
START_DEADLINE_S = ACK_WAIT_S - 0.5


@dataclass(frozen=True)
class StartRecording:
    """Start a run log. Refused (with a result) while another recording is open, or when it could not
    take effect within START_DEADLINE_S of ``sent_monotonic`` (time.monotonic(), the same clock in every
    process of the machine)."""

    decimation: int = DEFAULT_DECIMATION
    note: str = ""
    sent_monotonic: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class StopRecording:
    """Stop the recording ``run_id``; refused (with a result) when that run is not the one recording."""

    run_id: str


@dataclass(frozen=True)
class CancelStart:
    """The web side gave up waiting for the StartRecording numbered ``start_seq`` (it answered 503): the
    loop rolls that start back, whether it is still opening its files or was already adopted."""

    start_seq: int


@dataclass(frozen=True)
class SetHistoryJoint:
    """Which joint's torque terms the history records."""

    joint: int


Command = (
    SetSwitches
    | SetGains
    | SetTranslation
    | SetExpectedTorque
    | SetHandleForce
    | SetHandle
    | ReleaseHandle
    | ReleaseClient
    | SetLoad
    | SetCmp
    | StepTick
    | ScriptedPush
    | Pause
    | Reset
    | PlayTrajectory
    | StartRecording
    | StopRecording
    | CancelStart
    | SetHistoryJoint
)

#: A command with its sequence number, as it travels on a queue.
Numbered = tuple[int, Command]


class SequencedSender:
    """Puts commands on a queue (threading or multiprocessing) and numbers them from 1, thread-safely."""

    def __init__(self, target: Any) -> None:
        self.target = target
        self._lock = threading.Lock()
        self._count = 0

    def send(self, command: Command) -> int:
        """Queue one command; returns its number. A full queue is an InputError (nothing is queued)."""
        with self._lock:
            if self.target is None:
                raise InputError("the control loop is not running; try again")
            try:
                self.target.put_nowait((self._count + 1, command))
            except queue.Full:
                raise InputError("the command queue is full; try again") from None
            self._count += 1
            return self._count


class CommandResult(NamedTuple):
    """The loop's answer to one command, kept only for commands that were refused or have a value.

    Attributes:
        seq: the command's number.
        ok: whether it took effect.
        detail: why it was refused (empty when ok).
        run_id: the run a StartRecording started or a StopRecording stopped.
        reason: a short machine-readable kind of refusal ("busy", "not_recording", "storage", "input").
    """

    seq: int
    ok: bool
    detail: str = ""
    run_id: str | None = None
    reason: str = ""


class Event(NamedTuple):
    """Something the loop reports. ``seq`` counts from 1 over the life of one server (restarts included);
    ``sim_t_s`` is the run's monotonic time (Snapshot.run_t_s), which never goes back, resets included."""

    seq: int
    t_wall: float
    sim_t_s: float
    kind: str
    message: str


# -- what readers see ------------------------------------------------------------------------------
class Snapshot(NamedTuple):
    """An immutable copy of the state for the scene and the API."""

    tick: int
    sim_t_s: float
    traj_t_s: float
    paused: bool
    playing: bool
    safety_stop: bool
    switches: Switches
    gains: Gains
    body_pos: np.ndarray  # (nbody, 3)
    body_quat: np.ndarray  # (nbody, 4) wxyz
    tcp_m: np.ndarray  # (2, 3)
    applied_n: np.ndarray  # (2, 3)
    estimated_n: np.ndarray  # (2, 3)
    abs_pose: tuple[np.ndarray, np.ndarray]  # p [m], R of the actual absolute frame
    abs_pose_d: tuple[np.ndarray, np.ndarray]
    e_abs_m: float
    e_rel_m: float
    e_rel_rot_rad: float
    terms: dict[str, np.ndarray]  # tau_rec, tau_biman, tau_vft, tau_ff, tau_u, tau_measured (n_q,)
    q: np.ndarray
    q_d: np.ndarray
    recording: str | None
    vft_translation: str = "force"
    expected_torque: str = "posture"
    task_duration_s: float = 0.0
    commands_applied: int = 0
    history_joint: int = 0
    tcp_d_m: np.ndarray | None = None  # (2, 3) the desired TCPs (the task target at traj_t_s)
    load_kg: tuple[float, float] = (0.0, 0.0)  # the plant's payload per arm (left, right) [kg]
    cmp: str = ""  # the name of the running CMP
    handles: tuple[HandleState, ...] = ()  # the drag springs acting at this tick
    run_t_s: float = 0.0  # the run's monotonic time [s] (events carry it; sim_t_s restarts at a reset)
    rigs: tuple[RigState, ...] = ()  # compare mode's rigs, the main one first (app.server.compare); else none


#: The quantities of a compare rig's history row, in order (what /api/history's ``rigs`` lists) [m].
RIG_HISTORY_FIELDS = ("e_abs_m", "e_rel_m", "hand_distance_error_m")


class PushPeaks(NamedTuple):
    """The largest errors of one rig during the last push (a live Table I row), 0 before any push."""

    e_abs_max_m: float = 0.0
    e_rel_max_m: float = 0.0
    hand_distance_error_max_m: float = 0.0  # the largest |hands' distance - desired|
    applied_max_n: float = 0.0  # the largest force on one arm


class RigState(NamedTuple):
    """One rig of compare mode as a snapshot carries it (Snapshot.rigs, the main rig first)."""

    name: str
    variant: str | None  # the variant its switches form now (None: a mix that is no paper variant)
    e_abs_m: float
    e_rel_m: float
    e_rel_rot_rad: float
    hand_distance_error_m: float  # |p_2 - p_1| - |p_reld| (> 0: the hands are farther apart)
    applied_n: np.ndarray  # (2, 3)
    estimated_n: np.ndarray  # (2, 3)
    tcp_m: np.ndarray  # (2, 3)
    safety_stop: bool
    body_pos: np.ndarray  # (nbody, 3)
    body_quat: np.ndarray  # (nbody, 4) wxyz
    last_push: PushPeaks
    pushes: int  # pushes seen since the start (the Table I row belongs to the last)
    paper: dict[str, float | None] | None = None  # the paper's Table I for the variant (app.report), if in it


class HandleState(NamedTuple):
    """One drag spring as it acts: whose, on which body, where its point is and what it pulls with."""

    client: str
    body: str
    point_world_m: tuple[float, float, float]
    target_world_m: tuple[float, float, float]
    force_n: tuple[float, float, float]


class TickBeat:
    """The loop's tick count and the time.monotonic() of its last tick, written by the loop thread itself.

    In a loop process (app.server.remote) the two numbers live in shared memory (a multiprocessing
    RawArray of two doubles given as ``buffer``), so the supervisor and health read the loop's own
    word: nothing the web side does, however busy, changes them. Without a buffer they are local.
    """

    def __init__(self, buffer: Any = None) -> None:
        self._a = np.zeros(2) if buffer is None else np.frombuffer(buffer, dtype=np.float64)
        if self._a.shape != (2,):
            raise ValueError("a TickBeat needs a buffer of two doubles")

    def beat(self, ticks: int, now_monotonic: float) -> None:
        self._a[0] = ticks
        self._a[1] = now_monotonic

    @property
    def ticks(self) -> int:
        return int(self._a[0])

    @property
    def last_monotonic(self) -> float:
        """time.monotonic() at the end of the last tick (0: none yet)."""
        return float(self._a[1])


# -- between the loop process and the web side (app.server.remote) ---------------------------------
@dataclass(frozen=True)
class StopLoop:
    """Tells the loop process to stop, closing a recording in progress with reason (its log's end)."""

    reason: str = "stopped"


class RigsRows(NamedTuple):
    """The rows of compare mode's history (app.server.publishing.RigsHistory): the rigs' names and variants,
    t_s (n,) [s] and every rig's RIG_HISTORY_FIELDS (n, rigs, fields)."""

    names: tuple[str, ...]
    variants: tuple[str, ...]
    t_s: np.ndarray
    values: np.ndarray


class HistoryRows(NamedTuple):
    """What the loop process publishes of the plots' history: the rows themselves (app.server.publishing's
    History.rows, HISTORY_ROW, and in compare mode RigsHistory.rows), which pickle as a few arrays; the lists
    /api/history serves are made of them where they are read (app.server.publishing.history_series_of).
    Measured: the lists cost the loop process and the server about 3.5 % of a core between them."""

    main: np.ndarray
    rigs: RigsRows | None


class Published(NamedTuple):
    """What the loop process publishes at the scene rate."""

    snapshot: Snapshot
    loop: dict[str, float]
    events: list[Event]
    results: list[CommandResult]
    history: HistoryRows | None  # the plots' rows (app.server.publishing), every few publications
    switched: int = 0  # the switches of compare mode the process has made (app.server.remote.SwitchRigs)


# -- health ----------------------------------------------------------------------------------------
#: A loop whose last tick is older than this is stalled: not ready [s].
STALL_S = 0.5


class LoopHealth(NamedTuple):
    """Whether the control loop runs, derived from the time since its last tick.

    Attributes:
        ready: it ticks (its last tick is at most STALL_S old) and takes commands.
        state: "running", "starting", "stalled", "dead", "restarting" or "failed".
        reason: why it is not ready (None when ready).
        last_tick_age_s: seconds since the last tick (None before the first).
    """

    ready: bool
    state: str
    reason: str | None
    last_tick_age_s: float | None


def loop_health(alive: bool, last_tick_monotonic: float, now_monotonic: float) -> LoopHealth:
    """The health of a loop from whether its thread/process lives and when it last ticked."""
    age = now_monotonic - last_tick_monotonic if last_tick_monotonic > 0.0 else None
    if not alive:
        return LoopHealth(False, "dead", "the control loop is not running", age)
    if age is None:
        return LoopHealth(False, "starting", "the control loop has not ticked yet", None)
    if age > STALL_S:
        return LoopHealth(False, "stalled", f"the control loop has not ticked for {age:.1f} s", age)
    return LoopHealth(True, "running", None, age)
