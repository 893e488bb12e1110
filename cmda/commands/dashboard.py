"""``cmda dashboard --run-id ID``: attach the Rerun dashboard to a running deployment over Zenoh."""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time

from cmda.commands.base import CliError, ExitCode, open_zenoh

MODES = ("save", "serve", "spawn", "none")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = "Live Rerun dashboard of a cmda run (subscribes to cmda/<run>/tel/** over Zenoh)."
    p.add_argument("--run-id", required=True)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/HOST:PORT (repeatable)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (default tcp/127.0.0.1:0)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh JSON5 config file")
    p.add_argument("--viewer", choices=MODES, default="serve",
                   help="serve: web viewer on 127.0.0.1 (+ --out if given; default); save: write --out; "
                        "spawn: native viewer, or save when there is no display")
    p.add_argument("--out", metavar="FILE.rrd", help="the .rrd to write (default <run-id>.rrd for save/spawn)")
    p.add_argument("--grpc-port", type=int, help="serve/spawn: gRPC port (default: a free one / 9876)")
    p.add_argument("--web-port", type=int, help="serve: web viewer port (default: a free one)")
    p.add_argument("--flush-every", type=int, default=256, help="rows buffered per entity before send_columns")
    p.add_argument("--ready-file", help=argparse.SUPPRESS)  # created once subscribed (for the launcher)


def run(args: argparse.Namespace) -> int:
    from cmda.dashboard.app import Dashboard, run_dashboard

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if stop.is_set():  # a second signal while closing: leave at once (the .rrd has no footer then)
            os._exit(128 + signum)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        transport = open_zenoh(f"dashboard-{os.getpid()}", args, listen_default=None)
    except CliError:
        for s, h in old.items():
            signal.signal(s, h)
        raise
    t0 = time.monotonic()

    def ready(d: Dashboard) -> None:
        where = d.viewer_url or d.rrd_path or d.grpc_url or "nowhere (mode none)"
        print(f"dashboard: ready run={args.run_id} mode={d.mode} -> {where}", flush=True)
        if args.ready_file:
            with open(args.ready_file, "w") as f:
                f.write(f"{where}\n")

    try:
        dash = run_dashboard(args.run_id, transport=transport, mode=args.viewer, rrd_path=args.out, stop=stop,
                             on_ready=ready, grpc_port=args.grpc_port, web_port=args.web_port,
                             flush_every=args.flush_every)
    finally:
        transport.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"dashboard: stopped after {time.monotonic() - t0:.1f} s: received={dash.received} "
          f"dropped={dash.dropped} ignored={dash.ignored} overflow={dash.overflow} "
          f"samples={dash.samples} agents={dash.agents}" + (f" rrd={dash.rrd_path}" if dash.rrd_path else ""),
          flush=True)
    return ExitCode.OK
