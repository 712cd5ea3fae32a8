"""The loop's timing summary has the same keys before the loop process has published anything: the
scene's metrics panel failed with KeyError 'rate_hz' in that moment after a (re)start."""

from __future__ import annotations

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
    try:
        for _ in range(300):
            summary = stats.summary()
            assert set(summary) == set(SUMMARY_KEYS)
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    assert stats.ticks > 5000  # the deques were full and turning over while they were read
