"""The transport interface nodes talk to: publish, subscribe, liveliness tokens and watches.

Nodes talk only to :class:`Transport` (``publish(key, bytes)``, ``subscribe(pattern, cb)``,
liveliness tokens and liveliness watches). The same node code runs on
:class:`cmda.transport.inproc.InprocTransport` (a deterministic in-memory bus for
single-process runs and tests) and :class:`cmda.transport.zenoh.ZenohTransport` (an Eclipse
Zenoh session). This module imports no transport library.
"""

from __future__ import annotations

import socket
from abc import ABC, abstractmethod
from typing import Any, Callable

Callback = Callable[[str, bytes], None]
LiveCallback = Callable[[str, bool], None]
SessionCallback = Callable[[str, "str | None", bool], None]  # (session id, certificate identity, up)


class Transport(ABC):
    name: str

    @abstractmethod
    def publish(self, key: str, payload: bytes) -> None: ...

    @abstractmethod
    def subscribe(self, pattern: str, callback: Callback) -> Any: ...

    @abstractmethod
    def declare_token(self, key: str) -> Any: ...

    @abstractmethod
    def watch_liveliness(self, pattern: str, callback: LiveCallback) -> Any: ...

    def watch_sessions(self, callback: SessionCallback) -> Any:
        """Report remote sessions connecting and leaving (a secured Zenoh router); not every transport can."""
        raise NotImplementedError(f"{type(self).__name__}: no session events")

    @abstractmethod
    def close(self) -> None: ...

    def wait_matched(self, key: str, timeout: float, stop: Any = None) -> bool:
        """Wait (at most ``timeout`` s) until some subscriber matches ``key``; False if none did.

        A bus in this process delivers to whoever is subscribed when it publishes, with nobody
        to wait for: True. :class:`cmda.transport.zenoh.ZenohTransport` waits for Zenoh's
        publisher matching status.
        """
        return True

    def has_subscribers(self, key: str) -> bool:
        """Does some subscriber match ``key`` right now? Cheap enough to ask before every publish: a node
        skips building telemetry nobody receives (issue #22). Without a way to know: True."""
        return True


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
