"""Pacing the live loop to the wall clock, and its timing as measured in the loop.

One tick per physics step: a tick that is due runs at once, a loop that fell behind catches up tick
after tick, and one more than MAX_LAG_S behind gives up catching up and re-anchors its clock (an
overrun). After every tick the loop writes its count and time into its TickBeat, the word health and
the supervisor go by.
"""

from __future__ import annotations

import collections
import gc
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.server.protocol import TickBeat

#: The interpreter's GIL switch interval while a loop runs [s] (Python's default is 5 ms): the 1 kHz
#: thread gets the interpreter back within its tick while the web threads are busy.
GIL_SWITCH_INTERVAL_S = 0.0005
#: Beyond this lag [s] the loop stops trying to catch up and re-anchors its clock.
MAX_LAG_S = 0.25


#: How often LoopStats.summary() computes its percentiles again [ticks]: it is read at every publication
#: (60 Hz), and sorting its 5000 samples each time took a share of the loop process worth saving. At
#: every 100th tick the summary still took 13 % of the loop process's publishing thread (py-spy, 5 rigs
#: under bench --server), whose every moment on the interpreter the 1 kHz thread waits for: twice a
#: second is as often as a person reads the figures.
PERCENTILES_EVERY_TICKS = 500
#: Every this many ticks the loop also times a tick's CPU time in its own thread (time.thread_time, a
#: system call of about 1 us, too dear for every tick): the tick's own cost, without the time the
#: thread waited for the interpreter or the processor, which the wall-clock figures include. A prime:
#: the samples fall on every phase of the session's periodic work (its history takes every 20th tick, its
#: snapshots every 16th).
CPU_SAMPLE_EVERY_TICKS = 7
#: The keys of LoopStats.summary(), read by the API's LoopSummary and the scene's metrics panel.
SUMMARY_KEYS = (
    "rate_hz", "lag_p50_ms", "lag_p99_ms", "tick_p50_us", "tick_p99_us", "tick_cpu_p50_us", "overruns", "ticks",
    "last_tick_monotonic",
)


def freeze_long_lived(thaw_first: bool = False) -> None:
    """Take every object alive now (the modules, the models, the session) out of the garbage collector's
    generations (gc.freeze), so that its collections scan only what was made after.

    A full collection in the loop process scanned about 220,000 objects for up to 126 ms with the GIL
    held, and the 1 kHz thread waited all that time (two in a 20 s ``bench --server --compare 5``; after
    the freeze, the longest took 8 ms). The server process freezes too once its session runs (its API
    answers waited for its collections the same way).
    A collection first frees what is garbage already (else it stayed frozen for good); call it while no
    loop ticks in this process. thaw_first: make the frozen objects collectable again first (between two
    sessions), so that the old session's reference cycles are freed too.
    """
    if thaw_first:
        gc.unfreeze()
    gc.collect()
    gc.freeze()


@dataclass
class LoopStats:
    """Timing of the loop, measured in it; ``beat`` holds its tick count and last tick time (see TickBeat)."""

    ticks: int = 0
    beat: TickBeat = field(default_factory=TickBeat)
    lag_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=5000))
    tick_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=5000))
    tick_cpu_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=500))
    overruns: int = 0
    rate_window: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=2001))
    _percentiles: dict[str, float] = field(default_factory=dict, repr=False)
    _percentiles_at: int = field(default=-PERCENTILES_EVERY_TICKS, repr=False)

    @property
    def last_tick_monotonic(self) -> float:
        """time.monotonic() at the end of the last tick (0: none yet); the same clock in every process."""
        return self.beat.last_monotonic

    def summary(self) -> dict[str, float]:
        """The loop's timing: SUMMARY_KEYS, each a float (the percentiles at most PERCENTILES_EVERY_TICKS old)."""
        # the first call always, and every call of the loop's first PERCENTILES_EVERY_TICKS ticks (few samples to
        # sort yet): a figure read just after a start is not held at zero for half a second
        every = PERCENTILES_EVERY_TICKS
        if self.ticks - self._percentiles_at >= every or self._percentiles_at < every:
            # deque.copy() runs in C without giving up the GIL: a whole copy while the loop's thread
            # appends (iterating the deque itself could see it change)
            lag_ms = np.array(self.lag_s.copy()) * 1e3 if self.lag_s else np.zeros(1)
            tick_us = np.array(self.tick_s.copy()) * 1e6 if self.tick_s else np.zeros(1)
            lag_p50, lag_p99 = np.percentile(lag_ms, (50, 99))
            tick_p50, tick_p99 = np.percentile(tick_us, (50, 99))
            cpu_us = np.array(self.tick_cpu_s.copy()) * 1e6 if self.tick_cpu_s else np.zeros(1)
            self._percentiles = {
                "lag_p50_ms": float(lag_p50),
                "lag_p99_ms": float(lag_p99),
                "tick_p50_us": float(tick_p50),
                "tick_p99_us": float(tick_p99),
                "tick_cpu_p50_us": float(np.median(cpu_us)),
            }
            self._percentiles_at = self.ticks
        w = self.rate_window.copy()
        rate = (len(w) - 1) / (w[-1] - w[0]) if len(w) > 1 and w[-1] > w[0] else 0.0
        return {
            "rate_hz": float(rate),
            **self._percentiles,
            "overruns": float(self.overruns),
            "ticks": float(self.ticks),
            "last_tick_monotonic": float(self.last_tick_monotonic),
        }


def run_paced(tick: Callable[[], None], dt_s: float, stop: threading.Event, stats: LoopStats) -> None:
    """Call tick every dt_s of wall time until stop is set (see the module docstring)."""
    anchor = time.perf_counter()
    k = 0
    while not stop.is_set():
        due = anchor + k * dt_s
        now = time.perf_counter()
        if now < due:
            time.sleep(min(due - now, 0.002))
            continue
        lag = now - due
        if lag > MAX_LAG_S:
            stats.overruns += 1
            anchor, k = now, 0
            lag = 0.0
        sample_cpu = stats.ticks % CPU_SAMPLE_EVERY_TICKS == 0  # by the tick count: an overrun resets k
        cpu0 = time.thread_time() if sample_cpu else 0.0
        t0 = time.perf_counter()
        tick()
        stats.tick_s.append(time.perf_counter() - t0)
        if sample_cpu:
            stats.tick_cpu_s.append(time.thread_time() - cpu0)
        stats.lag_s.append(lag)
        stats.rate_window.append(now)
        stats.ticks += 1
        stats.beat.beat(stats.ticks, time.monotonic())
        k += 1
