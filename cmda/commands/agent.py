"""``cmda agent SCENARIO --id ID``: one agent node, or many in one process (``--id a1-a500``, ``a1-a3,a7``).

With several ids the process is a *host* (agent/host.py): one Zenoh session, one node per agent
(its own state, law, buffer, record, keys and state file ``--state-dir DIR/agent-<id>.npz``), their
steps applied together, vectorized where the model allows. Only those agents of the scenario are
resolved. Secured (``--tls``), a host presents the certificate of ``--host NAME`` (``host-NAME``), whose
access-control rules cover exactly its agents' keys (docs/security.md).
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from cmda.commands.base import (
    CliError,
    ExitCode,
    add_await_dashboard,
    add_zenoh_arguments,
    await_dashboard,
    load_experiment,
    open_tls_client,
    open_zenoh,
    positive_steps,
    run_id,
    stop_event,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario")
    p.add_argument("--id", required=True, metavar="IDS",
                   help="an agent of the scenario, or several: ranges and lists (a1-a500, a1-a3,a7) hosted in this "
                        "process on one Zenoh session")
    p.add_argument("--host", metavar="NAME", help="with --tls: present the host certificate host-NAME.pem (its "
                   "agents must include every --id); default with several ids: the one host whose agents they are")
    add_zenoh_arguments(p)
    p.add_argument("--record-dir", metavar="DIR")
    p.add_argument("--no-adapt", action="store_true")
    p.add_argument("--steps", type=int)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--wait", type=float, default=120.0,
                   help="seconds to wait for the coordinator (with --tls: for its router, then for its token)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--state-file", metavar="FILE.npz",
                   help="one agent: persist (step, x, K) after every step and resume from it after a restart")
    g.add_argument("--state-dir", metavar="DIR",
                   help="the same for every agent of this process: DIR/agent-<id>.npz for one agent, one file "
                        "DIR/host-<host>.npz for a host of several (rewritten at most once per dt)")
    add_await_dashboard(p)


def run(args: argparse.Namespace) -> int:
    from cmda.node.clock import make_clock
    from cmda.transport.emulated import agent_uplink
    from cmda.wire import keys

    positive_steps(args.steps)
    exp = load_experiment(args.scenario, args.seed, agents=args.id, flag="--id")
    ids = [a.id for a in exp.agents]
    if args.state_file and len(ids) > 1:
        raise CliError(f"--state-file: expected one agent (got {len(ids)}); use --state-dir DIR for several")
    try:
        make_clock(args.clock, exp.dt, exp.runtime.deadline, args.time_scale)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    rid = run_id(args.run_id or exp.name)
    who = f"agent {ids[0]}" if len(ids) == 1 else f"host {args.host or ''} ({len(ids)} agents)".replace("  ", " ")
    stop = stop_event()
    tr = _open(args, ids, exp.runtime.lease)
    try:
        try:
            uplinks = {a: agent_uplink(exp, a, args.replay_links) for a in ids}
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        record_dir = Path(args.record_dir) if args.record_dir else None
        if args.state_dir and len(ids) > 1:  # a host: one file for all its agents (agent/hoststate.py)
            files = {}
        elif args.state_dir:
            files = {ids[0]: Path(args.state_dir) / f"agent-{ids[0]}.npz"}
        else:
            files = {ids[0]: Path(args.state_file)} if args.state_file else {}
        if len(ids) == 1:
            from agent.node import AgentNode

            node = AgentNode(exp, ids[0], tr, rid, clock=make_clock(args.clock, exp.dt, exp.runtime.deadline,
                                                                    args.time_scale),
                             adapt=not args.no_adapt, steps=args.steps, uplink=uplinks[ids[0]],
                             state_file=files.get(ids[0]), record_dir=record_dir)
            nodes, driver = [node], node
        else:
            from agent.host import AgentHost

            driver = AgentHost(exp, ids, tr, rid, clock=lambda: make_clock(args.clock, exp.dt, exp.runtime.deadline,
                                                                           args.time_scale),
                               adapt=not args.no_adapt, steps=args.steps, uplinks=uplinks,
                               state_file=(Path(args.state_dir) / f"host-{args.host or ids[0]}.npz"
                                           if args.state_dir else None),
                               record_dir=record_dir, host=args.host or ids[0])
            nodes = driver.nodes
        try:
            back = driver.resume() if len(ids) > 1 else [n for n in nodes if n.resume()]
        except (ValueError, OSError, KeyError) as exc:
            raise CliError(f"--state-{'file' if args.state_file else 'dir'}: {exc}") from None
        resumed = [f"{node.sender} at step {node.resumed_from}" for node in back]
        if resumed:
            print(f"{who}: resumed {', '.join(resumed[:5])}{' ...' if len(resumed) > 5 else ''} "
                  f"({len(resumed)} of {len(nodes)}; learned weights restored)", flush=True)
        # wait for a coordinator's liveliness token before starting (agents may start first); the node's own
        # watch sets it, after it has queued the token for its incarnation gate
        t_end = time.monotonic() + args.wait
        for node in nodes:
            seen = node.coordinator_seen
            while not seen.is_set() and not stop.is_set():
                if time.monotonic() > t_end:
                    raise CliError(f"{who}: no coordinator for run {rid!r} within {args.wait:g} s")
                seen.wait(0.1)
        # its first telemetry (AgentInfo) goes out at start: let a dashboard's subscription reach us first
        await_dashboard(tr, keys.telemetry(rid, "agent_info", ids[0]), args.await_dashboard, who, stop)
        if stop.is_set():
            return ExitCode.INTERRUPTED
        if len(ids) > 1:
            print(f"{who}: hosting {len(ids)} agents on one session", flush=True)
        runner = threading.Thread(target=driver.run, args=(stop,), daemon=True)
        runner.start()
        while runner.is_alive() and not stop.is_set():
            runner.join(0.1)
        if record_dir is not None:  # streamed all along: this closes each piece with its counters
            for node in nodes:
                node.save(record_dir)
        for node in nodes:
            for e in node.events:
                print(f"agent {node.sender}: {e['level']}: {e['text']}", flush=True)
        if len(ids) > 1:
            print(f"{who}: {driver.counters()}", flush=True)
    finally:
        tr.close()
    return ExitCode.OK if all(n.done for n in nodes) else ExitCode.INTERRUPTED


def _open(args: argparse.Namespace, ids: list[str], lease_s: float):
    """The process's session: a mutual-TLS client of the coordinator's router (``--tls``: as the agent, or as
    the host whose certificate covers every agent of ``ids``), or a plain peer."""
    name = f"agent-{ids[0]}" if len(ids) == 1 else f"host-{args.host or ids[0]}"
    if not args.tls:
        return open_zenoh(name, args, listen_default=None, lease_s=lease_s)
    from cmda.transport import security

    def pick(rc):
        if args.host is None and len(ids) == 1 and ids[0] in rc.agents:
            return rc.agents[ids[0]], security.agent_identity(ids[0])
        covering = [h for h, hosted in rc.host_agents.items() if set(ids) <= set(hosted)]
        host = args.host or (covering[0] if len(covering) == 1 else None)
        if host is None:
            raise CliError(f"--tls {rc.dir}: expected a certificate for agent {ids[0]} "
                           f"({security.agent_identity(ids[0])}.pem) or a host certificate covering "
                           f"{'it' if len(ids) == 1 else 'all ' + str(len(ids))} (--host NAME), got agents "
                           f"{sorted(rc.agents)[:8]} and hosts {sorted(rc.hosts)}")
        if host not in rc.hosts:
            raise CliError(f"--host: expected one of the hosts of --tls {rc.dir} ({sorted(rc.hosts)}), got {host!r}")
        missing = [a for a in ids if a not in set(rc.host_agents.get(host, ()))]
        if missing:
            raise CliError(f"--host {host}: its certificate does not cover {missing[0]!r} ({len(missing)} of the "
                           f"--id agents); the coordinator would drop everything they send")
        return rc.hosts[host], security.host_identity(host)

    tr, connect, identity = open_tls_client(name, args, "an agent", pick, open_timeout_s=args.wait,
                                            lease_s=lease_s)
    print(f"{'agent ' + ids[0] if len(ids) == 1 else 'host'}: mutual TLS to {', '.join(connect)} as {identity}",
          flush=True)
    return tr
