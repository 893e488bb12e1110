"""``cmda coordinator SCENARIO``: the coordinator node, by hand, on this machine or another."""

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
    p.add_argument("--ready-file", help=argparse.SUPPRESS)  # written once the node serves (for the launcher)


def _size_limits(exp) -> dict[str, int]:
    """Per-key payload bounds for the router: an observation (in its envelope) and a telemetry message."""
    from cmda.wire.batches import MAX_BATCH, observation_batch_bytes
    from cmda.wire.validate import Shapes

    shapes = [Shapes(a.model.d, a.model.m, a.mpc.horizon) for a in exp.agents]
    obs = max(max(Shapes.envelope_bytes(s.observation_bytes), s.status_bytes) for s in shapes)
    big = Shapes(max(s.d for s in shapes), max(s.m for s in shapes), max(s.horizon for s in shapes))
    return {"obs/*": obs, "obsb/*": observation_batch_bytes(MAX_BATCH, big), "tel/**": TELEMETRY_BYTES}


def _open(args: argparse.Namespace, exp, rid: str):
    """The coordinator's session: a mutual-TLS router with the run's ACL (``--tls``), or plain peers; the
    expected sessions and the hosts' agents (host -> the agents its certificate names; None: insecure)."""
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
    agents = [a.id for a in exp.agents]
    listen = args.listen or [DEFAULT_TLS_ENDPOINT]
    tr = open_secure("coordinator", args,
                     lambda: security.router_settings(rid, rc, listen, agents, size_limits=_size_limits(exp),
                                                      lease_ms=int(round(exp.runtime.lease * 1000))),
                     what=security.COORDINATOR)
    print(f"coordinator: mutual TLS on {', '.join(listen)} with the access-control list of run {rid} "
          f"(certificates {rc.dir})", flush=True)
    ids = security.identities_from_certs(rc, agents)
    return tr, ids.expected(), {h: hosted for h, (_, _, hosted) in ids.hosts.items()}


PREPARE_ALL = 20          # fleets up to this size are prepared whole before serving
PREPARE_BUDGET_S = 10.0   # larger ones for this long; then serving starts


def run(args: argparse.Namespace) -> int:
    from cmda.node.clock import make_clock
    from cmda.transport.emulated import coordinator_downlinks
    from cmda.wire import keys
    from coordinator.node import CoordinatorNode

    exp = load_experiment(args.scenario, args.seed)
    rid = run_id(args.run_id or exp.name)
    try:
        clock = make_clock(args.clock, exp.dt, exp.runtime.deadline, args.time_scale)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    stop = stop_event()
    tr, sessions, hosts = _open(args, exp, rid)
    try:
        try:
            downlinks = coordinator_downlinks(exp, args.replay_links)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        node = CoordinatorNode(exp, tr, rid, clock=clock, adapt=not args.no_adapt, downlinks=downlinks,
                               sessions=sessions, record_dir=Path(args.record_dir) if args.record_dir else None,
                               hosts=hosts)
        print(f"coordinator: run {rid}, serving {[a.id for a in exp.agents]} (incarnation {node.incarnation})"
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
    finally:
        tr.close()
    if node.failed:
        print(f"cmda coordinator: {node.failed}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK if node.done else ExitCode.INTERRUPTED
