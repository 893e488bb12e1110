"""The clock a node is driven by: pacing is a driver setting, not part of the node's logic.

A node's loop is the same under every clock (``agent/node.py``): at the tick of step ``t`` it
publishes its observation, and the window of step ``t`` closes when the command for ``t``
arrives or, if the clock has a deadline for it, when the deadline passes. The clock answers
*when* (``tick_at``, ``deadline``, ``until``, ``sleep_until``) and builds the link emulation
that matches its time base (``link_sender``):

* :class:`LockstepClock` (``--clock lockstep``): virtual time ``t = step * dt`` that jumps to
  whatever is awaited (``until`` is always 0). A window has no deadline: it closes when its
  command, or the Envelope of its step from an emulated link, arrives; emulated copies count for
  step ``t`` if they arrive by ``cutoff(t) = (t + deadline_frac) * dt``.
* :class:`RealtimeClock` (``--clock realtime``): monotonic time, one tick every ``period``
  seconds from the anchor set by :meth:`~RealtimeClock.start`; the window of step ``t`` closes
  ``deadline_frac * period`` after its tick. ``monotonic`` and ``sleep`` are injectable (a fake
  clock in tests).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Protocol

from cmda.transport.emulated import LockstepSender, MakeHeader, Publish, RealtimeSender
from netem.link import Link

CLOCKS = ("lockstep", "realtime")


class LinkSender(Protocol):
    """A node's end of an emulated link (:mod:`cmda.transport.emulated`)."""

    link: Link

    @property
    def name(self) -> str: ...

    def send(self, data: bytes, step: int, at: float) -> bool:
        """Send ``data`` (step ``step``, clock time ``at``); True when the link's counters already hold its fate."""
        ...

    def finish(self, at: float) -> None: ...

    def counters(self) -> dict: ...


class Clock(Protocol):
    def now(self) -> float:
        """The clock's time (virtual seconds for lockstep, monotonic seconds for realtime)."""
        ...

    def start(self, step: int) -> None:
        """Anchor the clock: the tick of ``step`` is now."""
        ...

    def tick_at(self, step: int) -> float:
        """When step ``step`` begins (the agent publishes its observation)."""
        ...

    def deadline(self, step: int) -> float | None:
        """When the window of ``step`` closes without its command; None: only when its command arrives."""
        ...

    def cutoff(self, step: int) -> float:
        """The latest arrival time on this clock that still counts for ``step`` (emulated links)."""
        ...

    def until(self, t: float) -> float:
        """Seconds left until clock time ``t`` (<= 0: due)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at clock time ``t`` (at once if it has passed)."""
        ...

    def link_sender(self, link: Link, publish: Publish, header: MakeHeader) -> LinkSender:
        """The sender for ``link`` in this clock's time base; ``publish`` puts bytes on the wire and
        ``header(step)`` makes the header of an Envelope."""
        ...


class LockstepClock:
    """Virtual time: each step's window closes when its command (or Envelope) arrives, never by the clock."""

    def __init__(self, dt: float, deadline_frac: float):
        self.dt, self.deadline_frac = dt, deadline_frac
        self._now = 0.0

    def now(self) -> float:
        return self._now

    def start(self, step: int) -> None:
        self._now = step * self.dt

    def tick_at(self, step: int) -> float:
        return step * self.dt

    def deadline(self, step: int) -> float | None:
        return None

    def cutoff(self, step: int) -> float:
        return (step + self.deadline_frac) * self.dt

    def until(self, t: float) -> float:
        return 0.0  # virtual time passes at once

    def sleep_until(self, t: float) -> None:
        self._now = max(self._now, t)

    def link_sender(self, link: Link, publish: Publish, header: MakeHeader) -> LinkSender:
        return LockstepSender(link, publish, header)


class RealtimeClock:
    """Monotonic time: a tick every ``period`` seconds, the window closing ``deadline_frac * period`` later."""

    def __init__(self, period: float, deadline_frac: float, *, monotonic: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep):
        if not period > 0:
            raise ValueError(f"period: expected > 0 s, got {period!r}")
        self.period, self.deadline_frac = period, deadline_frac
        self._monotonic, self._sleep = monotonic, sleep
        self.t0 = monotonic()
        self.origin: float | None = None  # align(): ticks on the grid origin + k * period

    def now(self) -> float:
        return self._monotonic()

    def align(self, origin: float) -> None:
        """Tick on the grid ``origin + k * period`` from the next :meth:`start` on (an agent host's agents then
        tick together: one observation batch per tick, agent/host.py); a start waits for the next grid point."""
        self.origin = float(origin)

    def start(self, step: int) -> None:
        t0 = self._monotonic() - self.period * step
        if self.origin is not None:  # the next grid point (less than one period later)
            t0 = self.origin + math.ceil((t0 - self.origin) / self.period - 1e-9) * self.period
        self.t0 = t0

    def tick_at(self, step: int) -> float:
        return self.t0 + step * self.period

    def deadline(self, step: int) -> float | None:
        return self.tick_at(step) + self.deadline_frac * self.period

    def cutoff(self, step: int) -> float:
        return self.tick_at(step) + self.deadline_frac * self.period

    def until(self, t: float) -> float:
        return t - self._monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - self._monotonic()
        if delay > 0:
            self._sleep(delay)

    def link_sender(self, link: Link, publish: Publish, header: MakeHeader) -> LinkSender:
        return RealtimeSender(link, publish, self._monotonic)


def make_clock(kind: str, dt: float, deadline_frac: float, time_scale: float = 1.0) -> Clock:
    """The clock named on the command line (``--clock``, ``--time-scale``)."""
    if kind == "lockstep":
        return LockstepClock(dt, deadline_frac)
    if kind == "realtime":
        if not time_scale > 0:
            raise ValueError(f"time scale: expected > 0, got {time_scale!r}")
        return RealtimeClock(dt / time_scale, deadline_frac)
    raise ValueError(f"clock: expected one of {', '.join(CLOCKS)}, got {kind!r}")
