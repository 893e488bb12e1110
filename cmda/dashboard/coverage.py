"""What a dashboard received of a run, per agent: counts, step ranges, and what it missed.

:class:`Coverage` takes the same decoded telemetry as the mapping (:mod:`cmda.dashboard.mapping`)
and keeps, per agent, how many ``AgentTelemetry`` and ``CoordinatorTelemetry`` rows arrived, the
first and last step of each, the link rows, and whether the one-shot ``AgentInfo`` and
``DesignInfo`` were seen. A dashboard that attaches after an agent has started (its first row is
at a step after the agent's first: 0, or the step its ``AgentInfo`` names) gets one
:class:`~cmda.dashboard.mapping.LogLine` saying what it missed; so does one that never got the
``AgentInfo`` (bounds and −W are then not shown). :meth:`Coverage.summary` is the dashboard's
closing report (plain JSON data), :func:`describe` its one line per agent. No clock, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cmda.dashboard.mapping import LogLine, entity_name
from cmda.wire import messages as msg


@dataclass
class _Range:
    """Rows of one stream: how many, and the first and last step seen."""

    count: int = 0
    first: int | None = None
    last: int | None = None

    def add(self, step: int) -> bool:
        """Count one row; True if it is the first one."""
        self.count += 1
        first = self.first is None
        if first or step < self.first:  # type: ignore[operator]
            self.first = step
        if self.last is None or step > self.last:
            self.last = step
        return first

    def as_dict(self) -> dict[str, int | None]:
        span = 0 if self.first is None or self.last is None else self.last - self.first + 1
        return {"count": self.count, "first_step": self.first, "last_step": self.last,
                "gaps": max(0, span - self.count)}


@dataclass
class _Agent:
    agent: _Range
    coordinator: _Range
    link: int = 0
    info_step: int | None = None   # the step AgentInfo named (the agent's first step), if one arrived
    design: bool = False
    late_from: int | None = None   # the first step this dashboard got, if it attached late


class Coverage:
    """Per-agent accounting of a run's telemetry (module doc); :meth:`add` returns the notes to log."""

    def __init__(self) -> None:
        self._agents: dict[str, _Agent] = {}
        self.events = 0

    def _get(self, name: str) -> _Agent:
        a = entity_name(name)
        st = self._agents.get(a)
        if st is None:
            st = self._agents[a] = _Agent(_Range(), _Range())
        return st

    def add(self, m: object) -> list[LogLine]:
        """Account for one decoded message of this run; the notes (late attach, no AgentInfo) it causes."""
        if isinstance(m, msg.AgentTelemetry):
            return self.add_row("agent", m.header.sender, m.header.step)
        elif isinstance(m, msg.CoordinatorTelemetry):
            if m.agent:
                self.add_row("coordinator", m.agent, m.header.step)
        elif isinstance(m, msg.LinkTelemetry):
            self.add_row("link", m.link.partition("/")[0], m.header.step)
        elif isinstance(m, msg.AgentInfo):
            st = self._get(m.header.sender)
            if st.info_step is None:
                st.info_step = int(m.header.step)
        elif isinstance(m, msg.DesignInfo):
            self._get(m.agent).design = True
        elif isinstance(m, msg.Event):
            self.events += 1
        return []

    def add_row(self, kind: str, agent: str, step: int) -> list[LogLine]:
        """One ``agent``, ``coordinator`` or ``link`` row of ``agent`` at ``step`` (also one known from its
        header only: the fleet view's sampling, :mod:`cmda.dashboard.peek`); the notes it causes."""
        a = entity_name(agent)
        st = self._get(a)
        if kind == "agent":
            if st.agent.add(int(step)):
                return self._first_row(a, st, int(step))
        elif kind == "coordinator":
            st.coordinator.add(int(step))
        elif kind == "link":
            st.link += 1
        return []

    def _first_row(self, a: str, st: _Agent, step: int) -> list[LogLine]:
        expected = st.info_step if st.info_step is not None else 0
        notes = []
        if step > expected:
            st.late_from = step
            notes.append(LogLine(step, f"[dashboard] attached late: {a} from step {step} "
                                       f"(missed steps {expected}..{step - 1})", "WARN"))
        if st.info_step is None:
            notes.append(LogLine(step, f"[dashboard] no AgentInfo from {a}: its bounds X, U and −W are not shown",
                                 "WARN"))
        return notes

    @property
    def agents(self) -> list[str]:
        return sorted(self._agents)

    def __len__(self) -> int:  # the agents seen
        return len(self._agents)

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per agent: ``agent`` and ``coordinator`` rows (count, first/last step, gaps), ``link`` rows,
        ``agent_info`` (the step it named, or None), ``design`` (bool), ``late_from`` (or None)."""
        return {a: {"agent": st.agent.as_dict(), "coordinator": st.coordinator.as_dict(), "link": st.link,
                    "agent_info": st.info_step, "design": st.design, "late_from": st.late_from}
                for a, st in sorted(self._agents.items())}


def describe(agent: str, s: dict[str, Any]) -> str:
    """One line of the closing report, e.g. ``a1: agent=300 (steps 0..299, gaps 0) coordinator=300 (...)``."""

    def rng(r: dict[str, Any]) -> str:
        if not r["count"]:
            return "0"
        return f"{r['count']} (steps {r['first_step']}..{r['last_step']}, gaps {r['gaps']})"

    late = f" attached late (from step {s['late_from']})" if s.get("late_from") is not None else ""
    return (f"{agent}: agent={rng(s['agent'])} coordinator={rng(s['coordinator'])} link={s['link']} "
            f"info={'yes' if s['agent_info'] is not None else 'no'} design={'yes' if s['design'] else 'no'}{late}")
