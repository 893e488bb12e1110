"""``cmda coordinator SCENARIO``: the coordinator node, by hand, on this machine or another."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cmda.commands.base import (
    DEFAULT_ENDPOINT,
    CliError,
    ExitCode,
    add_await_dashboard,
    add_zenoh_arguments,
    await_dashboard,
    load_experiment,
    open_zenoh,
    run_id,
    stop_event,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario")
    add_zenoh_arguments(p)
    p.add_argument("--record-dir", metavar="DIR", help="write the node's record here when it finishes")
    p.add_argument("--no-adapt", action="store_true")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="the agents' clock (decides how emulated links deliver)")
    add_await_dashboard(p)


def run(args: argparse.Namespace) -> int:
    from cmda.node.clock import make_clock
    from cmda.transport.emulated import coordinator_downlinks
    from cmda.wire import keys
    from coordinator.node import CoordinatorNode

    exp = load_experiment(args.scenario, args.seed)
    rid = run_id(args.run_id or exp.name)
    stop = stop_event()
    # by hand, the coordinator listens on tcp/127.0.0.1:7447 unless told where (or given a config)
    tr = open_zenoh("coordinator", args,
                    listen_default=None if (args.connect or args.zenoh_config) else [DEFAULT_ENDPOINT])
    try:
        try:
            downlinks = coordinator_downlinks(exp, args.replay_links)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        node = CoordinatorNode(exp, tr, rid, clock=make_clock(args.clock, exp.dt, exp.runtime.deadline),
                               adapt=not args.no_adapt, downlinks=downlinks)
        print(f"coordinator: run {rid}, serving {[a.id for a in exp.agents]}", flush=True)
        # before its first telemetry, but never while an agent waits (anything in the inbox: an agent is here)
        await_dashboard(tr, keys.telemetry(rid, "coordinator", keys.COORDINATOR), args.await_dashboard,
                        "coordinator", stop, give_up=lambda: not node.inbox.empty())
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
