"""Commands bound to the coordinator's incarnation: a pure state machine in front of the engine.

A coordinator draws a fresh incarnation id when it starts, declares its liveliness token on
``cmda/<run>/alive/coordinator/<incarnation>`` and puts the id in every command; ``plan_id`` is
ordered per incarnation. The agent node feeds every liveliness change of
``alive/coordinator/*`` (:func:`on_token`) and every decoded command (:func:`on_command`) through a
:class:`Gate`, which follows **one** incarnation at a time:

* following none, it adopts the incarnation of the first command whose token is alive (a token
  alone is not enough: a token with no coordinator behind it never sends a command, so a fake
  token cannot capture an agent that has not started following);
* while the followed incarnation's token is alive, a command of any other incarnation is dropped
  (``foreign-incarnation``), whatever tokens appear;
* when that token goes away the incarnation is *lost* (its commands: ``coordinator-gone``); the
  gate then switches to the first command of another incarnation whose token is alive (the old
  token gone and a new one present), and retires the old one for good
  (``retired-incarnation``); if the old token comes back before that, it is followed again and
  its plan order continues;
* within the followed incarnation ``plan_id`` must be strictly newer than the last accepted one
  (``stale-plan``: duplicates of an emulated link land here too, so this reason is not an alarm);
* every command carries ``term``, the fencing token of the coordinators' lease (issue #26,
  ``coordinator/lease.py``): a command of a term below the highest the gate has followed is dropped
  (``fenced-term``), whoever sends it; a command of a *higher* term from a live, unretired incarnation is
  adopted at once, even while the followed incarnation's token is alive (a standby has taken over from a
  coordinator that stalled or that it cannot see), and the old incarnation is retired. Without a standby every
  term is 0 and the rules above are the whole gate.

Nothing here is authentication: the incarnation id is readable in the token key, so whoever may
publish ``cmd/*`` can copy it; keeping publishers out is the ACL's job (docs/security.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

ACCEPT = "accept"
BAD_INCARNATION = "bad-incarnation"          # the command's incarnation id is malformed
NO_TOKEN = "no-coordinator-token"            # no live token of that incarnation (or of any)
FOREIGN = "foreign-incarnation"              # another incarnation than the followed one, which is alive
RETIRED = "retired-incarnation"              # an incarnation followed earlier and since replaced
GONE = "coordinator-gone"                    # the followed incarnation's token is gone
STALE = "stale-plan"                         # plan_id not newer than the last accepted (duplicates too)
BAD_TOKEN = "bad-token"                      # a coordinator token whose last chunk is no incarnation id
FENCED = "fenced-term"                       # a term below the highest followed (a superseded coordinator)
REASONS = (BAD_INCARNATION, NO_TOKEN, FOREIGN, RETIRED, GONE, STALE, BAD_TOKEN, FENCED)


@dataclass(frozen=True)
class Gate:
    current: str | None = None               # the incarnation followed
    last_plan_id: int | None = None          # newest plan_id accepted from ``current``
    alive: frozenset[str] = frozenset()      # incarnations whose token is alive right now
    retired: frozenset[str] = frozenset()    # followed once, then replaced: never again
    switches: int = 0                        # how many times another incarnation was adopted
    term: int = 0                            # the highest lease term followed (the fencing token)
    drops: Mapping[str, int] = field(default_factory=dict)  # reason -> count

    @property
    def following(self) -> bool:
        """An incarnation is followed and its token is alive."""
        return self.current is not None and self.current in self.alive


@dataclass(frozen=True)
class TokenEvent:
    """What a liveliness change means for the agent (None fields: nothing of that kind)."""

    lost: str | None = None       # the followed incarnation's token went away
    resumed: str | None = None    # the followed incarnation's token came back
    bad: bool = False             # a token that names no incarnation


@dataclass(frozen=True)
class Verdict:
    reason: str                   # ACCEPT or a drop reason
    adopted: str | None = None    # this command made the gate follow this incarnation
    replaced: str | None = None   # ... instead of this one (now retired)

    @property
    def accepted(self) -> bool:
        return self.reason == ACCEPT


def _count(g: Gate, reason: str) -> Gate:
    d = dict(g.drops)
    d[reason] = d.get(reason, 0) + 1
    return replace(g, drops=d)


def on_token(g: Gate, incarnation: str | None, alive: bool) -> tuple[Gate, TokenEvent]:
    """A liveliness PUT (``alive``) or DELETE of the token of ``incarnation`` (None: a malformed token key)."""
    if incarnation is None:
        return (_count(g, BAD_TOKEN), TokenEvent(bad=True)) if alive else (g, TokenEvent())
    was = incarnation in g.alive
    g = replace(g, alive=g.alive | {incarnation} if alive else g.alive - {incarnation})
    if incarnation != g.current or was == alive:
        return g, TokenEvent()
    return g, TokenEvent(resumed=incarnation) if alive else TokenEvent(lost=incarnation)


def on_command(g: Gate, incarnation: str, plan_id: int, *, well_formed: bool = True,
               term: int = 0) -> tuple[Gate, Verdict]:
    """Decide on one decoded command of ``incarnation`` (``well_formed``: its id has the incarnation format)
    carrying the lease term ``term``."""
    if not well_formed:
        return _count(g, BAD_INCARNATION), Verdict(BAD_INCARNATION)
    if incarnation in g.retired:
        return _count(g, RETIRED), Verdict(RETIRED)
    if term < g.term:
        return _count(g, FENCED), Verdict(FENCED)
    if term > g.term:  # a newer lease: follow it now, whatever the followed incarnation's token says
        if incarnation not in g.alive:
            return _count(g, NO_TOKEN), Verdict(NO_TOKEN)
        prev = g.current
        old = prev if prev != incarnation else None
        g = replace(g, current=incarnation, last_plan_id=int(plan_id), term=int(term),
                    retired=g.retired | {old} if old is not None else g.retired,
                    switches=g.switches + (old is not None))
        return g, Verdict(ACCEPT, adopted=incarnation if prev != incarnation else None, replaced=old)
    if incarnation == g.current:
        if incarnation not in g.alive:
            return _count(g, GONE), Verdict(GONE)
        if g.last_plan_id is not None and plan_id <= g.last_plan_id:
            return _count(g, STALE), Verdict(STALE)
        return replace(g, last_plan_id=int(plan_id)), Verdict(ACCEPT)
    if g.following:
        return _count(g, FOREIGN), Verdict(FOREIGN)
    if incarnation not in g.alive:
        return _count(g, NO_TOKEN), Verdict(NO_TOKEN)
    old = g.current  # None, or a lost incarnation: adopt the new one
    g = replace(g, current=incarnation, last_plan_id=int(plan_id),
                retired=g.retired | {old} if old is not None else g.retired,
                switches=g.switches + (old is not None))
    return g, Verdict(ACCEPT, adopted=incarnation, replaced=old)
