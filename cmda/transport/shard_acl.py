"""The access-control rules of a coordinator shard's session (cmda.harness.shards, docs/security.md).

Shard ``k >= 2`` of a sharded fleet is a client of the router (shard 1) with identity ``coordinator-s<k>``;
its certificate names its agents (the HOSTED_AGENTS extension). It may receive only those agents'
observations and liveliness tokens, publish only their commands (and their design and downlink
telemetry), the coordinator's ticks and events, and declare a coordinator incarnation token. An
incarnation token alone commands nobody: an agent follows the incarnation whose commands reach it
(``agent/gate.py``), and only its own shard's can.
"""

from __future__ import annotations

from collections.abc import Sequence

from cmda.wire.keys import COORDINATOR, ROOT

NOBODY = "-"  # a key chunk no agent has: an empty list of key expressions is not a valid rule


def _k(run: str, *chunks: str) -> str:
    return "/".join((ROOT, run, *chunks))


def shard_rules(run: str, agents: Sequence[str],
                hosts: Sequence[str] = ()) -> list[tuple[str, Sequence[str], str, Sequence[str]]]:
    """What a coordinator shard's session may do: receive its agents' observations and liveliness, publish
    their commands, design and link telemetry, and the coordinator's ticks, events and incarnation token; with
    ``hosts`` (those of its agents' hosts), their batches too: ``obsb/<host>`` in, ``cmdb/<host>`` out."""
    own = [k for a in agents
           for k in (_k(run, "cmd", a), _k(run, "tel", "design", a), _k(run, "tel", "link", f"{a}-down"))]
    shared = [_k(run, "tel", "coordinator", COORDINATOR), _k(run, "tel", "event", COORDINATOR)]
    return [
        ("put", ["put"], "ingress", [*own, *shared, *(_k(run, "cmdb", h) for h in hosts)]),
        ("sub", ["declare_subscriber"], "ingress", [_k(run, "obs", "*"), _k(run, "obsb", "*")]),
        ("rx", ["put"], "egress", [*(_k(run, "obs", a) for a in agents), *(_k(run, "obsb", h) for h in hosts)]
         or [_k(run, "obs", NOBODY)]),
        ("token", ["liveliness_token"], "ingress", [_k(run, "alive", COORDINATOR, "*")]),
        ("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [_k(run, "alive", "agent", "*")]),
        ("watch_rx", ["liveliness_token"], "egress", [_k(run, "alive", "agent", a) for a in agents]
         or [_k(run, "alive", "agent", NOBODY)]),
        ("decl_rx", ["declare_subscriber"], "egress", [_k(run, "**")]),
    ]
