"""The live session: the plant and the full controller at 1 kHz, paced to the wall clock.

One thread steps the simulation. Everything else (the 3D scene, the API) talks to it through
``submit`` (one command queue, applied at the start of the next tick; see app.server.protocol) and
reads ``snapshot`` (an immutable copy published at the scene rate), ``history`` (decimated ring
buffers for plots), ``events_after`` and ``result``. The simulation state is never touched outside
the loop thread.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from app.cmp import CMP
from app.control import (
    ControllerConfig,
    ControlTerms,
    Reference,
    TermsTable,
    reference_from_cmp,
)
from app.errors import BimanualCmpError, DivergenceError, InputError, StorageError
from app.kinematics import ArmKinematics
from app.rig import HANDLE_STIFFNESS_N_PER_M, MAX_HANDLE_FORCE_N, Rig, SafetyPolicy, clamp_force, tcp_handle_point
from app.robot import ARMS, Robot, check_arm
from app.server import events as event_text
from app.server.columns import RunLayout
from app.server.compare import RigSet, RigSpec
from app.server.logs import EventLog, ResultLog
from app.server.pacing import GIL_SWITCH_INTERVAL_S, LoopStats, run_paced
from app.server.protocol import (
    START_DEADLINE_S,
    CancelStart,
    Command,
    CommandResult,
    Event,
    LoopHealth,
    Numbered,
    Pause,
    PlayTrajectory,
    ReleaseClient,
    ReleaseHandle,
    Reset,
    ScriptedPush,
    SequencedSender,
    SetCmp,
    SetExpectedTorque,
    SetGains,
    SetHandle,
    SetHandleForce,
    SetHistoryJoint,
    SetLoad,
    SetSwitches,
    SetTranslation,
    Snapshot,
    StartRecording,
    StepTick,
    StopRecording,
    TickBeat,
    loop_health,
)
from app.server.publishing import (
    HISTORY_EVERY_TICKS,
    SNAPSHOT_EVERY_TICKS,
    History,
    HistoryRows,
    applied_forces,
    history_series_of,
    log_row,
    make_snapshot,
)
from app.server.runlog import RunLimits, RunRecorder, RunStore, reason_of
from app.sim import Measurement, PushProfile, SensorConfig

log = logging.getLogger(__name__)

#: The client name of the forces the warm-up applies (for one tick, then reset).
WARM_UP_CLIENT = "warm-up"
#: Why a recording whose start was answered 503 ended (its files stay, marked stopped).
ROLLED_BACK = "rolled back: the start was not acknowledged in time"


class LiveSession:
    """The real-time simulation of the demo (see the module docstring).

    Args:
        robot, cmp: the arms and the CMP they run.
        runs: where recordings go.
        config, sensor, reference: controller options, sensor model and a prebuilt reference
            (built from the CMP when None).
        limits: size, duration and free-space limits of a recording (default: the store's).
        beat: where the loop writes its tick count and last tick time (shared memory in a loop process).
        cmp_name: the CMP's name (its file's stem), shown in the snapshot.
        run_t0_s: where the run's monotonic time starts [s] (a restarted loop process goes on from the last).
        compare: compare mode's rigs (app.server.compare), the main one (this session's rig) first; empty:
            one rig, as without compare mode.
    """

    def __init__(
        self,
        robot: Robot,
        cmp: CMP,
        runs: RunStore,
        config: ControllerConfig | None = None,
        sensor: SensorConfig | None = None,
        reference: Reference | None = None,
        limits: RunLimits | None = None,
        beat: TickBeat | None = None,
        cmp_name: str = "",
        run_t0_s: float = 0.0,
        compare: Sequence[RigSpec] = (),
    ) -> None:
        self.robot = robot
        self.cmp = cmp
        self.cmp_name = cmp_name
        self.cmp_load_kg = cmp.load_kg  # the load the running CMP was made for (SetCmp changes both)
        self.runs = runs
        self.limits = limits or runs.limits
        self.reference = reference or reference_from_cmp(robot, cmp)
        if compare:
            config = (config or ControllerConfig()).with_variant(compare[0].variant)
        self.rig = Rig(
            robot, self.reference, config or ControllerConfig(), sensor, None, SafetyPolicy.LIVE, looping=True
        )
        self.plant = self.rig.plant
        self.controller = self.rig.controller
        self.forces = self.rig.forces
        self._table = TermsTable.zeros(1, robot.n_q)  # the tick's terms (one row, overwritten every tick)
        self._terms = self._table.row(0)
        self.compare = RigSet(self.rig, self._table, compare, robot, sensor) if compare else None
        #: every rig, the main one (self.rig) first: the commands that set the task, its clock, the
        #: scripted push, the load and the resets act on all of them (compare mode's followers follow)
        self.rigs: tuple[Rig, ...] = self.compare.rigs if self.compare is not None else (self.rig,)
        self._commands: queue.Queue[Numbered] = queue.Queue(maxsize=10_000)
        self._sender = SequencedSender(self._commands)
        self._applied = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._drag_peak_n: dict[tuple[str, str], float] = {}  # the largest force of each drag in progress
        self._paused = False
        #: the run's monotonic time [s]: simulated time stepped since the session started, across resets
        #: (events carry it, so their times never jump back; the plant's time restarts at a reset)
        self.run_t_s = float(run_t0_s)
        self._faulted = False  # whether the last tick raised (see tick)
        self._step_pending = False  # StepTick: one tick while paused
        self._handlers: dict[type, Callable[[int, Any], None]] = {
            SetSwitches: self._on_switches,
            SetGains: self._on_gains,
            SetTranslation: self._on_translation,
            SetExpectedTorque: self._on_expected_torque,
            SetHandleForce: self._on_handle_force,
            SetHandle: self._on_handle,
            ReleaseHandle: self._on_release_handle,
            ReleaseClient: self._on_release_client,
            ScriptedPush: self._on_push,
            SetLoad: self._on_load,
            SetCmp: self._on_cmp,
            Pause: self._on_pause,
            StepTick: self._on_step,
            Reset: self._on_reset,
            PlayTrajectory: self._on_play,
            SetHistoryJoint: self._on_history_joint,
            StartRecording: self._start_recording,
            StopRecording: self._stop_recording,
            CancelStart: self._cancel_start,
        }
        self._tick = 0
        self._recorder: RunRecorder | None = None
        self._recorder_seq = 0  # the seq of the StartRecording that opened self._recorder
        #: a run log being opened by the opener thread: (its command's seq, the command, the future)
        self._opening: tuple[int, StartRecording, concurrent.futures.Future[RunRecorder]] | None = None
        #: run logs still being opened for starts the web side gave up on (answered 503): each is rolled back
        #: as soon as it exists, and none holds up a later start
        self._discarding: list[concurrent.futures.Future[RunRecorder]] = []
        self._opener = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="run-opener")
        self._closing: list[RunRecorder] = []  # stopped recorders whose writers still finish
        self._record_tick = 0
        self._layout = RunLayout(robot.joint_names)
        self._log_kin = ArmKinematics(robot)
        self._episode = 0  # +1 at every reset
        self.stats = LoopStats(beat=beat or TickBeat())
        self.events = EventLog()
        self.results = ResultLog()
        self._history = History()
        self._history_joint = 0
        self._last_terms: Any = None
        self._snapshot = make_snapshot(self, None)

    # -- the rig's state, by the names the outputs use ----------------------------------------------
    @property
    def _meas(self) -> Measurement:
        return self.rig.meas

    @property
    def _playing(self) -> bool:
        return self.rig.clock.playing

    @property
    def _traj_t(self) -> float:
        return self.rig.clock.t_s

    @property
    def _safety_stop(self) -> bool:
        return self.rig.safety_stop

    @property
    def _scripted(self) -> tuple[PushProfile, float] | None:
        return self.forces.scripted

    # -- public API (any thread) -------------------------------------------------------------------
    def submit(self, command: Command) -> int:
        """Queue a command for the next tick (never blocks; a full queue is an InputError).

        Returns:
            Its sequence number: once ``snapshot().commands_applied`` reaches it, it has taken effect
            (or was refused: then ``result(seq)`` says why).
        """
        return self._sender.send(command)

    def forward(self, seq: int, command: Command) -> None:
        """Queue a command numbered elsewhere (by the web side of app.server.remote), in order.

        Raises:
            InputError: the queue is full (the command is answered as refused).
        """
        try:
            self._commands.put_nowait((seq, command))
        except queue.Full:
            self.results.add(CommandResult(seq, False, "the command queue is full; try again", reason="busy"))
            raise InputError("the command queue is full") from None

    def take_over_commands(self, old: LiveSession) -> None:
        """Take a stopped session's place in the stream of commands: its watermark of applied ones, and
        those it queued but never applied, in order, as if one loop ran on. Called once this session has
        started (its warm-up would apply them and reset them away), before any newer command is forwarded."""
        self._applied = max(self._applied, old._applied)
        while True:
            try:
                seq, command = old._commands.get_nowait()
            except queue.Empty:
                break
            self.forward(seq, command)

    def snapshot(self) -> Snapshot:
        return self._snapshot

    def result(self, seq: int) -> CommandResult | None:
        """The loop's answer to command seq, if it was refused or has a value (a run id)."""
        return self.results.get(seq)

    def events_after(self, seq: int) -> list[Event]:
        return self.events.after(seq)

    def recent_events(self, n: int) -> list[Event]:
        return self.events.recent(n)

    def history(self) -> dict[str, list[Any]]:
        """The plots' rows by field; in compare mode also ``rigs`` (app.server.compare.RigSet.history)."""
        return history_series_of(self.history_rows())

    def history_rows(self) -> HistoryRows:
        """The plots' rows themselves (copies), as the loop process publishes them."""
        return HistoryRows(self._history.rows(), self.compare.history.rows() if self.compare is not None else None)

    def start(self) -> None:
        """Start the loop thread. The interpreter's GIL switch interval is lowered to 0.5 ms (from 5 ms)
        so the 1 kHz thread gets the interpreter back within its tick while the web threads are busy."""
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        if self._tick == 0:
            self.warm_up()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
            self._thread.start()

    def warm_up(self) -> None:
        """Run two ticks and reset, so the first real tick pays no one-off cost (numba loads or compiles
        its kernels here: seconds on a machine with an empty cache), once more with the trajectory held
        (its short reference costs another compilation, ~1 s), and once with a force on every rig (a
        first push or drag loads the push's kernel: 0.4 s, beyond the supervisor's stall limit on a
        loaded machine). Nothing of it stays visible."""
        self.tick()
        self.tick()
        self._play(False)
        self.tick()
        self._play(True)
        for rig in self.rigs:  # a flange force and a spring on each arm, as small as they come
            for arm in ARMS:
                rig.forces.constant[(WARM_UP_CLIENT, arm)] = np.array([0.0, 0.0, 1e-6])
                body, point = tcp_handle_point(self.robot, arm)
                target = rig.plant.data.site_xpos[self.robot.tcp_site_id[arm]]
                rig.forces.set_spring(WARM_UP_CLIENT, body, point, tuple(target.tolist()), HANDLE_STIFFNESS_N_PER_M)
        self.tick()
        self._reset()  # the rigs' resets clear their forces
        self._tick = 0
        self._episode = 0
        self.events.clear()
        self._history.clear()
        if self.compare is not None:
            self.compare.history.clear()
            self.compare.forget_pushes()
        self._publish(force=True)

    def stop(self, reason: str = "stopped") -> None:
        """Stop the loop thread and close a recording in progress (waiting for its writer)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._recorder is not None:
            self._recorder.stop(reason)
            self._closing.append(self._recorder)
            self._recorder = None
        # run logs being opened: closed as soon as they exist (a set-aside one as rolled back)
        openings = [(self._opening[2], reason)] if self._opening is not None else []
        for future, why in openings + [(f, ROLLED_BACK) for f in self._discarding]:
            with contextlib.suppress(Exception):
                rec = future.result(timeout=10.0)
                rec.stop(why)
                self._closing.append(rec)
        self._opening = None
        self._discarding.clear()
        for rec in self._closing:
            rec.join()
        self._closing.clear()

    def restart(self) -> None:
        """Start the loop thread again if it ended (the recovery of POST /api/control restart)."""
        if not self.running:
            self._thread = None
            self.event("loop_restart", "the control loop was started again on request")
            self.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def health(self) -> LoopHealth:
        """From the time since the last tick (see app.server.protocol.loop_health)."""
        return loop_health(self.running, self.stats.last_tick_monotonic, time.monotonic())

    def event(self, kind: str, message: str) -> Event:
        event = self.events.add(self.run_t_s, kind, message)
        log.info("%s: %s", kind, message)
        return event

    # -- the loop ----------------------------------------------------------------------------------
    def _run(self) -> None:
        run_paced(self.tick, self.plant.dt_s, self._stop, self.stats)

    def tick(self) -> None:
        """One control tick (also callable directly, without the thread, e.g. in tests).

        The one place where a tick's faults end: a diverging simulation is reset; any other exception
        is reported as a "fault" event with its reason, drops the force inputs and puts the arms into
        the safety stop, and the loop goes on ticking (a second fault in a row resets the simulation).
        """
        try:
            self._tick_once()
        except DivergenceError as exc:
            self.event("divergence", f"{exc}; the simulation was reset")
            self._reset()
            self._publish(force=True)
        except Exception as exc:  # nothing may end the loop thread
            self._on_fault(exc)
        else:
            self._faulted = False
        finally:
            self._tick += 1

    def _tick_once(self) -> None:
        took_commands = self._apply_commands()
        self._check_recorder()
        if self._paused and not self._step_pending:
            if took_commands:  # a drag or push given or released while paused shows as it will act, on
                # every rig (the pose stands, so nothing else changes the forces)
                if self.compare is not None:
                    self.compare.apply_forces()
                else:
                    self.rig.apply_forces()
            self._publish(force=self._tick % SNAPSHOT_EVERY_TICKS == 0)
            return
        stepped, self._step_pending = self._step_pending, False
        self._step_once()
        if stepped:
            self._publish(force=True)

    def _on_fault(self, exc: Exception) -> None:
        """A tick raised: report it, stop the forces, safety-stop the arms (reset after two in a row)."""
        log.error("fault in the control tick", exc_info=exc)
        again = self._faulted
        self._faulted = True
        reason = f"{type(exc).__name__}: {exc}"
        try:
            for rig in self.rigs:
                rig.forces.clear()
                rig.plant.clear_pushes()
            self._drag_peak_n.clear()
            if again:
                self.event("fault", f"{reason}; twice in a row: the simulation was reset")
                self._reset()
            else:
                for rig in self.rigs:
                    rig.safety_stop = True
                self.event("fault", f"{reason}; forces released, safety stop (gravity compensation and damping)")
            self._publish(force=True)
        except Exception:  # the handler itself failed: the next tick tries again
            log.exception("the fault handler failed")

    def _step_once(self) -> None:
        if self.compare is None:
            self.rig.step_into(self._table, 0)
        else:  # every rig in lockstep, the main one first (app.server.compare)
            self.compare.step()
        self.run_t_s += self.plant.dt_s
        if self.rig.events:  # the safety policy's stops and resumes
            for kind, message in self.rig.events:
                self.event(kind, message)
            self.rig.events.clear()
        if self.compare is not None:
            for kind, message in self.compare.events():
                self.event(kind, message)
        self._last_terms = self._terms
        self._record(self._terms)
        self._publish(force=False)

    # -- commands ----------------------------------------------------------------------------------
    def _apply_commands(self) -> bool:
        """Apply every queued command; whether there was any."""
        if not self._commands.queue:  # nothing queued (the usual tick): no lock, no exception
            return False
        while True:
            try:
                seq, cmd = self._commands.get_nowait()
            except queue.Empty:
                return True
            try:
                self._apply(seq, cmd)
            except BimanualCmpError as exc:  # a refused command never stops the loop
                self.results.add(CommandResult(seq, False, str(exc), reason="input"))
                self.event("command_error", f"{type(cmd).__name__}: {exc}")
            self._applied = seq

    def _apply(self, seq: int, cmd: Command) -> None:
        handler = self._handlers.get(type(cmd))
        if handler is None:
            raise InputError(f"unknown command {type(cmd).__name__}")
        handler(seq, cmd)

    def _on_switches(self, seq: int, cmd: SetSwitches) -> None:
        before = self.controller.config
        self.controller.set_config(replace(before, switches=cmd.switches))
        if cmd.switches != before.switches:
            self.event("switch", event_text.switches_message(before.switches, cmd.switches))

    def _on_gains(self, seq: int, cmd: SetGains) -> None:
        before = self.controller.config
        self.controller.set_config(replace(before, gains=cmd.gains))
        if cmd.gains != before.gains:
            self.event("gains", event_text.gains_message(before.gains, cmd.gains))

    def _on_translation(self, seq: int, cmd: SetTranslation) -> None:
        before = self.controller.config
        self.controller.set_config(replace(before, vft_translation=cmd.vft_translation))  # refuses unknown names
        if cmd.vft_translation != before.vft_translation:
            self.event("translation", event_text.translation_message(before.vft_translation, cmd.vft_translation))

    def _on_expected_torque(self, seq: int, cmd: SetExpectedTorque) -> None:
        before = self.controller.config
        self.controller.set_config(replace(before, expected_torque=cmd.expected_torque))  # refuses unknown modes
        if cmd.expected_torque != before.expected_torque:
            self.event("expected_torque", f"expected torque {before.expected_torque} -> {cmd.expected_torque}")

    def _on_handle_force(self, seq: int, cmd: SetHandleForce) -> None:
        arm = check_arm(cmd.arm)
        key: tuple[str, str] = (cmd.client, arm)
        if cmd.force_n is None:
            if self.forces.constant.pop(key, None) is not None:
                self._drag_ended(key, arm)
            return
        force = clamp_force(np.array(cmd.force_n), MAX_HANDLE_FORCE_N)
        if key not in self.forces.constant:
            self.event("drag", event_text.drag_message(arm, True))
        self.forces.constant[key] = force
        self._drag_peak_n[key] = max(self._drag_peak_n.get(key, 0.0), float(np.linalg.norm(force)))

    def _on_handle(self, seq: int, cmd: SetHandle) -> None:
        new = self.forces.set_spring(cmd.client, cmd.body, cmd.point_body_m, cmd.target_world_m, cmd.stiffness_n_per_m)
        if new:
            self.event("drag", event_text.drag_message(cmd.body, True))

    def _on_release_handle(self, seq: int, cmd: ReleaseHandle) -> None:
        key = (cmd.client, cmd.body)
        if self.forces.springs.pop(key, None) is not None:
            force = self.forces.spring_forces.pop(key, None)
            self.forces.spring_points.pop(key, None)
            peak = self._drag_peak_n.pop(key, None)
            self.event("drag", event_text.drag_message(cmd.body, False, peak if force is not None else None))

    def _on_release_client(self, seq: int, cmd: ReleaseClient) -> None:
        for key in [k for k in self.forces.constant if k[0] == cmd.client]:
            del self.forces.constant[key]
            self._drag_ended(key, key[1])
        for client, body in [k for k in self.forces.springs if k[0] == cmd.client]:
            self._on_release_handle(seq, ReleaseHandle(client, body))

    def _drag_ended(self, key: tuple[str, str], what: str) -> None:
        self.event("drag", event_text.drag_message(what, False, self._drag_peak_n.pop(key, None)))

    def _on_push(self, seq: int, cmd: ScriptedPush) -> None:
        for rig in self.rigs:  # the same push (an immutable profile) from the same tick on every rig
            rig.forces.scripted = (cmd.push, self.plant.t_s)
        p = cmd.push
        self.event("push", event_text.push_message(p.arm, p.unit(), p.peak_n, p.start_s, p.duration_s))

    def _on_load(self, seq: int, cmd: SetLoad) -> None:
        before = self.plant.load_kg()
        for rig in self.rigs:
            rig.plant.set_load(cmd.arm, cmd.kg)
        after = self.plant.load_kg()
        if after != before:
            self.event("load", f"payload {after[0]:g} kg left, {after[1]:g} kg right (the controller is not told)")

    def _on_cmp(self, seq: int, cmd: SetCmp) -> None:
        if cmd.reference.q_d.shape[1:] != (self.robot.n_q,) or cmd.reference.dt_s != self.plant.dt_s:
            raise InputError(f"the CMP {cmd.name!r} does not fit this robot's joints and time step")
        self.reference = cmd.reference
        self.cmp_name, self.cmp_load_kg = cmd.name, cmd.load_kg
        self._episode += 1
        self._drag_peak_n.clear()
        for rig in self.rigs:
            rig.play(True)
            rig.set_reference(cmd.reference)
        if self.compare is not None:
            self.compare.reset()
        self.event("cmp", f"running the CMP {cmd.name} (made for {cmd.load_kg:g} kg); the arms restart at its start")

    def _on_pause(self, seq: int, cmd: Pause) -> None:
        self._paused = cmd.paused

    def _on_step(self, seq: int, cmd: StepTick) -> None:
        if not self._paused:
            raise InputError("one control tick is stepped only while the simulation is paused")
        self._step_pending = True

    def _on_reset(self, seq: int, cmd: Reset) -> None:
        self._play(True)
        self._reset()
        self.event("reset", "reset to the start of the task; the trajectory plays")

    def _on_play(self, seq: int, cmd: PlayTrajectory) -> None:
        self._play(cmd.playing)

    def _play(self, playing: bool) -> None:
        for rig in self.rigs:
            rig.play(playing)

    def _on_history_joint(self, seq: int, cmd: SetHistoryJoint) -> None:
        if not (isinstance(cmd.joint, int) and 0 <= cmd.joint < self.robot.n_q):
            raise InputError(f"joint index must be in [0, {self.robot.n_q}), got {cmd.joint!r}")
        self._history_joint = cmd.joint

    def _start_recording(self, seq: int, cmd: StartRecording) -> None:
        """Open a run log off the loop thread (its files are created by the opener thread); the loop
        adopts it in _check_recorder. Until then commands_applied stays below seq."""
        if self._recorder is not None or self._opening is not None:
            detail = "a recording is already in progress; stop it first (one recording at a time)"
            self.results.add(CommandResult(seq, False, detail, reason="busy"))
            return
        if time.monotonic() - cmd.sent_monotonic > START_DEADLINE_S:
            self._refuse_late_start(seq)
            return
        meta = {
            "note": cmd.note,
            "load_kg": self.cmp_load_kg,
            "model_hash": self.robot.model_hash,
            "dt_s": self.plant.dt_s,
        }
        columns, limits = self._layout.columns, self.limits
        if self.compare is not None:  # every rig: the others' columns prefixed by their names
            columns = self.compare.columns(self._layout)
            meta["compare"] = self.compare.describe()
        future = self._opener.submit(lambda: RunRecorder(self.runs, columns, meta, cmd.decimation, limits))
        self._opening = (seq, cmd, future)

    def _refuse_late_start(self, seq: int) -> None:
        detail = f"the loop could not start the recording within {START_DEADLINE_S:g} s; nothing is recorded"
        self.results.add(CommandResult(seq, False, detail, reason="timeout"))
        self.event("recording_error", detail)

    def _adopt_recorder(self) -> None:
        """Take the run log the opener thread made (or its failure), once it is done."""
        assert self._opening is not None
        seq, cmd, future = self._opening
        if not future.done():
            return
        self._opening = None
        try:
            rec = future.result()
        except (OSError, StorageError) as exc:  # not writable, or too little free space
            detail = f"the run log cannot be created: {reason_of(exc) if isinstance(exc, OSError) else exc}"
            self.results.add(CommandResult(seq, False, detail, reason="storage"))
            self.event("recording_error", detail)
            return
        except BimanualCmpError as exc:
            self.results.add(CommandResult(seq, False, str(exc), reason="input"))
            return
        if time.monotonic() - cmd.sent_monotonic > START_DEADLINE_S:  # the caller gave up (or will): roll back
            rec.stop(ROLLED_BACK)
            self._closing.append(rec)
            self._refuse_late_start(seq)
            return
        self._recorder = rec
        self._recorder_seq = seq
        self._record_tick = 0
        self.results.add(CommandResult(seq, True, run_id=rec.run_id))
        self.event("recording", f"recording {rec.run_id}")

    def _roll_back_discarded(self) -> None:
        """Close each set-aside run log once its opener made it (a failed one left nothing to close)."""
        pending = []
        for future in self._discarding:
            if not future.done():
                pending.append(future)
            elif future.exception() is None:
                rec = future.result()
                rec.stop(ROLLED_BACK)
                self._closing.append(rec)
        self._discarding = pending

    def _cancel_start(self, seq: int, cmd: CancelStart) -> None:
        """Roll back a start whose caller was answered 503: the web side's wait and the loop's deadline
        race on a loaded machine, so the start may have been adopted just after the caller gave up."""
        if self._opening is not None and self._opening[0] == cmd.start_seq:
            # set aside: a start sent after this cancel (the caller's retry) is not refused as busy
            self._discarding.append(self._opening[2])
            self._opening = None
            self._refuse_late_start(cmd.start_seq)
        elif self._recorder is not None and self._recorder_seq == cmd.start_seq:
            run_id = self._recorder.run_id
            rows = self._end_recording(ROLLED_BACK)
            self.event("recording", f"rolled back {run_id} after {rows} rows: its start was answered 503")
        self.results.add(CommandResult(seq, True))

    def _stop_recording(self, seq: int, cmd: StopRecording) -> None:
        rec = self._recorder
        if rec is None or rec.run_id != cmd.run_id:
            self.results.add(CommandResult(seq, False, "that run is not being recorded", reason="not_recording"))
            return
        rows = self._end_recording("stopped")
        self.results.add(CommandResult(seq, True, run_id=cmd.run_id))
        self.event("recording", f"stopped {cmd.run_id} with {rows} rows")

    def _end_recording(self, reason: str) -> int:
        """Hand the open recording to its writer to finish (never waits); returns the rows it got."""
        rec = self._recorder
        assert rec is not None
        self._recorder = None
        rows = rec.stop(reason)
        self._closing.append(rec)
        return rows

    def _check_recorder(self) -> None:
        """Adopt a run log just opened; end a recording whose writer stopped by itself (an error or a
        cap); forget finished writers."""
        if self._opening is not None:
            self._adopt_recorder()
        if self._discarding:
            self._roll_back_discarded()
        rec = self._recorder
        if rec is not None and rec.ended is not None:
            self._end_recording(rec.ended)
            self.event("recording_error" if rec.error else "recording", f"{rec.run_id} ended: {rec.ended}")
        if self._closing and self._tick % 100 == 0:
            for r in self._closing:
                if r.failed_after_stop:
                    self.event("recording_error", f"{r.run_id} ended: {r.ended}")
            self._closing = [r for r in self._closing if not r.done]

    def _reset(self) -> None:
        self._episode += 1
        self._drag_peak_n.clear()
        for rig in self.rigs:
            rig.reset()
        if self.compare is not None:
            self.compare.reset()

    # -- outputs -----------------------------------------------------------------------------------
    def _record(self, terms: ControlTerms) -> None:
        rec = self._recorder
        if rec is None:
            return
        self._record_tick += 1
        if (self._record_tick - 1) % rec.decimation:
            return
        t_s = (self._record_tick - 1) * self.plant.dt_s
        values = self._layout.row(log_row(self.rig, self._episode, self._log_kin, terms, t_s).values())
        if self.compare is not None:
            values = np.concatenate([values, *self.compare.log_values(self._layout, self._episode, t_s)])
        rec.append(values)

    def _publish(self, force: bool) -> None:
        if self._tick % HISTORY_EVERY_TICKS == 0 and self._last_terms is not None:
            self._history.append(self.plant.t_s, self._last_terms, applied_forces(self.plant), self._history_joint)
            if self.compare is not None:
                self.compare.append_history(self.plant.t_s)
        if force or self._tick % SNAPSHOT_EVERY_TICKS == 0:
            snapshot = make_snapshot(self, self._last_terms)
            if self.compare is not None:
                snapshot = snapshot._replace(rigs=self.compare.states())
            self._snapshot = snapshot  # one assignment: the publishing thread never sees a half-made one

    # -- read by app.server.publishing -------------------------------------------------------------
    @property
    def ticks(self) -> int:
        return self._tick

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def episode(self) -> int:
        return self._episode

    @property
    def history_joint(self) -> int:
        return self._history_joint

    @property
    def recording_id(self) -> str | None:
        return self._recorder.run_id if self._recorder is not None else None

    @property
    def commands_applied(self) -> int:
        """The watermark of applied commands (held below a start whose run log is still being opened)."""
        return self._applied if self._opening is None else min(self._applied, self._opening[0] - 1)

    def metrics(self) -> dict[str, Any]:
        return metrics_of(self._snapshot, self.stats.summary())


class LoopSummaryLike(Protocol):
    def summary(self) -> dict[str, float]: ...


class SessionAPI(Protocol):
    """What the web layer uses of a session: LiveSession in-process, or SessionProcess (app.server.remote)."""

    robot: Robot
    runs: RunStore

    @property
    def stats(self) -> LoopSummaryLike: ...

    @property
    def running(self) -> bool: ...

    def health(self) -> LoopHealth: ...

    def submit(self, command: Command) -> int: ...

    def result(self, seq: int) -> CommandResult | None: ...

    def snapshot(self) -> Snapshot: ...

    def events_after(self, seq: int) -> list[Event]: ...

    def recent_events(self, n: int) -> list[Event]: ...

    def history(self) -> dict[str, list[Any]]: ...

    def metrics(self) -> dict[str, Any]: ...

    def stop(self, reason: str = "stopped") -> None: ...

    def restart(self) -> None: ...


def metrics_of(s: Snapshot, loop: dict[str, float]) -> dict[str, Any]:
    """The live metrics of a snapshot and the loop's timing summary (what /api/metrics serves)."""
    return {
        "sim_t_s": s.sim_t_s,
        "traj_t_s": s.traj_t_s,
        "e_abs_m": s.e_abs_m,
        "e_rel_m": s.e_rel_m,
        "e_rel_rot_rad": s.e_rel_rot_rad,
        "applied_n": [float(np.linalg.norm(f)) for f in s.applied_n],
        "estimated_n": [float(np.linalg.norm(f)) for f in s.estimated_n],
        "safety_stop": s.safety_stop,
        "paused": s.paused,
        "playing": s.playing,
        "recording": s.recording,
        "loop": loop,
        "rigs": s.rigs,
    }
