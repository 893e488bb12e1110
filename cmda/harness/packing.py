"""How ``cmda run`` packs agents into processes (issue #22).

The rule (``runtime.agents_per_process``, ``cmda run --agents-per-process N``): ``N = 1`` is one process
and one Zenoh session per agent, as before; ``N > 1`` puts up to ``N`` agents, in scenario order, into
each *host* process (``cmda agent --id a1-a250 --host h1``: one session, the agents stepped together).
``auto`` (the default) keeps one process per agent up to :data:`AUTO_SINGLE_MAX` agents and above
that packs them into :data:`AUTO_HOSTS` hosts: on this 2-core machine a process per agent stops
keeping up at about 20 agents (issue #22's table), while a handful of hosts keeps the launcher's and
the kernel's per-process cost (a Python interpreter and a Zenoh session each, ~60 MB and ~1 s of
start-up) constant in ``M``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

AUTO_SINGLE_MAX = 16  # auto: up to this many agents, one process each
AUTO_HOSTS = 4        # auto: above it, this many host processes


@dataclass(frozen=True)
class Group:
    """One agent process: ``host`` None for an agent alone in its process (its own identity), else the host's
    name (identity ``host-<name>``)."""

    host: str | None
    agents: tuple[str, ...]

    @property
    def name(self) -> str:
        """The process's name in the launcher's messages and logs."""
        return f"host {self.host}" if self.host is not None else f"agent {self.agents[0]}"

    @property
    def log(self) -> str:
        return f"host-{self.host}.log" if self.host is not None else f"agent-{self.agents[0]}.log"


def per_process(n_agents: int, requested: int | None) -> int:
    """Agents per process for ``n_agents`` agents (``requested`` None: auto)."""
    if requested is not None:
        if requested < 1:
            raise ValueError(f"agents per process: expected >= 1, got {requested}")
        return int(requested)
    if n_agents <= AUTO_SINGLE_MAX:
        return 1
    return math.ceil(n_agents / AUTO_HOSTS)


def pack(agent_ids: Sequence[str], requested: int | None = None) -> list[Group]:
    """The processes of a run: contiguous slices of the agents in scenario order."""
    n = per_process(len(agent_ids), requested)
    if n == 1:
        return [Group(None, (a,)) for a in agent_ids]
    return [Group(f"h{k + 1}", tuple(agent_ids[i:i + n])) for k, i in enumerate(range(0, len(agent_ids), n))]
