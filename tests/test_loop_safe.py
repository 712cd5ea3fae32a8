"""viser's message buffers are woken safely from the scene's thread (app.server.scene.loop_safe).

An asyncio.Event set from another thread while its loop adds and removes waiters raised in that thread
and could leave a waiter asleep for good: in the scene, a browser that got no message again.
"""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Callable

from serving import HANG_S
from viser.infra._async_message_buffer import AsyncMessageBuffer

from app.server.pacing import GIL_SWITCH_INTERVAL_S
from app.server.scene.loop_safe import LoopSafeEvent, install

#: Waiters on one event: enough that a set() from outside walks them for longer than a GIL switch.
WAITERS = 5000


def set_from_outside_while_waiters_come_and_go(make: Callable[[asyncio.AbstractEventLoop], asyncio.Event]) -> list[str]:
    """WAITERS tasks wait for the event and clear it, in a loop, while this thread sets it for 1 s; then
    one last set() from this thread must wake every one of them. Returns what went wrong."""
    loop = asyncio.new_event_loop()
    made: list[asyncio.Event] = []
    woke = [0] * WAITERS
    stop = threading.Event()

    async def waiter(i: int) -> None:
        while not stop.is_set():
            await made[0].wait()
            made[0].clear()
            woke[i] += 1

    async def main() -> None:
        made.append(make(loop))
        tasks = [asyncio.create_task(waiter(i)) for i in range(WAITERS)]
        while not stop.is_set():
            await asyncio.sleep(0)  # the loop keeps running its tasks
        for t in tasks:
            t.cancel()

    thread = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    thread.start()
    problems: list[str] = []
    try:
        while not made:
            time.sleep(0.01)
        event = made[0]
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            try:
                event.set()
            except Exception as exc:  # what the plain asyncio.Event raises here
                problems.append(f"{type(exc).__name__}: {exc}")
        time.sleep(0.2)  # the waiters woken by the stress settle back into their wait
        before = list(woke)
        try:
            event.set()
        except Exception as exc:
            problems.append(f"the last set(): {type(exc).__name__}: {exc}")
        deadline = time.monotonic() + HANG_S
        while any(w == b for w, b in zip(woke, before, strict=True)) and time.monotonic() < deadline:
            time.sleep(0.01)
        asleep = sum(w == b for w, b in zip(woke, before, strict=True))
        if asleep:
            problems.append(f"{asleep} waiters slept through the last set()")
    finally:
        stop.set()
        thread.join(timeout=HANG_S)
        sys.setswitchinterval(interval)
        loop.close()
    return problems


def test_a_loop_safe_event_set_from_another_thread_raises_nothing_and_wakes_every_waiter() -> None:
    assert set_from_outside_while_waiters_come_and_go(LoopSafeEvent) == []


def test_viser_buffers_made_after_install_have_loop_safe_events() -> None:
    install()
    install()  # idempotent: one wrapper
    loop = asyncio.new_event_loop()
    try:
        buffer = AsyncMessageBuffer(loop, persistent_messages=True)
        assert isinstance(buffer.message_event, LoopSafeEvent) and isinstance(buffer.flush_event, LoopSafeEvent)
        assert buffer.message_event is not buffer.flush_event
    finally:
        loop.close()


def test_freezing_the_long_lived_objects_frees_the_garbage_first_and_a_thaw_frees_what_froze() -> None:
    """freeze_long_lived: cyclic garbage made before it is collected, what lives is frozen (out of the
    collector's scans), and with thaw_first a frozen cycle that became garbage since is collected too."""
    import gc
    import weakref

    from app.server.pacing import freeze_long_lived

    class Node:
        def __init__(self) -> None:
            self.me = self

    def cycle() -> weakref.ref[Node]:
        return weakref.ref(Node())  # the Node keeps itself alive: only a collection frees it

    try:
        dropped = cycle()
        kept = Node()
        freeze_long_lived()
        assert dropped() is None and gc.get_freeze_count() > 0
        frozen = weakref.ref(kept)
        del kept
        gc.collect()
        assert frozen() is not None  # frozen: the collector no longer looks at it
        freeze_long_lived(thaw_first=True)
        assert frozen() is None
    finally:
        gc.unfreeze()
