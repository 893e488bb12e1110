"""``cmda dashboard --run-id ID``: attach the Rerun dashboard to a running deployment over Zenoh.

Once subscribed it declares the liveliness token ``cmda/<run>/alive/dashboard/<id>`` (the launcher
waits for it before starting the agents), then waits (bounded by ``--wait-link``) until its session
has a link, and only then says ``ready``: a subscription reaches the publishers over a link, so a
dashboard without one receives nothing. On SIGINT/SIGTERM it drains, closes the recording and
reports per agent what it received (``--summary-file`` also writes that as JSON). With ``--until-done``
it also stops by itself once the run's coordinator has left (:mod:`cmda.dashboard.lifetime`).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import threading
import time

from cmda.commands.base import (
    DEFAULT_TLS_ENDPOINT,
    CliError,
    ExitCode,
    add_security_arguments,
    load_experiment,
    open_tls_client,
    open_zenoh,
    run_id,
)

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
    p.add_argument("--wait-link", type=float, default=15.0, metavar="S",
                   help="with --connect: wait up to S seconds for a Zenoh link before saying ready (then warn)")
    p.add_argument("--summary-file", metavar="FILE.json", help="write the closing report (per agent) as JSON")
    p.add_argument("--scenario", metavar="FILE.yaml",
                   help="the run's scenario: name the series and views with its names and units (names:)")
    p.add_argument("--view", choices=("auto", "fleet", "agents"), default="auto",
                   help="fleet: distributions over agents plus the panels of a few agents; agents: every agent's "
                        "own panels; auto (default): fleet when the run has more than 12 agents (docs/dashboard.md)")
    p.add_argument("--focus", default="", metavar="IDS",
                   help="fleet view: agents whose own panels are always logged (comma-separated ids)")
    p.add_argument("--focus-max", type=int, default=32, metavar="N",
                   help="fleet view: at most N agents detailed (the named ones, then the worst by tracking error)")
    p.add_argument("--fleet-every", type=int, default=1, metavar="N",
                   help="fleet view: a fleet row every N steps; the other steps of unfocused agents are only "
                        "counted from their header, not decoded (cheaper for large fleets)")
    p.add_argument("--until-done", action="store_true",
                   help="stop by itself once the run is over (its coordinator has left), or when no coordinator "
                        "appears within --wait-link S; exit 1 if no telemetry arrived")
    p.add_argument("--ready-file", help=argparse.SUPPRESS)  # created once ready (for the launcher)
    add_security_arguments(p)
    p.add_argument("--observer", default="dashboard", metavar="NAME",
                   help="with --tls: the observer certificate to use (observer-NAME.pem; default dashboard)")


def _open(args: argparse.Namespace):
    """A read-only observer: a mutual-TLS client of the coordinator's router (``--tls``), or a plain peer."""
    if not args.tls:
        return open_zenoh(f"dashboard-{os.getpid()}", args, listen_default=None)
    from cmda.transport import security

    def pick(rc):
        if args.observer not in rc.observers:
            raise CliError(f"--observer: expected one of the observer certificates of {rc.dir} "
                           f"{sorted(rc.observers)}, got {args.observer!r}")
        return rc.observers[args.observer], security.observer_identity(args.observer)

    return open_tls_client(f"dashboard-{os.getpid()}", args, "the dashboard", pick, open_timeout_s=60)[0]


