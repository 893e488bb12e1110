"""The subcommands of ``cmda``: one module each, imported only when it runs (pip's registry).

Every module has ``add_arguments(parser)`` and ``run(args) -> int``; they share only
:mod:`cmda.commands.base` (an import-linter contract keeps it so). :mod:`cmda.cli` dispatches.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CommandInfo:
    module: str
    summary: str


COMMANDS: dict[str, CommandInfo] = {
    "run": CommandInfo("cmda.commands.run",
                       "run a scenario (coordinator + one process per agent over Zenoh by default)"),
    "check": CommandInfo("cmda.commands.check", "evaluate the paper's assumptions for a scenario"),
    "sweep": CommandInfo("cmda.commands.sweep",
                         "the intermittent-channel study: loss rate, burstiness and outages x fallback policy"),
    "reproduce": CommandInfo("cmda.commands.reproduce",
                             "rerun the paper's examples, write docs/reproduction.md's tables, check the claims"),
    "coordinator": CommandInfo("cmda.commands.coordinator", "run the coordinator node"),
    "agent": CommandInfo("cmda.commands.agent", "run one agent node"),
    "dashboard": CommandInfo("cmda.commands.dashboard", "attach the Rerun dashboard to a running deployment"),
    "certs": CommandInfo("cmda.commands.certs", "make a CA and one certificate per node for --tls DIR"),
}
