"""Transport interface and its two implementations.

Nodes talk only to :class:`Transport`: ``publish(key, bytes)``, ``subscribe(pattern, cb)``,
liveliness tokens and liveliness watches. The same node code runs on

* :class:`InprocTransport`: a deterministic in-memory bus for single-process runs and tests;
  ``publish`` queues, :meth:`InprocBus.pump` delivers in FIFO order on the caller's thread;
* :class:`ZenohTransport`: an Eclipse Zenoh session (peer mode, multicast scouting off,
  explicit ``tcp/127.0.0.1:PORT`` endpoints by default). Zenoh callbacks only enqueue; the
  node's own thread does the work (a slow callback would stall the whole session).
"""

from __future__ import annotations

import collections
import json
import socket
import threading
from abc import ABC, abstractmethod
from typing import Any, Callable

from cmda import keys

Callback = Callable[[str, bytes], None]
LiveCallback = Callable[[str, bool], None]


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

    @abstractmethod
    def close(self) -> None: ...


# --------------------------------------------------------------------------- in-process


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


# --------------------------------------------------------------------------- zenoh


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None, mode: str = "peer", lease_ms: int = 2000) -> Any:
    """Peer mode, multicast scouting off, loopback listening by default; a user file is honoured.

    Values from ``config_file`` win over cmda's defaults, explicit ``listen``/``connect``
    endpoints are added on top.
    """
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    user: set[str] = set()
    if config_file:  # what the user's file sets: compare its values with zenoh's defaults
        default = zenoh.Config()
        for k, key in (("mode", "mode"), ("scouting", "scouting/multicast/enabled"), ("listen", "listen/endpoints"),
                       ("connect", "connect/endpoints"), ("transport", "transport/link/tx/lease")):
            if conf.get_json(key) != default.get_json(key):
                user.add(k)
    if "mode" not in user:
        conf.insert_json5("mode", json.dumps(mode))
    if "scouting" not in user:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if "transport" not in user:
        conf.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif "listen" not in user:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


class ZenohTransport(Transport):
    def __init__(self, name: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None):
        import zenoh

        self.name = name
        self._z = zenoh
        self.session = zenoh.open(zenoh_config(listen=listen, connect=connect, config_file=config_file))
        self._pubs: dict[str, Any] = {}
        self._handles: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        key, congestion_control=self._z.CongestionControl.BLOCK, express=True)
                    self._pubs[key] = pub
        pub.put(payload)

    def subscribe(self, pattern: str, callback: Callback) -> Any:
        def on_sample(s: Any) -> None:
            callback(str(s.key_expr), s.payload.to_bytes())

        h = self.session.declare_subscriber(pattern, on_sample)
        self._handles.append(h)
        return h

    def declare_token(self, key: str) -> Any:
        h = self.session.liveliness().declare_token(key)
        self._handles.append(h)
        return h

    def watch_liveliness(self, pattern: str, callback: LiveCallback) -> Any:
        z = self._z

        def on_sample(s: Any) -> None:
            callback(str(s.key_expr), s.kind == z.SampleKind.PUT)

        h = self.session.liveliness().declare_subscriber(pattern, on_sample, history=True)
        self._handles.append(h)
        return h

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()