def run(args: argparse.Namespace) -> int:
    from cmda.dashboard.app import Dashboard, run_dashboard
    from cmda.dashboard.coverage import describe
    from cmda.wire import keys

    rid = run_id(args.run_id)
    if rid != args.run_id:
        raise CliError(f"--run-id: expected 1-64 characters of [A-Za-z0-9_-], got {args.run_id!r}")
    signals = None
    if args.scenario:
        from cmda.scenario.experiment import signals_of

        signals = {a.id: signals_of(a) for a in load_experiment(args.scenario).agents}
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if stop.is_set():  # a second signal while closing: leave at once (the .rrd has no footer then)
            os._exit(128 + signum)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        transport = _open(args)
    except CliError:
        for s, h in old.items():
            signal.signal(s, h)
        raise
    t0 = time.monotonic()
    node = f"{os.getpid()}-{secrets.token_hex(3)}"  # unique across machines
    why: list[str] = []  # --until-done: why it stopped by itself

    def ready(d: Dashboard) -> None:
        # subscribed is not enough: the subscription only reaches the publishers once a link exists
        if args.connect or args.tls:
            t_end = time.monotonic() + args.wait_link
            while not transport.linked() and not stop.is_set() and time.monotonic() < t_end:
                time.sleep(0.01)
            if not transport.linked() and not stop.is_set():
                where = args.connect or [DEFAULT_TLS_ENDPOINT]
                print(f"dashboard: warning: no Zenoh link via {where} after {args.wait_link:g} s; "
                      f"still trying (nothing arrives until then)", flush=True)
        where = d.viewer_url or d.rrd_path or d.grpc_url or "nowhere (mode none)"
        print(f"dashboard: ready run={rid} mode={d.mode} -> {where}", flush=True)
        if args.ready_file:
            with open(args.ready_file, "w") as f:
                f.write(f"{where}\n")
        if args.until_done:
            _stop_when_done(transport, rid, args.wait_link, stop, why)

    try:
        dash = run_dashboard(rid, transport=transport, mode=args.viewer, rrd_path=args.out, stop=stop,
                             on_ready=ready, token=keys.alive(rid, "dashboard", node), grpc_port=args.grpc_port,
                             web_port=args.web_port, flush_every=args.flush_every, signals=signals,
                             view=args.view, focus=[a for a in args.focus.split(",") if a],
                             focus_max=args.focus_max, fleet_every=args.fleet_every)
    finally:
        transport.close()
        for s, h in old.items():
            signal.signal(s, h)
    summary = dash.summary()
    if why:
        print(f"dashboard: {why[0]}; stopping", flush=True)
    print(f"dashboard: stopped after {time.monotonic() - t0:.1f} s: received={dash.received} "
          f"dropped={dash.dropped} ignored={dash.ignored} overflow={dash.overflow} "
          f"samples={dash.samples} agents={dash.agents}" + (f" rrd={dash.rrd_path}" if dash.rrd_path else "")
          + (f" sampled_out={dash.sampled_out}" if dash.sampled_out else ""),
          flush=True)
    if dash.rejected:
        print(f"dashboard: dropped per reason: {dash.rejected} (last: {dash.last_error})", flush=True)
    for a, s in summary["agents"].items():
        print(f"dashboard: {describe(a, s)}", flush=True)
    if not summary["agents"]:
        print(f"dashboard: no telemetry of run {rid!r} arrived", flush=True)
        if args.until_done:
            return ExitCode.FAILED
    if args.summary_file:
        tmp = f"{args.summary_file}.tmp"
        with open(tmp, "w") as f:
            json.dump(summary, f, indent=1)
        os.replace(tmp, args.summary_file)
    return ExitCode.OK


def _stop_when_done(transport, rid: str, first_token_s: float, stop: threading.Event, why: list[str]) -> None:
    """``--until-done``: watch the run's coordinator tokens and set ``stop`` once the run is over."""
    from cmda.dashboard.lifetime import UntilDone
    from cmda.wire import keys

    w = UntilDone(rid, first_token_s, time.monotonic())
    lock = threading.Lock()

    def on_token(key: str, alive: bool) -> None:  # Zenoh's thread
        with lock:
            w.on_token(key, alive, time.monotonic())

    def watch() -> None:
        while not stop.is_set():
            with lock:
                reason = w.why_stop(time.monotonic())
            if reason is not None:
                why.append(reason)
                stop.set()
                return
            time.sleep(0.1)

    transport.watch_liveliness(keys.all_alive(rid, keys.COORDINATOR), on_token)
    threading.Thread(target=watch, name="dashboard-until-done", daemon=True).start()
