"""Who is connected to the coordinator's router: each remote session classified against the identities the
run expects (bound: the CN and the session id its certificate gives; impostor: a known CN on another
session id; unknown: no identity of this run), as a pure state machine over the router's link events
(docs/security.md). Re-exported by :mod:`cmda.transport.security`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

BOUND, IMPOSTOR, UNKNOWN = "bound", "impostor", "unknown"


@dataclass(frozen=True)
class SessionEvent:
    kind: str              # BOUND | IMPOSTOR | UNKNOWN
    up: bool
    zid: str
    identity: str | None
    text: str
    level: str             # info | warn


@dataclass(frozen=True)
class Sessions:
    """The remote sessions a router sees, classified against the identities it expects."""

    expected: Mapping[str, str]                                            # identity (CN) -> bound zid
    connected: Mapping[str, tuple[str | None, str]] = field(default_factory=dict)  # zid -> (CN, kind)
    impostor_attempts: int = 0
    unknown_sessions: int = 0
    seen: frozenset[str] = frozenset()                                     # identities that connected bound


def classify(expected: Mapping[str, str], zid: str, identity: str | None) -> str:
    if identity is None or identity not in expected:
        return UNKNOWN
    return BOUND if expected[identity] == zid else IMPOSTOR


def on_link(s: Sessions, zid: str, identity: str | None, up: bool) -> tuple[Sessions, SessionEvent | None]:
    """One link event of the router (one link per session: ``transport/unicast/max_links`` 1)."""
    zid = zid.lower()
    if up:
        if zid in s.connected:
            return s, None
        kind = classify(s.expected, zid, identity)
        s2 = replace(s, connected={**s.connected, zid: (identity, kind)},
                     impostor_attempts=s.impostor_attempts + (kind == IMPOSTOR),
                     unknown_sessions=s.unknown_sessions + (kind == UNKNOWN),
                     seen=s.seen | {identity} if kind == BOUND and identity is not None else s.seen)
        if kind == BOUND:
            return s2, SessionEvent(kind, True, zid, identity, f"{identity} connected (session {zid})", "info")
        if kind == IMPOSTOR:
            return s2, SessionEvent(kind, True, zid, identity,
                                    f"a second session presents {identity}'s certificate (session {zid}, not the "
                                    f"bound {s.expected[identity]}): it matches no ACL subject and can do "
                                    f"nothing. Either {identity}'s private key has been copied, or a client sets "
                                    f"its session id otherwise than docs/protocol.md says (the first 32 hex digits "
                                    f"of SHA-256 of its certificate's DER, a leading 0 replaced by 1)", "warn")
        return s2, SessionEvent(kind, True, zid, identity, f"a session with no identity of this run connected "
                                                           f"(session {zid}, certificate {identity!r}): denied all",
                                "warn")
    if zid not in s.connected:
        return s, None
    ident, kind = s.connected[zid]
    conn = {k: v for k, v in s.connected.items() if k != zid}
    return replace(s, connected=conn), SessionEvent(kind, False, zid, ident,
                                                    f"{ident or 'a session of no identity'} disconnected "
                                                    f"(session {zid})", "info" if kind == BOUND else "warn")


def bound_identities(s: Sessions) -> set[str]:
    return {c for c, k in s.connected.values() if k == BOUND and c is not None}
