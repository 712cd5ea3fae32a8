"""The live session in a process of its own, behind the same interface as LiveSession.

In one process the 1 kHz loop shares Python's interpreter lock with the web threads (uvicorn, viser's
serialisation for every browser), and under load it falls behind. Here the loop runs in a child process
(one core of its own); this proxy in the server process forwards commands through a queue and keeps
the latest snapshot, loop timing, events and history that the child publishes at the scene rate.
Readers (the API, the scene) use it exactly like a LiveSession.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing as mp
import queue
import threading
import time
from pathlib import Path
from typing import Any

from app.errors import InputError
from app.robot import Robot, RobotConfig
from app.server.runlog import RunStore
from app.server.session import Command, SequencedSender, Snapshot, metrics_of

PUBLISH_S = 1.0 / 60.0
HISTORY_EVERY = 6  # publications (10 Hz)


class _Stop:
    """Tells the child to stop its loop (and close a recording)."""


class _HistoryJoint:
    def __init__(self, joint: int) -> None:
        self.joint = joint


def _child(cmp_path: str, runs_folder: str, load_kg: float, redundant: bool, commands: Any, out: Any) -> None:
    """The child process: load the CMP, run a LiveSession, publish its state, obey commands."""
    from app.cmp import CMP
    from app.server.session import LiveSession

    robot = Robot(RobotConfig(redundant=redundant, load_kg=load_kg))
    cmp = CMP.load(cmp_path, expected_model_hash=robot.model_hash)
    session = LiveSession(robot, cmp, RunStore(Path(runs_folder)))
    session.start()
    out.put(("ready", None))
    parent = mp.parent_process()
    sent_events = 0
    n = 0
    try:
        while True:
            if parent is not None and not parent.is_alive():
                return  # the server died (even by SIGKILL): do not outlive it
            deadline = time.monotonic() + PUBLISH_S
            while (left := deadline - time.monotonic()) > 0:
                try:
                    cmd = commands.get(timeout=left)
                except queue.Empty:
                    break
                if isinstance(cmd, _Stop):
                    return
                if isinstance(cmd, _HistoryJoint):
                    session.history_joint = cmd.joint
                    continue
                with contextlib.suppress(InputError):
                    session.submit(cmd)
            events = list(session.events)
            new_events = events[sent_events:] if len(events) >= sent_events else events
            sent_events = len(events)
            history = session.history() if n % HISTORY_EVERY == 0 else None
            with contextlib.suppress(queue.Full):
                out.put_nowait(("state", (session.snapshot(), session.stats.summary(), new_events, history)))
            n += 1
    finally:
        session.stop()
        out.put(("stopped", None))


class _Stats:
    """LoopStats' read side, from the child's summaries."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}
        self.ticks = 0

    def summary(self) -> dict[str, float]:
        return dict(self.last)


class SessionProcess:
    """A LiveSession running in a child process; same read/submit interface."""

    def __init__(self, robot: Robot, cmp_path: Path, runs: RunStore) -> None:
        self.robot = robot
        self.runs = runs
        self._cmp_path = cmp_path
        ctx = mp.get_context("spawn")  # no fork of a threaded server
        self._commands: Any = ctx.Queue(maxsize=10_000)
        self._out: Any = ctx.Queue(maxsize=120)
        self._proc = ctx.Process(
            target=_child,
            args=(
                str(cmp_path),
                str(runs.folder),
                robot.config.load_kg,
                robot.config.redundant,
                self._commands,
                self._out,
            ),
            name="control-loop",
            daemon=True,
        )
        self._snapshot: Snapshot | None = None
        self._history: dict[str, list[Any]] = {}
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=200)
        self.stats = _Stats()
        self._history_joint = 0
        self._sender = SequencedSender(self._commands)
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped = threading.Event()

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, timeout_s: float = 120.0) -> None:
        """Start the child and wait until its loop runs and the first state arrived."""
        self._proc.start()
        self._reader = threading.Thread(target=self._read, name="session-reader", daemon=True)
        self._reader.start()
        if not self._ready.wait(timeout_s) or self._snapshot is None:
            self.stop()
            raise RuntimeError(f"the control process did not start within {timeout_s:.0f} s")

    def stop(self) -> None:
        if self._proc.is_alive():
            with contextlib.suppress(Exception):
                self._commands.put(_Stop(), timeout=1.0)
            self._stopped.wait(10.0)
            self._proc.join(timeout=10.0)
            if self._proc.is_alive():
                self._proc.kill()

    @property
    def running(self) -> bool:
        return self._proc.is_alive() and not self._stopped.is_set()

    def _read(self) -> None:
        while True:
            try:
                kind, payload = self._out.get(timeout=1.0)
            except queue.Empty:
                if not self._proc.is_alive():
                    self._stopped.set()
                    return
                continue
            except (EOFError, OSError):
                self._stopped.set()
                return
            if kind == "state":
                snapshot, loop, events, history = payload
                self._snapshot = snapshot
                self.stats.last = loop
                self.stats.ticks = int(loop.get("ticks", 0))
                self.events.extend(events)
                if history is not None:
                    self._history = history
                self._ready.set()
            elif kind == "stopped":
                self._stopped.set()
                return

    # -- the LiveSession interface -----------------------------------------------------------------
    def submit(self, command: Command) -> int:
        """Forward a command to the child; returns its sequence number (see LiveSession.submit)."""
        return self._sender.send(command)

    def snapshot(self) -> Snapshot:
        if self._snapshot is None:
            raise RuntimeError("the control process has not published a state yet")
        return self._snapshot

    def history(self) -> dict[str, list[Any]]:
        return self._history

    def metrics(self) -> dict[str, Any]:
        return metrics_of(self.snapshot(), self.stats.summary())

    @property
    def history_joint(self) -> int:
        return self._history_joint

    @history_joint.setter
    def history_joint(self, joint: int) -> None:
        if not 0 <= joint < self.robot.n_q:
            raise InputError(f"joint index must be in [0, {self.robot.n_q}), got {joint}")
        self._history_joint = joint
        self._commands.put_nowait(_HistoryJoint(joint))
