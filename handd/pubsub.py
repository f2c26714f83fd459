"""A small in-process pub/sub: the daemon's records fanned out to `handctl watch` clients.

It sits at the top level because both halves of the runtime use it: the hand publishes (`Hand.watchers`)
and the control socket subscribes, and neither may import the other.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from collections.abc import AsyncIterator

from handd.logs import Record


class Subscription:
    """One watcher's bounded queue: drop-oldest, and the count of what was dropped is reported in-band."""

    def __init__(self, size: int) -> None:
        self._items: deque[Record] = deque()
        self._size = size
        self._ready = asyncio.Event()
        self.dropped = 0
        self._unreported = 0

    def put(self, record: Record) -> None:
        if len(self._items) >= self._size:
            self._items.popleft()
            self.dropped += 1
            self._unreported += 1
        self._items.append(record)
        self._ready.set()

    async def get(self) -> Record:
        while not self._items and not self._unreported:
            self._ready.clear()
            await self._ready.wait()
        if self._unreported:
            dropped, self._unreported = self._unreported, 0
            return {"event": "watch_dropped", "dropped": dropped, "dropped_total": self.dropped}
        return self._items.popleft()


class Broadcast:
    """Fans records out to watchers; `publish` fits `logs.Emitter.add_listener` and is safe from any thread.

    A daemon's `HandControl.subscribe` can be ``return broadcast.subscribe()``. Each watcher has its own
    queue of ``size`` records; a watcher that does not keep up loses its oldest records (counted), never
    slows the publisher.
    """

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._subscribers: list[Subscription] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None

    @property
    def watchers(self) -> int:
        return len(self._subscribers)

    def publish(self, record: Record) -> None:
        if not self._subscribers or self._loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            self._deliver(dict(record))
        else:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is watching any more
                self._loop.call_soon_threadsafe(self._deliver, dict(record))

    def _deliver(self, record: Record) -> None:
        for subscription in tuple(self._subscribers):
            subscription.put(record)

    @contextlib.asynccontextmanager
    async def subscribe(self) -> AsyncIterator[Subscription]:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        subscription = Subscription(self.size)
        self._subscribers.append(subscription)
        try:
            yield subscription
        finally:
            self._subscribers.remove(subscription)
