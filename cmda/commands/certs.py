"""``cmda certs DIR --agents a1,a2``: a certificate authority and one certificate per node, for ``--tls DIR``.

Writes ``ca.pem``, ``coordinator.pem/.key``, ``agent-<id>.pem/.key`` per agent and
``observer-<name>.pem/.key`` per observer (private keys mode 0600, the directory 0700); the CA's
private key is not kept unless ``--keep-ca-key``. ``--hosts`` adds the coordinator's addresses to
every certificate's subjectAltName (agents on other machines verify the name they dial). ``--shards N``
adds ``coordinator-s<k>.pem/.key`` for shards 2..N of a sharded fleet (``cmda coordinator --shard k/N``),
each naming its slice of ``--agents`` (in the scenario's order: :mod:`cmda.harness.shards`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cmda.commands.base import CliError, ExitCode


def _names(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="the directory to write (made with mode 0700; files in it are replaced)")
    p.add_argument("--agents", required=True, metavar="A1,A2",
                   help="the scenario's agent ids, comma-separated (one certificate each)")
    p.add_argument("--observers", default="dashboard", metavar="NAMES",
                   help="observers (read-only telemetry), comma-separated (default: dashboard)")
    p.add_argument("--hosts", default="", metavar="H1,H2",
                   help="the coordinator's addresses or DNS names the others dial, besides localhost and 127.0.0.1")
    p.add_argument("--host", action="append", default=[], metavar="NAME=IDS", dest="agent_hosts",
                   help="an agent host: one certificate host-NAME for the agents IDS (a1-a250,a7), which it hosts in "
                        "one process (cmda agent --id IDS --host NAME); repeatable; those agents get no certificate "
                        "of their own")
    p.add_argument("--shards", type=int, default=1, metavar="N",
                   help="a fleet served by N coordinators (cmda coordinator --shard k/N): one certificate "
                        "coordinator-s<k> per shard k >= 2, naming its agents (--agents must be in scenario order)")
    p.add_argument("--days", type=float, default=30.0, help="validity in days (default 30)")
    p.add_argument("--keep-ca-key", action="store_true",
                   help="also write ca.key (mode 0600), to add certificates later; by default it is discarded")


def run(args: argparse.Namespace) -> int:
    from cmda.scenario.ids import expand
    from cmda.transport.certs import DEFAULT_HOSTS, write_run_certs

    agents, observers, hosts = expand(args.agents), _names(args.observers), _names(args.hosts)
    if not agents:
        raise CliError("--agents: expected a comma-separated list of agent ids, e.g. a1,a2, got none")
    groups = {}
    for spec in args.agent_hosts:
        name, sep, ids = spec.partition("=")
        if not sep or not name or not expand(ids):
            raise CliError(f"--host: expected NAME=IDS (e.g. h1=a1-a250), got {spec!r}")
        groups[name] = expand(ids)
    if not args.days > 0:
        raise CliError(f"--days: expected > 0, got {args.days:g}")
    from cmda.harness.shards import split

    try:
        shards = {s.index: s.agents for s in split(agents, args.shards)[1:]}
    except ValueError as exc:
        raise CliError(f"--shards: {exc}") from None
    try:
        rc = write_run_certs(Path(args.dir), agents, observers, hosts=hosts, days=args.days,
                             keep_ca_key=args.keep_ca_key, agent_hosts=groups, shard_agents=shards)
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None
    kept = "its private key is in ca.key (0600)" if args.keep_ca_key else "its private key was not kept"
    print(f"wrote {rc.ca} (the run's CA; {kept})")
    for n in (rc.coordinator, *rc.shards.values(), *rc.agents.values(), *rc.hosts.values(), *rc.observers.values()):
        print(f"  {n.identity:28s} {n.cert.name}  {n.key.name} (0600)")
    print(f"subjectAltName of every certificate: {', '.join(dict.fromkeys((*DEFAULT_HOSTS, *hosts)))}")
    print("copy ca.pem and a node's own .pem and .key to its host; never another node's key")
    return ExitCode.OK
