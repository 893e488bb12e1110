"""Eclipse Zenoh transport: the only module of cmda that imports ``zenoh``.

Two ways to configure a session:

* plain (``--insecure``, and hand-started nodes without ``--tls``): peer mode, multicast scouting
  off, explicit ``tcp/127.0.0.1:PORT`` endpoints by default (:func:`zenoh_config`);
* secured: ``settings``, a flat ``{config path: JSON value}`` dict built by
  :mod:`cmda.transport.security` (the coordinator a mutual-TLS router with an ACL, the others its
  clients), written over the user's file if any; every key goes through ``insert_json5``, which
  refuses an unknown key.

Zenoh callbacks only enqueue; the node's own thread does the work (a slow callback would
stall the whole session).

A ``connect`` endpoint that is not up yet is retried every 0.1 s, backing off to 0.5 s (Zenoh's
default, 1, 2, 4, 4, ... s, made a dashboard started just before the coordinator miss a whole
lockstep run: docs/dashboard.md). :meth:`ZenohTransport.wait_matched` waits, bounded, until a
subscriber somewhere matches a key (Zenoh's publisher matching status, which also holds through
a router), so that a node's first sample on that key reaches the observers that are there.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Mapping
from typing import Any

from cmda.transport.base import Callback, LiveCallback, SessionCallback, Transport

# retry a connect endpoint that is not up yet after 0.1, 0.2, 0.4, 0.5, 0.5, ... s
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None, mode: str = "peer", lease_ms: int = 2000) -> Any:
    """Peer mode, multicast scouting off, loopback listening by default, fast connect retries; a user
    file is honoured.

    Values from ``config_file`` win over cmda's defaults, explicit ``listen``/``connect``
    endpoints are added on top.
    """
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    user: set[str] = set()
    if config_file:  # what the user's file sets: compare its values with zenoh's defaults
        default = zenoh.Config()
        for k, key in (("mode", "mode"), ("scouting", "scouting/multicast/enabled"), ("listen", "listen/endpoints"),
                       ("connect", "connect/endpoints"), ("transport", "transport/link/tx/lease"),
                       ("retry", "connect/retry")):
            if conf.get_json(key) != default.get_json(key):
                user.add(k)
    if "mode" not in user:
        conf.insert_json5("mode", json.dumps(mode))
    if "scouting" not in user:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if "transport" not in user:
        conf.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    if "retry" not in user:
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif "listen" not in user:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def settings_config(settings: Mapping[str, Any], config_file: str | None = None) -> Any:
    """A ``zenoh.Config`` with ``settings`` written over the user's file (or Zenoh's defaults); an unknown key
    raises ``zenoh.ZError``."""
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class ZenohTransport(Transport):
    def __init__(self, name: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | None = None, settings: Mapping[str, Any] | None = None, lease_ms: int = 2000):
        """``settings`` (a secured session, :mod:`cmda.transport.security`) replace ``listen``/``connect``;
        ``lease_ms``: the plain session's lease (``runtime.lease``; a secured one has it in ``settings``)."""
        import zenoh

        self.name = name
        self._z = zenoh
        conf = (settings_config(settings, config_file) if settings is not None
                else zenoh_config(listen=listen, connect=connect, config_file=config_file, lease_ms=lease_ms))
        self.session = zenoh.open(conf)
        self._pubs: dict[str, Any] = {}
        self._matching: dict[str, list[bool]] = {}  # key -> [has matching subscribers], kept by a listener
        self._handles: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    def _publisher(self, key: str) -> Any:
        pub = self._pubs.get(key)
        if pub is None:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        key, congestion_control=self._z.CongestionControl.BLOCK, express=True)
                    self._pubs[key] = pub
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(payload)

    def wait_matched(self, key: str, timeout: float, stop: Any = None) -> bool:
        """Wait until a subscriber (local or remote, directly or through a router) matches ``key``.

        Returns False after ``timeout`` seconds or once ``stop`` (an Event) is set. The publisher
        declared here is the one :meth:`publish` then uses.
        """
        pub = self._publisher(key)
        t_end = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() >= t_end or (stop is not None and stop.is_set()):
                return False
            time.sleep(0.005)
        return True

    def has_subscribers(self, key: str) -> bool:
        """Zenoh's publisher matching status of ``key``, kept by a matching listener declared on its first query
        (reading the flag costs nothing; the status itself is Zenoh's, so it also holds through a router)."""
        flag = self._matching.get(key)
        if flag is None:
            pub = self._publisher(key)
            with self._lock:
                flag = self._matching.get(key)
                if flag is None:
                    flag = [bool(pub.matching_status.matching)]

                    def on_status(status: Any, flag: list[bool] = flag) -> None:  # Zenoh's thread
                        flag[0] = bool(status.matching)

                    self._handles.append(pub.declare_matching_listener(on_status))
                    flag[0] = bool(pub.matching_status.matching)  # a change before the listener was there
                    self._matching[key] = flag
        return flag[0]

    def linked(self) -> bool:
        """Does this session have a Zenoh link to another peer or to a router right now?"""
        info = self.session.info
        return bool(list(info.peers_zid()) or list(info.routers_zid()))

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

    def watch_sessions(self, callback: SessionCallback) -> Any:
        """``callback(zid, auth_identifier, up)`` for every remote session's link (the current ones first)."""
        z = self._z

        def on_event(ev: Any) -> None:
            link = ev.link
            callback(str(link.zid), link.auth_identifier or None, ev.kind == z.SampleKind.PUT)

        h = self.session.info.declare_link_events_listener(on_event, history=True)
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
