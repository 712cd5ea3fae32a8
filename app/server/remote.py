"""The live session in a supervised process of its own, behind the same interface as LiveSession.

In one process the 1 kHz loop shares Python's interpreter lock with the web threads (uvicorn, viser's
serialisation for every browser), and under load it falls behind. Here the loop runs in a child process;
this proxy in the server process forwards numbered commands through a queue and keeps the latest
snapshot, loop timing, events, command results and history that the child publishes at the scene rate.
Readers (the API, the scene) use it exactly like a LiveSession.

Supervision: one thread of the server spawns the child, reads what it publishes and watches the
loop's own tick counter (a :class:`~app.server.protocol.TickBeat` in shared memory, written by the loop
thread at every tick; health's tick age comes from it too). The child is killed if need be and started
again, with its CMP loaded from the file again, when it dies, when its loop thread stops ticking for
:data:`TICK_HUNG_S` while the process itself still runs (it keeps publishing), or when nothing at all
ticks for :data:`HUNG_S`; an event says so and a recording it had open is marked interrupted. At most
:data:`MAX_RESTARTS` restarts within :data:`RESTART_WINDOW_S`; beyond that the loop stays down, health
says so in words, and :meth:`SessionProcess.restart` (``POST /api/control {"action": "restart"}``)
starts it again.

Commands survive a restart: a command the API answered as queued (202) but the dead child had not
applied yet is sent to the next child, in order, before anything new. Once only: a command still not
applied when that child dies too (it may be what kills it) is dropped, with a ``command_dropped`` event.

Compare mode is switched inside the running child (:meth:`SessionProcess.switch_compare`, ``POST
/api/control {"action": "compare"}``, a :class:`SwitchRigs` on its queue): it stops its LiveSession
(closing a recording with the switch as its reason, so the log is complete) and starts another with
the new rigs on the same robot, CMP and reference, with the main rig's controller settings and the
payload, from where the run's time was. That takes milliseconds: a new process would import, build
and load everything again (tens of seconds on a loaded machine). The supervisor's spec follows the
switch (the rigs, the settings carried), so a child started again after a death runs the new rigs.

The child never outlives the server: the kernel sends it SIGTERM when the supervising thread dies
(``PR_SET_PDEATHSIG``; SIGKILL of the server included), it also checks its parent pid at every
publication, and it never waits on its output pipe (``cancel_join_thread``, ``put_nowait``), so a full
pipe nobody reads cannot keep it alive.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from app.cmp import CMP
from app.control import ControllerConfig, reference_from_cmp
from app.errors import InputError
from app.robot import ARMS, Robot, RobotConfig
from app.server.compare import RigSpec, describe_rigs
from app.server.lineage import die_with_parent
from app.server.pacing import SUMMARY_KEYS, freeze_long_lived
from app.server.protocol import (
    Command,
    CommandResult,
    Event,
    LoopHealth,
    Published,
    SequencedSender,
    Snapshot,
    StopLoop,
    TickBeat,
    loop_health,
)
from app.server.publishing import HistoryRows, history_series_of
from app.server.runlog import RunLimits, RunStore
from app.server.session import EventLog, LiveSession, ResultLog, metrics_of

PUBLISH_S = 1.0 / 60.0
HISTORY_EVERY = 6  # publications (10 Hz)
#: A child whose loop has not ticked for this long (after its first tick) is killed and restarted [s],
#: whatever else it does: the whole process is stuck.
HUNG_S = 5.0
#: A loop thread that has not ticked for this long while its process keeps publishing (so the process
#: gets the CPU: the machine is not starving it) is dead or hung: the child is restarted [s]. Not less:
#: on a loaded 2-core machine (a browser rendering in software beside two test workers) the loop thread
#: of a healthy child was seen to miss the CPU for 0.5 s while its publishing thread ran.
TICK_HUNG_S = 2.0
#: Publications seen without a new tick before TICK_HUNG_S counts (1 s of publishing at 60 Hz).
PUBLISHED_WITHOUT_TICK = 60
MAX_RESTARTS = 3
RESTART_WINDOW_S = 60.0
#: The loop process asks for this niceness (a higher priority than normal processes, and than the -8
#: Chromium gives its own browser and GPU processes when it may). Only granted with CAP_SYS_NICE (or a
#: raised RLIMIT_NICE); otherwise it keeps the normal priority, and the web side still runs nicer than
#: it (app.server.app.WEB_NICE).
LOOP_NICE = -10

log = logging.getLogger(__name__)


class SignalFlag:
    """A flag a signal handler sets: one attribute, no lock. (threading.Event.set takes a lock, and a
    SIGTERM that came while the handler's own Event.set held it blocked the handler, and with it the main
    thread, for good: a loop process outlived its killed server.)"""

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set


#: Set in the child by SIGTERM (its parent died, or someone asked it to end); the publishing loop
#: checks it at least every PUBLISH_S. A flag, not an exception: it must not cut a shutdown short.
_terminate = SignalFlag()


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _terminate.set()


@dataclass(frozen=True)
class LoopSpec:
    """What the loop process needs to start (picklable: it crosses into the child).

    cmp, cmp_name: the CMP the loop runs and its name (the CMP itself, not its file: a data folder deleted
    or a file damaged while the server runs cannot keep a dead loop from starting again); runs_folder:
    where recordings go; load_kg, redundant: the plant's
    RobotConfig; limits: the recording limits; parent_pid: the server process, whose death ends the loop;
    run_t0_s: where the run's monotonic time goes on from (the last one a dead child published);
    compare: compare mode's rigs (app.server.compare), empty for one rig;
    config: the main rig's controller settings (None: the defaults; in compare mode its switches are
        the first rig's variant, see LiveSession); payload_kg: the plant's payload per arm (left, right)
        [kg] on every rig (None: the model's). Both carry a user's settings across a switch of compare
        mode into a child started again; switched: the switches of compare mode made so far.
    """

    cmp: CMP
    cmp_name: str
    runs_folder: str
    load_kg: float
    redundant: bool
    limits: RunLimits
    parent_pid: int
    run_t0_s: float = 0.0
    compare: tuple[RigSpec, ...] = ()
    config: ControllerConfig | None = None
    payload_kg: tuple[float, float] | None = None
    switched: int = 0


@dataclass(frozen=True)
class SwitchRigs:
    """Tells the loop process to run other rigs (see the module docstring): the number of this switch
    (its publications carry it from then on), compare mode's rigs (empty: one rig) and why the recording
    in progress, if any, ends."""

    number: int
    compare: tuple[RigSpec, ...]
    reason: str


def _child(spec: LoopSpec, commands: Any, out: Any, beat: Any, gate: Any) -> None:
    """The child process: load the CMP, run a LiveSession, publish its state, obey commands; the loop
    writes its ticks into beat (shared memory, see TickBeat). gate: see SessionProcess."""
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the server stops us
    out.cancel_join_thread()  # exiting never waits for the pipe to drain
    if die_with_parent(spec.parent_pid):
        _serve_loop(spec, commands, out, beat, gate)
    os._exit(0)  # skip multiprocessing's exit handlers: nothing may block the exit


def _serve_loop(spec: LoopSpec, commands: Any, out: Any, beat: Any, gate: Any = None) -> None:
    raise_priority()
    parent_pid, limits = spec.parent_pid, spec.limits
    robot = Robot(RobotConfig(redundant=spec.redundant, load_kg=spec.load_kg))
    cmp = spec.cmp
    runs = RunStore(Path(spec.runs_folder), limits)
    # the reference needs only the kinematics and the pseudo-inverse, which the server waited for before it
    # launched this process: built now, while the gate may still be closed
    reference = reference_from_cmp(robot, cmp)
    freeze_long_lived()  # the modules, models and reference: the long collection, before the gate opens
    # the rigs' first tick loads the compiled law from numba's cache: on a first start, not before the
    # server's compilation has put it there (else this process would compile it a second time beside it)
    while gate is not None and not gate.wait(PUBLISH_S):
        if os.getppid() != parent_pid or _terminate.is_set():
            return
    session = LiveSession(
        robot,
        cmp,
        runs,
        reference=reference,
        limits=limits,
        beat=TickBeat(beat),
        cmp_name=spec.cmp_name,
        run_t0_s=spec.run_t0_s,
        compare=spec.compare,
        config=spec.config,
    )
    if spec.payload_kg is not None:
        set_payload(session, spec.payload_kg)
    freeze_long_lived()  # and the session's objects (a short collection: the rest is frozen already)
    session.start()
    sent_event = sent_result = 0
    n = 0
    reason = "stopped"
    switched = spec.switched
    unsent: tuple[list[Event], list[CommandResult]] = ([], [])  # a stopped session's last events and results
    try:
        while True:
            if os.getppid() != parent_pid or _terminate.is_set():
                orphan = os.getppid() != parent_pid
                reason = "the server process died" if orphan else "SIGTERM (the server died or ended it)"
                return
            deadline = time.monotonic() + PUBLISH_S
            while (left := deadline - time.monotonic()) > 0:
                try:
                    item = commands.get(timeout=left)
                except queue.Empty:
                    break
                if isinstance(item, StopLoop):
                    return
                if isinstance(item, SwitchRigs):
                    unsent = (session.events_after(sent_event), session.results.after(sent_result))
                    session = switch_rigs(session, item, runs, limits, TickBeat(beat))
                    switched, sent_event, sent_result, n = item.number, 0, 0, 0
                    break  # publish the new rigs (and their history) at once
                seq, cmd = item
                with contextlib.suppress(InputError):  # a full queue: answered as refused
                    session.forward(seq, cmd)
            events = session.events_after(sent_event)
            results = session.results.after(sent_result)
            history = session.history_rows() if n % HISTORY_EVERY == 0 else None
            message = Published(
                session.snapshot(),
                session.stats.summary(),
                unsent[0] + events,
                unsent[1] + results,
                history,
                switched,
            )
            try:
                out.put_nowait(message)
            except queue.Full:
                pass  # nobody reads: the events and results are sent with the next publication
            else:
                sent_event = events[-1].seq if events else sent_event
                sent_result = results[-1].seq if results else sent_result
                unsent = ([], [])
            n += 1
    finally:
        session.stop(reason)


def set_payload(session: LiveSession, payload_kg: tuple[float, float]) -> None:
    """Put the payload per arm (left, right) [kg] on every rig of a session whose loop has not started."""
    for rig in session.rigs:
        for arm, kg, now in zip(ARMS, payload_kg, rig.plant.load_kg(), strict=True):
            if kg != now:
                rig.plant.set_load(arm, kg)


def switch_rigs(old: LiveSession, cmd: SwitchRigs, runs: RunStore, limits: RunLimits, beat: TickBeat) -> LiveSession:
    """Stop a session (closing its recording with cmd.reason) and start one with cmd's rigs on the same
    robot, CMP and reference, with the old main rig's controller settings and payload, from the old run
    time. Called by the loop process's publishing thread, never by the loop."""
    old.stop(cmd.reason)
    new = LiveSession(
        old.robot,
        old.cmp,
        runs,
        config=old.controller.config,
        reference=old.reference,
        limits=limits,
        beat=beat,
        cmp_name=old.cmp_name,
        run_t0_s=old.run_t_s,
        compare=cmd.compare,
    )
    new.cmp_load_kg = old.cmp_load_kg  # the CMP running (a SetCmp may have changed it) was made for it
    set_payload(new, old.plant.load_kg())
    freeze_long_lived(thaw_first=True)  # no loop ticks between the two sessions
    new.start()
    new.take_over_commands(old)  # what the old loop had queued but not applied runs on the new rigs
    return new


def raise_priority() -> None:
    """Ask for LOOP_NICE for this thread and the threads it starts (the 1 kHz loop among them)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOOP_NICE)
    except OSError as exc:  # not permitted: the normal priority
        log.info("the loop process keeps the normal priority (%s)", exc.strerror)


def _pump(out: Any, inbox: queue.Queue[Any], gone: threading.Event) -> None:
    """Move a child's publications from its pipe to inbox until gone is set (or the pipe fails: the
    exception is passed on)."""
    while not gone.is_set():
        try:
            message = out.get(timeout=0.1)
        except queue.Empty:
            continue
        except BaseException as exc:  # a broken pipe, or a message that does not unpickle
            with contextlib.suppress(queue.Full):
                inbox.put(exc, timeout=1.0)
            return
        while not gone.is_set():
            try:
                inbox.put(message, timeout=0.1)
                break
            except queue.Full:
                continue


class _Stats:
    """LoopStats' read side, from the child's summaries."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}

    def summary(self) -> dict[str, float]:
        """The child's last summary; zeros until its first publication (a loop that has not ticked yet)."""
        return dict.fromkeys(SUMMARY_KEYS, 0.0) | self.last


