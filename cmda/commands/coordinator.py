"""``cmda coordinator SCENARIO``: the coordinator node, by hand, on this machine or another.

``--shard k/N``: one of ``N`` coordinators of a sharded fleet (:mod:`cmda.harness.shards`): it resolves, designs
and serves only the ``k``-th slice of the agents; shard 1 is the run's router, the others its clients
(``--connect``; secured: as ``coordinator-s<k>``, whose certificate names its agents)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cmda.commands.base import (
    DEFAULT_ENDPOINT,
    DEFAULT_TLS_ENDPOINT,
    CliError,
    ExitCode,
    add_await_dashboard,
    add_zenoh_arguments,
    await_dashboard,
    load_certs,
    load_experiment,
    open_secure,
    open_zenoh,
    own_key,
    run_id,
    stop_event,
)

TELEMETRY_BYTES = 1 << 16  # a secured router's bound on one telemetry payload from a remote session


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario")
    add_zenoh_arguments(p)
    p.add_argument("--record-dir", metavar="DIR", help="write the node's record here when it finishes")
    p.add_argument("--no-adapt", action="store_true")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="the agents' clock (decides how emulated links deliver)")
    add_await_dashboard(p)
    p.add_argument("--resume", action="store_true",
                   help="this coordinator replaces one that crashed or was stopped: it rebuilds each agent's "
                        "controller from what the agent reports (its join state, step and held plan) and adds a "
                        "piece to --record-dir's records (a fresh coordinator does the same for an agent that "
                        "joins mid-run; --resume also says so when it starts)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="S",
                   help="realtime: the agents' --time-scale (bounds the steps an observation may skip)")
    p.add_argument("--shard", metavar="k/N",
                   help="serve only the k-th of N slices of the agents (scenario order; cmda run --shards N starts "
                        "all N): shard 1 listens (the router), the others --connect to it")
    p.add_argument("--linger", action="store_true",
                   help="once its agents are done, keep the session open (route) until SIGTERM: shard 1 of a sharded "
                        "run is the router of the others, which may still be serving")
    p.add_argument("--ready-file", help=argparse.SUPPRESS)  # written once the node serves (for the launcher)


def _size_limits(exp) -> dict[str, int]:
    """Per-key payload bounds for the router: an observation (in its envelope) and a telemetry message."""
    from cmda.wire.batches import MAX_BATCH, observation_batch_bytes
    from cmda.wire.validate import Shapes

    shapes = [Shapes(a.model.d, a.model.m, a.mpc.horizon) for a in exp.agents]
    obs = max(max(Shapes.envelope_bytes(s.observation_bytes), s.status_bytes) for s in shapes)
    big = Shapes(max(s.d for s in shapes), max(s.m for s in shapes), max(s.horizon for s in shapes))
    return {"obs/*": obs, "obsb/*": observation_batch_bytes(MAX_BATCH, big), "tel/**": TELEMETRY_BYTES}


def _open(args: argparse.Namespace, exp, rid: str, shard=None, fleet: list[str] | None = None):
    """The coordinator's session: a mutual-TLS router with the run's ACL (``--tls``), or plain peers; the
    expected sessions and the hosts' agents (host -> the agents its certificate names; None: insecure). A shard
    ``k >= 2``: a mutual-TLS client of shard 1 (``fleet``: every agent of the run, for the router's ACL)."""
    if args.tls and shard is not None and not shard.router:
        return _open_shard_client(args, exp, shard)
    if not args.tls:
        # by hand, the coordinator listens on tcp/127.0.0.1:7447 unless told where (or given a config)
        tr = open_zenoh("coordinator", args, lease_s=exp.runtime.lease,
                        listen_default=None if (args.connect or args.zenoh_config) else [DEFAULT_ENDPOINT])
        return tr, None, None
    from cmda.transport import security

    if args.connect:
        raise CliError("--connect: with --tls the coordinator is the router; expected --listen tls/HOST:PORT only")
    from dataclasses import replace

    rc = load_certs(args)
    rc = replace(rc, coordinator=own_key(args, rc.coordinator))
    agents = fleet or [a.id for a in exp.agents]
    listen = args.listen or [DEFAULT_TLS_ENDPOINT]
    tr = open_secure("coordinator", args,
                     lambda: security.router_settings(rid, rc, listen, agents, size_limits=_size_limits(exp),
                                                      lease_ms=int(round(exp.runtime.lease * 1000))),
                     what=security.COORDINATOR)
    print(f"coordinator: mutual TLS on {', '.join(listen)} with the access-control list of run {rid} "
          f"(certificates {rc.dir})", flush=True)
    ids = security.identities_from_certs(rc, agents)
    return tr, ids.expected(), {h: hosted for h, (_, _, hosted) in ids.hosts.items()}


SHARD_OPEN_S = 120.0  # a shard k >= 2 waits this long for shard 1's router (started at once, it loads its own agents)


def _open_shard_client(args: argparse.Namespace, exp, shard):
    """Shard ``k >= 2``: a mutual-TLS client of shard 1's router as ``coordinator-s<k>``, whose certificate must name
    exactly the agents it serves (else the router would drop what it sends them)."""
    from cmda.commands.base import open_tls_client

    hosts: dict[str, tuple[str, ...]] = {}

    def pick(rc):
        hosts.update({h: a for h, a in rc.host_agents.items() if a and set(a) <= set(shard.agents)})  # its hosts
        files = rc.shards.get(shard.index)
        if files is None:
            raise CliError(f"--tls {rc.dir}: expected a certificate {shard.identity}.pem for shard {shard.spec}, got "
                           f"shards {sorted(rc.shards)}")
        if set(rc.shard_agents.get(shard.index, ())) != set(shard.agents):
            raise CliError(f"--shard {shard.spec}: {shard.identity}.pem does not name this shard's agents "
                           f"({len(shard.agents)}); make the certificates for this split (cmda certs --shards)")
        return files, shard.identity

    tr, connect, identity = open_tls_client(f"coordinator-{shard.name}", args, "a coordinator shard", pick,
                                            open_timeout_s=SHARD_OPEN_S, lease_s=exp.runtime.lease)
    print(f"coordinator: shard {shard.spec}: mutual TLS to {', '.join(connect)} as {identity}", flush=True)
    return tr, None, hosts  # the router (shard 1) watches the sessions


PREPARE_ALL = 20          # fleets up to this size are prepared whole before serving
PREPARE_BUDGET_S = 10.0   # larger ones for this long; then serving starts


def run(args: argparse.Namespace) -> int:
    from cmda.node.clock import make_clock
    from cmda.transport.emulated import coordinator_downlinks
    from cmda.wire import keys
    from coordinator.node import CoordinatorNode

    shard, fleet = None, None
    if args.shard:
        from cmda.harness.shards import select
        from cmda.scenario.errors import ScenarioError

        try:
            shard, fleet = select(args.scenario, args.shard)
        except ScenarioError as exc:
            raise CliError(str(exc)) from None
        except ValueError as exc:
            raise CliError(f"--shard: {exc}") from None
    exp = load_experiment(args.scenario, args.seed, agents=list(shard.agents) if shard else None, flag="--shard")
    rid = run_id(args.run_id or exp.name)
    try:
        clock = make_clock(args.clock, exp.dt, exp.runtime.deadline, args.time_scale)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    stop = stop_event()
    tr, sessions, hosts = _open(args, exp, rid, shard, fleet)
    try:
        try:
            downlinks = coordinator_downlinks(exp, args.replay_links)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        node = CoordinatorNode(exp, tr, rid, clock=clock, adapt=not args.no_adapt, downlinks=downlinks,
                               sessions=sessions, record_dir=Path(args.record_dir) if args.record_dir else None,
                               hosts=hosts,
                               **({"record_name": shard.record, "fleet": frozenset(fleet)} if shard else {}))
        from cmda.scenario.ids import compact

        print(f"coordinator: run {rid}, {'shard ' + shard.spec + ', ' if shard else ''}serving "
              f"{compact([a.id for a in exp.agents])} (incarnation {node.incarnation})"
              + (", resuming: controllers are rebuilt from the agents' reports" if args.resume else ""), flush=True)
        if not args.resume:  # the governors and MPCs before the agents start: a first command never waits for them
            # (a large fleet: for PREPARE_BUDGET_S, the others while idle or at their join, issue #22)
            node.prepare(None if len(exp.agents) <= PREPARE_ALL else PREPARE_BUDGET_S)
        if args.ready_file:
            Path(args.ready_file).write_text(f"{node.incarnation}\n")
        # before its first telemetry, but never while an agent waits (a message of an agent in the inbox)
        await_dashboard(tr, keys.telemetry(rid, "coordinator", keys.COORDINATOR), args.await_dashboard,
                        "coordinator", stop, give_up=node.agent_waiting)
        node.run(stop)
        if args.record_dir:
            node.save(Path(args.record_dir))
        for e in node.events:
            print(f"coordinator: {e['level']}: {e['text']}", flush=True)
        if args.linger and node.done and not stop.is_set():
            print("coordinator: its agents are done; routing for the others until stopped (--linger)", flush=True)
            stop.wait()
    finally:
        tr.close()
    if node.failed:
        print(f"cmda coordinator: {node.failed}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK if node.done else ExitCode.INTERRUPTED
