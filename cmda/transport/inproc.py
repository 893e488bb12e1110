"""In-process transport: a deterministic FIFO bus for single-process runs and tests.

``publish`` queues, :meth:`InprocBus.pump` delivers in FIFO order on the caller's thread.
"""

from __future__ import annotations

import collections
from typing import Any

from cmda.transport.base import Callback, LiveCallback, Transport
from cmda.wire import keys


class InprocBus:
    """A FIFO message bus shared by the in-process transports of one run."""

    def __init__(self) -> None:
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque()
        self._subs: list[tuple[str, Callback]] = []
        self._tokens: set[str] = set()
        self._watches: list[tuple[str, LiveCallback]] = []
        self.delivered = 0

    def publish(self, key: str, payload: bytes) -> None:
        self._queue.append((key, payload))

    def pump(self, limit: int | None = None) -> int:
        """Deliver queued messages (and those published while delivering) until empty."""
        n = 0
        while self._queue and (limit is None or n < limit):
            key, payload = self._queue.popleft()
            for pattern, cb in list(self._subs):
                if keys.matches(pattern, key):
                    cb(key, payload)
            n += 1
        self.delivered += n
        return n

    def token(self, key: str, alive: bool) -> None:
        (self._tokens.add if alive else self._tokens.discard)(key)
        for pattern, cb in list(self._watches):
            if keys.matches(pattern, key):
                cb(key, alive)


class InprocTransport(Transport):
    def __init__(self, bus: InprocBus, name: str):
        self.bus, self.name = bus, name
        self._mine: list[str] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.bus.publish(key, payload)

    def subscribe(self, pattern: str, callback: Callback) -> Any:
        entry = (pattern, callback)
        self.bus._subs.append(entry)
        return entry

    def has_subscribers(self, key: str) -> bool:
        """Answered from the bus's subscriptions (the delivery that :meth:`InprocBus.pump` makes)."""
        return any(keys.matches(pattern, key) for pattern, _ in self.bus._subs)

    def declare_token(self, key: str) -> Any:
        self._mine.append(key)
        self.bus.token(key, True)
        return key

    def watch_liveliness(self, pattern: str, callback: LiveCallback) -> Any:
        self.bus._watches.append((pattern, callback))
        for k in sorted(self.bus._tokens):
            if keys.matches(pattern, k):
                callback(k, True)
        return pattern

    def close(self) -> None:
        for k in self._mine:
            self.bus.token(k, False)
        self._mine.clear()
