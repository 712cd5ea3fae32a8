"""viser's message buffers woken safely from any thread.

viser (1.1) queues a scene or GUI message from the caller's thread and then calls the buffer's
``asyncio.Event.set()`` from that same thread, to wake the connections waiting for messages. An
asyncio.Event is not thread-safe: its ``set()`` walks the deque of waiters while viser's event loop
adds and removes waiters in its own thread. Now and then the walk raises "deque mutated during
iteration" in our scene thread, after the event was marked set but before every waiter was woken. A
connection whose waiter was missed then waits forever: later ``set()`` calls see the event already set
and wake nobody, so that browser gets no message again (seen in CI: a page whose panel never came).

:class:`LoopSafeEvent` keeps the event's meaning and wakes the waiters only in the loop's thread.
:func:`install` gives every buffer viser makes from then on one of them for each of its two events.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from typing import Any

from viser.infra import _async_message_buffer

_installed = False


class LoopSafeEvent(asyncio.Event):
    """An asyncio.Event bound to one loop, whose ``set()`` may be called from any thread.

    In the loop's own thread it is asyncio.Event.set. From another thread it marks the event set at once
    (``is_set()`` reads it right away, as viser's own code expects) and wakes the waiters through the
    loop. A waiter woken after a ``clear()`` wakes for nothing and waits again, as the consumers of
    viser's buffers do anyway.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__()
        self._owner = loop

    def set(self) -> None:
        try:
            running: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self._owner:
            super().set()
            return
        if self._value:  # type: ignore[has-type]  # set already: its waiters are woken, or will be
            return  # (a consumer that clears it after this read scans the buffer afterwards anyway)
        self._value = True  # asyncio.Event's own flag
        with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
            self._owner.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        for waiter in self._waiters:  # type: ignore[attr-defined]  # in the loop's thread: nothing changes it meanwhile
            if not waiter.done():
                waiter.set_result(True)


def install() -> None:
    """Give every AsyncMessageBuffer made from now on loop-safe events (idempotent)."""
    global _installed
    if _installed:
        return
    buffer_class: Any = _async_message_buffer.AsyncMessageBuffer
    original = buffer_class.__init__

    @functools.wraps(original)
    def init(self: Any, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        self.message_event = LoopSafeEvent(self.event_loop)
        self.flush_event = LoopSafeEvent(self.event_loop)

    buffer_class.__init__ = init
    _installed = True