class SessionProcess:
    """A LiveSession running in a supervised child process; same read/submit interface.

    Args:
        robot: the model (the child builds its own from the same config).
        cmp_path: the CMP file, read once, here: the child gets the CMP itself, at every restart too (see
            carry_cmp).
        runs: the runs folder (the child writes, this side marks interrupted runs).
        limits: recording limits passed to the child.
        compare: compare mode's rigs (app.server.compare), empty for one rig.
        gate: a multiprocessing Event of the spawn context, or None. The child imports, builds its robot,
            loads the CMP and builds its reference at once, but builds its rigs (whose first tick loads the
            compiled law) only once the gate is set: so on a first start the server launches it while the law
            still compiles (app.warmup) and sets the gate when that ended, and the child's start overlaps the
            compilation.
    """

    def __init__(
        self,
        robot: Robot,
        cmp_path: Path,
        runs: RunStore,
        limits: RunLimits | None = None,
        compare: tuple[RigSpec, ...] = (),
        gate: Any = None,
    ) -> None:
        self.robot = robot
        self._gate = gate
        self.runs = runs
        self.limits = limits or runs.limits
        # (name, CMP) every child starts with, checked here once (raises StorageError, ModelMismatchError);
        # replaced whole by carry_cmp, so a child spawned meanwhile gets one or the other, never a mix
        self._cmp = (cmp_path.stem, CMP.load(cmp_path, expected_model_hash=robot.model_hash))
        self.compare = tuple(compare)
        self._ctx = mp.get_context("spawn")  # no fork of a threaded server
        self._snapshot: Snapshot | None = None
        # the last published history rows, and the lists made of them at the first read after they came
        self._history: tuple[HistoryRows | None, dict[str, list[Any]] | None] = (None, {})
        self._history_lock = threading.Lock()
        self.events = EventLog()
        self.results = ResultLog()
        self.stats = _Stats()
        self._sender = SequencedSender(None)
        # commands sent but not yet applied by the child (seq -> command), resent to the next child once
        self._unapplied: dict[int, Command] = {}
        self._resent: set[int] = set()
        self._send_lock = threading.Lock()  # a submit and a restart's resending never interleave
        self._proc: Any = None
        self._last_publish = 0.0
        self._supervisor: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopping = threading.Event()
        self._restarts: list[float] = []
        self._failed: str | None = None
        self._restarting = False
        self._published = False
        self._beat = TickBeat()
        self._published_without_tick = 0
        self._last_seen_ticks = 0
        self._restart_lock = threading.Lock()
        self.restart_count = 0
        self._config: ControllerConfig | None = None  # carried into the next child (switch_compare)
        self._payload_kg: tuple[float, float] | None = None
        self._commands: Any = None  # the running child's command queue
        self._switches = 0  # switches of compare mode asked for
        self._published_switch = 0  # the switches the running child has made (its publications say)
        self._switch_lock = threading.Lock()  # one switch of compare mode at a time
        #: a switch of compare mode under way: (its number, what health says meanwhile)
        self._switch: tuple[int, str] | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, timeout_s: float = 120.0) -> None:
        """Start the supervisor (it spawns the child) and wait until the first state arrived."""
        self.launch()
        self.wait_started(timeout_s)

    def launch(self) -> None:
        """Start the supervisor (it spawns the child), without waiting for the child's first state."""
        self._supervisor = threading.Thread(target=self._supervise, name="session-supervisor", daemon=True)
        self._supervisor.start()

    def wait_started(self, timeout_s: float = 120.0) -> None:
        """Wait until the child's first state arrived (after launch; its gate set, if it has one).

        Raises:
            RuntimeError: it did not within timeout_s (the session is stopped then).
        """
        if not self._ready.wait(timeout_s) or self._snapshot is None:
            self.stop()
            raise RuntimeError(f"the control process did not start within {timeout_s:.0f} s")

    def stop(self, reason: str = "stopped") -> None:
        """Stop the child (closing its recording) and the supervisor."""
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=20.0)

    def restart(self) -> None:
        """Recover the loop without restarting the server: after the supervisor gave up, start it again
        (with a fresh restart budget); while a child runs, kill it so that it is started again."""
        with self._restart_lock:
            if self._stopping.is_set():
                return
            self._restarts.clear()
            sim_t = self._snapshot.run_t_s if self._snapshot is not None else 0.0
            if self._supervisor is not None and self._supervisor.is_alive() and self._failed is None:
                proc, count = self._proc, self.restart_count
                if proc is not None and proc.is_alive():
                    self.events.add(sim_t, "loop_restart", "the control loop is restarted on request")
                    proc.kill()
                    deadline = time.monotonic() + 10.0  # until the supervisor has seen it die
                    while self.restart_count == count and self._failed is None and time.monotonic() < deadline:
                        time.sleep(0.01)
                return
            self._failed = None
            self._restarting = True
            self.events.add(sim_t, "loop_restart", "the control loop is started again on request")
            self._supervisor = threading.Thread(target=self._supervise, name="session-supervisor", daemon=True)
            self._supervisor.start()

    def switch_compare(
        self,
        compare: tuple[RigSpec, ...],
        config: ControllerConfig | None = None,
        payload_kg: tuple[float, float] | None = None,
        timeout_s: float = 60.0,
    ) -> bool:
        """Run the loop with other rigs: compare mode's (the main one first), or one rig for ``()``.

        The running child switches (SwitchRigs: a recording in progress is stopped first, the switch
        its reason). A child started again later runs these rigs too, with the controller settings
        config (the main rig's) and the payload per arm [kg], both as they were at the switch, and the
        CMP it last ran (carry_cmp). Waits until the child published the new rigs' first
        state (at most timeout_s [s]); health says "restarting" meanwhile.

        Returns:
            Whether the new rigs were published within timeout_s (if not, health says why).

        Raises:
            InputError: another switch is under way. RuntimeError: no loop runs to be switched (health's
                reason in the message).
        """
        if not self._switch_lock.acquire(blocking=False):
            raise InputError("compare mode is being switched already; try again when that is done")
        try:
            with self._restart_lock:
                proc, commands = self._proc, self._commands
                alive = proc is not None and proc.is_alive() and self._supervisor is not None
                if self._stopping.is_set() or self._failed is not None or not alive or self._restarting:
                    raise RuntimeError(self.health().reason or "the control loop is not running")
                self._switches += 1
                target = self._switches
                self.compare, self._config, self._payload_kg = tuple(compare), config, payload_kg
                rigs = describe_rigs(self.compare)
                why = f"compare mode is switched: the control loop runs {rigs} from the task's start"
                self._switch = (target, why)
                sim_t = self._snapshot.run_t_s if self._snapshot is not None else 0.0
                self.events.add(sim_t, "compare", why)
                try:
                    commands.put(SwitchRigs(target, self.compare, f"stopped: {why}"), timeout=1.0)
                except (queue.Full, OSError, ValueError):
                    proc.kill()  # it does not read its queue: it is started again, with the new rigs
            deadline = time.monotonic() + timeout_s
            while self._published_switch < target and self._failed is None and time.monotonic() < deadline:
                time.sleep(0.005)
            return self._published_switch >= target
        finally:
            self._switch_lock.release()

    def carry_cmp(self, name: str, cmp: CMP) -> None:
        """The CMP a child started again runs from now on: the one a SetCmp just sent it (name and CMP)."""
        with self._restart_lock:
            self._cmp = (name, cmp)

    @property
    def pid(self) -> int | None:
        """The child's process id (None before it started)."""
        return None if self._proc is None else int(self._proc.pid)

    @property
    def running(self) -> bool:
        return self.health().ready

    def health(self) -> LoopHealth:
        if self._failed is not None:
            return LoopHealth(False, "failed", self._failed, None)
        if self._switch is not None:
            return LoopHealth(False, "restarting", self._switch[1], None)
        alive = self._proc is not None and self._proc.is_alive()
        if self._restarting or (alive and not self._published):
            return LoopHealth(False, "restarting", "the control loop died and is being restarted", None)
        return loop_health(alive, self._beat.last_monotonic, time.monotonic())  # the loop's own word

    # -- supervision -------------------------------------------------------------------------------
    def _spawn(self) -> tuple[Any, Any, Any]:
        commands: Any = self._ctx.Queue(maxsize=10_000)
        out: Any = self._ctx.Queue(maxsize=120)
        beat = self._ctx.RawArray("d", 2)
        cmp_name, cmp = self._cmp
        proc = self._ctx.Process(
            target=_child,
            args=(
                LoopSpec(
                    cmp,
                    cmp_name,
                    str(self.runs.folder),
                    self.robot.config.load_kg,
                    self.robot.config.redundant,
                    self.limits,
                    os.getpid(),
                    self._snapshot.run_t_s if self._snapshot is not None else 0.0,
                    self.compare,
                    self._config,
                    self._payload_kg,
                    self._switches,
                ),
                commands,
                out,
                beat,
                self._gate,
            ),
            name="control-loop",
            daemon=True,
        )
        proc.start()
        self._commands = commands
        self._beat = TickBeat(beat)
        self._published_without_tick = self._last_seen_ticks = 0
        with self._send_lock:
            self._resend_unapplied(commands)
            self._sender.target = commands
        return proc, commands, out

    def _resend_unapplied(self, commands: Any) -> None:
        """Queue for a new child the commands its predecessor took but never applied (see the module);
        a command resent once already is dropped with an event instead."""
        sim_t = self._snapshot.run_t_s if self._snapshot is not None else 0.0
        for seq in sorted(self._unapplied):
            command = self._unapplied[seq]
            if seq in self._resent:
                del self._unapplied[seq]
                self.events.add(
                    sim_t,
                    "command_dropped",
                    f"{type(command).__name__} (command {seq}) was not applied by two loops in a row: dropped; "
                    "send it again",
                )
                continue
            try:
                commands.put_nowait((seq, command))
            except queue.Full:  # 10 000 commands pending: not plausible; the rest are dropped
                detail = f"{type(command).__name__} (command {seq}): the queue is full"
                self.events.add(sim_t, "command_dropped", detail)
                del self._unapplied[seq]
                continue
            self._resent.add(seq)

    def _supervise(self) -> None:
        """Spawn, read, watch, restart (the thread the child's PR_SET_PDEATHSIG is tied to)."""
        while not self._stopping.is_set():
            self._published = False
            self.stats.last = {}
            proc, commands, out = self._spawn()
            self._proc = proc
            cause = self._read_until_gone(proc, out)
            if cause is None:  # asked to stop
                self._shutdown(proc, commands)
                return
            self._restarting = True
            self._sender.target = None  # nothing more for the dead child's queue (submit refuses meanwhile)
            self._after_death(proc, cause)
            if self._failed is not None:
                return

    def _read_until_gone(self, proc: Any, out: Any) -> str | None:
        """Take publications until the child dies or hangs (returns the cause) or we stop (None).

        The pipe is read by a thread of its own: a child killed in the middle of writing a message
        leaves that read waiting for the rest for good (this process holds the pipe's other end too),
        and only that thread waits then, never the supervisor. It is a daemon, one per dead child.
        """
        inbox: queue.Queue[Any] = queue.Queue(maxsize=240)
        gone = threading.Event()
        threading.Thread(target=_pump, args=(out, inbox, gone), name="session-reader", daemon=True).start()
        try:
            while not self._stopping.is_set():
                hung = self._hung()
                if hung is not None:
                    proc.kill()
                    proc.join(timeout=5.0)
                    return f"{hung} and was killed"
                try:
                    message = inbox.get(timeout=0.1)
                except queue.Empty:
                    if not proc.is_alive():
                        return f"it exited with code {proc.exitcode}"
                    continue
                if isinstance(message, BaseException):
                    proc.kill()
                    proc.join(timeout=5.0)
                    return f"its publications could not be read ({type(message).__name__}: {message})"
                self._take(message)
            return None
        finally:
            gone.set()

    def _hung(self) -> str | None:
        """Why the child's loop counts as hung (None: it ticks), from its TickBeat (see the module docstring)."""
        last = self._beat.last_monotonic
        if last == 0.0:
            return None  # not ticking yet: loading, warming up
        age = time.monotonic() - last
        if age > HUNG_S:
            return f"its loop has not ticked for {age:.1f} s"
        if age > TICK_HUNG_S and self._published_without_tick >= PUBLISHED_WITHOUT_TICK:
            return f"its loop thread stopped ticking ({age:.1f} s) while the process ran"
        return None

    def _take(self, message: Published) -> None:
        ticks = self._beat.ticks
        self._published_without_tick = 0 if ticks != self._last_seen_ticks else self._published_without_tick + 1
        self._last_seen_ticks = ticks
        self._snapshot = message.snapshot
        applied = message.snapshot.commands_applied
        if self._unapplied and min(self._unapplied) <= applied:
            with self._send_lock:
                for seq in [q for q in self._unapplied if q <= applied]:
                    del self._unapplied[seq]
                    self._resent.discard(seq)
        self.stats.last = message.loop
        self._published = True
        self._restarting = False
        self._published_switch = message.switched
        if self._switch is not None and message.switched >= self._switch[0]:
            self._switch = None  # the new rigs run
        self._last_publish = time.monotonic()
        for e in message.events:
            self.events.add(e.sim_t_s, e.kind, e.message, t_wall=e.t_wall)
        for r in message.results:
            self.results.add(r)
        if message.history is not None:
            with self._history_lock:
                self._history = (message.history, None)
        self._ready.set()

    def _after_death(self, proc: Any, cause: str) -> None:
        snap = self._snapshot
        sim_t = snap.run_t_s if snap is not None else 0.0
        log.warning("the control loop process died: %s", cause)
        if snap is not None and snap.recording is not None:
            self.runs.mark_interrupted(snap.recording, f"the control loop process died ({cause})")
            self.events.add(sim_t, "recording_error", f"{snap.recording} ended: the control loop process died")
        now = time.monotonic()
        self._restarts = [t for t in self._restarts if now - t < RESTART_WINDOW_S] + [now]
        if len(self._restarts) > MAX_RESTARTS:
            self._failed = (
                f"the control loop died {len(self._restarts)} times within {RESTART_WINDOW_S:g} s "
                f"(last: {cause}); it is not restarted again by itself: "
                'POST /api/control {"action": "restart"} starts it again'
            )
            self.events.add(sim_t, "loop_failed", self._failed)
            log.error("%s", self._failed)
            return
        self.restart_count += 1
        self.events.add(sim_t, "loop_restart", f"the control loop died ({cause}); restarting it with its CMP")

    def _shutdown(self, proc: Any, commands: Any) -> None:
        if proc.is_alive():
            if self._published:
                with contextlib.suppress(queue.Full, OSError, ValueError):
                    commands.put(StopLoop(), timeout=1.0)
            else:  # still loading, or waiting at its gate: it reads no command yet, and SIGTERM ends it as well
                proc.terminate()
            proc.join(timeout=10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5.0)

    # -- the LiveSession interface -----------------------------------------------------------------
    def submit(self, command: Command) -> int:
        """Forward a command to the child; returns its sequence number (see LiveSession.submit).

        Raises:
            InputError: the queue is full, or there is no child (it is being restarted).
        """
        with self._send_lock:
            seq = self._sender.send(command)
            self._unapplied[seq] = command
        return seq

    def result(self, seq: int) -> CommandResult | None:
        return self.results.get(seq)

    def snapshot(self) -> Snapshot:
        if self._snapshot is None:
            raise RuntimeError("the control process has not published a state yet")
        return self._snapshot

    def events_after(self, seq: int) -> list[Event]:
        return self.events.after(seq)

    def recent_events(self, n: int) -> list[Event]:
        return self.events.recent(n)

    def history(self) -> dict[str, list[Any]]:
        """The plots' history by field (history_series_of the last rows published, made once per rows)."""
        rows, series = self._history
        if series is None and rows is not None:
            series = history_series_of(rows)
            with self._history_lock:
                if self._history[0] is rows:
                    self._history = (rows, series)
        return series if series is not None else {}

    def metrics(self) -> dict[str, Any]:
        return metrics_of(self.snapshot(), self.stats.summary())
