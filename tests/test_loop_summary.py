"""The loop's timing summary has the same keys before the loop process has published anything: the
scene's metrics panel failed with KeyError 'rate_hz' in that moment after a (re)start."""

from __future__ import annotations

from collections.abc import Callable

from app.server.pacing import GIL_SWITCH_INTERVAL_S, SUMMARY_KEYS, LoopStats
from app.server.remote import _Stats


def test_the_summary_has_its_keys_before_the_first_publication() -> None:
    assert tuple(LoopStats().summary()) == SUMMARY_KEYS
    empty = _Stats().summary()
    assert tuple(empty) == SUMMARY_KEYS and all(v == 0.0 for v in empty.values())
    stats = _Stats()
    stats.last = {"rate_hz": 998.0}
    assert stats.summary()["rate_hz"] == 998.0 and stats.summary()["lag_p99_ms"] == 0.0


def test_a_summary_read_while_the_loop_appends_never_sees_a_deque_change_under_it() -> None:
    """The scene and the API read the summary from their own threads while the loop's thread ticks."""
    import sys
    import threading
    import time

    from serving import HANG_S

    stats = LoopStats()
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            for _ in range(100):
                stats.lag_s.append(1e-4)
                stats.tick_s.append(5e-5)
                stats.rate_window.append(float(stats.ticks))
                stats.ticks += 1

    interval = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as the live loop runs
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    reads, ceiling = 0, time.monotonic() + HANG_S
    try:
        # read until the deques were full and turning over while they were read (the loop's own count, not
        # a number of reads: a busy machine gives the loop's thread fewer turns between two reads)
        while reads < 300 or stats.ticks <= 5000:
            summary = stats.summary()
            assert set(summary) == set(SUMMARY_KEYS)
            reads += 1
            assert time.monotonic() < ceiling, f"the loop's thread made {stats.ticks} ticks in {HANG_S} s"
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    assert stats.ticks > 5000


def test_the_tick_s_cpu_time_counts_its_work_but_not_its_waits() -> None:
    """tick_cpu_p50_us is the thread's CPU time (bench --server's live_tick_us_per_rig): a tick that waits
    2 ms (as one waits for the interpreter or the processor) costs wall time but hardly any CPU time; one
    that computes for 2 ms of CPU costs at least that."""
    import threading
    import time

    from app.server.pacing import CPU_SAMPLE_EVERY_TICKS, run_paced

    def measure(tick: Callable[[], None]) -> dict[str, float]:
        stats, stop = LoopStats(), threading.Event()

        def counted() -> None:
            tick()
            if stats.ticks + 1 >= 5 * CPU_SAMPLE_EVERY_TICKS:
                stop.set()

        run_paced(counted, 0.001, stop, stats)
        assert len(stats.tick_cpu_s) == 5  # one in every CPU_SAMPLE_EVERY_TICKS ticks
        return stats.summary()

    waiting = measure(lambda: time.sleep(0.002))
    assert waiting["tick_p50_us"] >= 2000.0 and waiting["tick_cpu_p50_us"] < 0.5 * waiting["tick_p50_us"]

    def compute() -> None:
        end = time.thread_time() + 0.002
        while time.thread_time() < end:
            pass

    busy = measure(compute)
    assert 2000.0 <= busy["tick_cpu_p50_us"] <= busy["tick_p50_us"] + 50.0

    # an overrun (a tick late by more than MAX_LAG_S: the schedule starts anew) samples no extra tick
    from app.server.pacing import MAX_LAG_S

    calls = iter(range(10**6))
    measure(lambda: time.sleep(1.5 * MAX_LAG_S) if next(calls) == 10 else None)


def test_the_percentiles_follow_every_read_at_first_then_every_500_ticks() -> None:
    from app.server.pacing import PERCENTILES_EVERY_TICKS

    stats = LoopStats()

    def tick(n: int, seconds: float) -> None:
        for _ in range(n):
            stats.tick_s.append(seconds)
            stats.ticks += 1

    tick(10, 50e-6)
    assert stats.summary()["tick_p50_us"] == 50.0
    tick(20, 80e-6)  # still early: each read sorts the few samples again
    assert stats.summary()["tick_p50_us"] == 80.0
    tick(PERCENTILES_EVERY_TICKS, 100e-6)
    assert stats.summary()["tick_p99_us"] == 100.0
    tick(PERCENTILES_EVERY_TICKS - 1, 900e-6)  # later: held until PERCENTILES_EVERY_TICKS more ticks
    assert stats.summary()["tick_p99_us"] == 100.0
    tick(1, 900e-6)
    assert stats.summary()["tick_p99_us"] == 900.0
