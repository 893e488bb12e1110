"""The coordinators' lease (issue #26): which of an active coordinator and its hot standbys commands. Pure.

Each coordinator of a run with standbys holds a :class:`Lease`. The one that commands (``active``) holds
the lease of a *term* (an integer, the fencing token every command carries: ``Command.term``) and says so
every ``BEAT_S`` in a :class:`~cmda.wire.messages.LeaseBeat`. A standby follows the beats of the
highest term it has heard and takes the next term (:func:`take_over`) when

* the holder's liveliness token goes (:func:`on_token`: a process that dies, SIGKILL or a crash, loses its
  session, and the router drops its token at once), or
* no beat of the holder has come for ``lease_s`` (:func:`on_tick`: a process that stalls, SIGSTOP or a
  frozen host, or a partition between the coordinators).

A coordinator that hears a beat of a higher term than its own stands down (:func:`on_beat`): it stops
publishing and becomes a standby again. Two that took the same term at once (two standbys, each missing
the other's beat) are ordered by incarnation id: the higher one keeps the term, the other stands down.

Agents follow the highest term they have seen from a live incarnation and refuse any lower one
(``agent/gate.py``), so an agent never obeys two coordinators, whichever beats each coordinator hears; what
each partition case leads to is in docs/reliability.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

BEAT_S = 0.05           # an active coordinator beats this often (its housekeeping period)
LEASE_S = 0.5           # a standby takes over after this long without a beat (10 wing-rock steps; the agents'
#                         plan of N = 20 steps covers it, so a stall costs no fallback step)
STARTUP_S = 2.0         # a standby that has heard no beat at all takes over only after this much more

TAKE_OVER = "take-over"
STAND_DOWN = "stand-down"


@dataclass(frozen=True)
class Lease:
    incarnation: str                  # ours
    active: bool                      # we command (the lease of ``term`` is ours)
    term: int                         # our term when active; else the highest term heard
    holder: str | None = None         # the incarnation holding ``term`` (ours when active)
    heard_at: float = 0.0             # monotonic time of the holder's last beat (or of our start)
    lease_s: float = LEASE_S
    started_at: float = 0.0
    heard_any: bool = False           # a beat of another coordinator has come
    took_over: int = 0                # times we took the lease
    stood_down: int = 0               # times we gave it up


@dataclass(frozen=True)
class Change:
    """What a lease event asks of the coordinator (None: nothing)."""

    action: str | None = None         # TAKE_OVER | STAND_DOWN
    why: str = ""


def start(incarnation: str, *, active: bool, now: float, lease_s: float = LEASE_S, term: int = 1) -> Lease:
    """A coordinator's lease when it starts: the first active one holds term 1; a standby holds none yet."""
    return Lease(incarnation, active, term if active else 0, incarnation if active else None, now, lease_s, now)


def take_over(ls: Lease, now: float, incarnation: str | None = None) -> Lease:
    """Take the next term (with a fresh ``incarnation`` when ours was active before: agents retired it)."""
    inc = incarnation or ls.incarnation
    return replace(ls, incarnation=inc, active=True, term=ls.term + 1, holder=inc, heard_at=now,
                   took_over=ls.took_over + 1)


def on_beat(ls: Lease, incarnation: str, term: int, now: float) -> tuple[Lease, Change]:
    """A beat of another coordinator (``incarnation`` holds ``term``)."""
    if incarnation == ls.incarnation:
        return ls, Change()
    ls = replace(ls, heard_any=True)
    newer = term > ls.term or (term == ls.term and ls.active and incarnation > ls.incarnation)
    if ls.active:
        if not newer:
            return ls, Change()  # an older holder that has not heard of us yet: the agents fence it
        return (replace(ls, active=False, term=term, holder=incarnation, heard_at=now, stood_down=ls.stood_down + 1),
                Change(STAND_DOWN, f"coordinator {incarnation} holds term {term} (ours: {ls.term})"))
    if term > ls.term or incarnation == ls.holder or ls.holder is None:
        return replace(ls, term=max(term, ls.term), holder=incarnation, heard_at=now), Change()
    return ls, Change()


def on_token(ls: Lease, incarnation: str, alive: bool, now: float) -> tuple[Lease, Change]:
    """A coordinator token appeared or went: the holder's going is a take-over for a standby."""
    if alive or ls.active or incarnation != ls.holder:
        return ls, Change()
    return ls, Change(TAKE_OVER, f"the token of coordinator {incarnation} (term {ls.term}) went")


def on_tick(ls: Lease, now: float) -> tuple[Lease, Change]:
    """Time passes: a standby whose holder has been silent for the lease takes over."""
    if ls.active:
        return ls, Change()
    wait = ls.lease_s + (0.0 if ls.heard_any else STARTUP_S)
    if now - ls.heard_at <= wait:
        return ls, Change()
    who = f"coordinator {ls.holder} (term {ls.term})" if ls.holder else "no active coordinator"
    return ls, Change(TAKE_OVER, f"{who}: no lease beat for {now - ls.heard_at:.2f} s (lease {ls.lease_s:g} s)")
