"""What every subcommand shares: the user-facing error, exit codes, common flags and helpers."""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import threading
from enum import IntEnum
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"


class CliError(Exception):
    """An error for the user: printed as one line; exit code ``code`` (2, usage, unless told)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = int(code)


class ExitCode(IntEnum):
    OK = 0
    FAILED = 1       # the run failed, or its verdict is "failed"
    USAGE = 2
    DEGRADED = 3     # the verdict is "degraded" (exit 0 with --allow-degraded)
    INTERRUPTED = 130


def load_experiment(path: str, seed: int | None = None, *, agents: str | None = None, flag: str = "--id",
                    count: int | None = None) -> Any:
    """The resolved experiment of a scenario file, with ``--seed`` applied; errors are one line.
    ``agents``: resolve only this selection (``a1-a500,a7``; a bad one is one line naming ``flag``);
    ``count``: ``M`` of generated agents (``--agents``)."""
    from cmda.scenario.errors import ScenarioError
    from cmda.scenario.experiment import with_seed
    from cmda.scenario.ids import SelectionError
    from cmda.scenario.load import load_experiment as _load

    try:
        exp = _load(path, agents, count)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    except SelectionError as exc:
        raise CliError(f"{flag}: {exc}") from None
    return with_seed(exp, seed) if seed is not None else exp


def run_id(text: str) -> str:
    """A key-safe run id made of ``text`` (1-64 characters of ``[A-Za-z0-9_-]``)."""
    rid = re.sub(r"[^A-Za-z0-9_\-]", "-", text)[:64]
    if not rid:
        raise CliError(f"--run-id: expected 1-64 characters of [A-Za-z0-9_-], got {text!r}")
    return rid


def fresh_output_dir(path: Path) -> None:
    """Refuse an existing non-empty ``--out`` (nothing is changed)."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise CliError(f"--out: expected a new or empty directory, got existing {str(path)!r} (nothing was changed)")


def positive_steps(steps: int | None) -> None:
    if steps is not None and steps < 1:
        raise CliError(f"--steps: expected >= 1, got {steps}")


STOP_GRACE_S = 5.0  # a node that has not exited this long after SIGTERM/SIGINT exits at once


def stop_event(grace_s: float = STOP_GRACE_S) -> threading.Event:
    """An event set by SIGTERM or SIGINT (nodes stop their loop and close their record). Whatever the
    node is doing (a long solve, a blocked publish), it is gone ``grace_s`` seconds after the first
    signal: its record is streamed, so what it loses is at most its last chunk."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        if not stop.is_set():
            def bail() -> None:
                os._exit(128 + signum)

            t = threading.Timer(grace_s, bail)
            t.daemon = True
            t.start()
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", help="run id shared by every node of a run (default: the scenario name)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh configuration file (honoured as given)")
    p.add_argument("--seed", type=int, help="override the scenario seed (every node of a run must agree)")
    p.add_argument("--replay-links", metavar="DIR", help="replay the link traces recorded in DIR (a run's nodes/)")
    add_security_arguments(p)


def add_security_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tls", metavar="DIR",
                   help="mutual TLS with this node's certificate from DIR (made by `cmda certs DIR`): the "
                        "coordinator is a Zenoh router with the run's access-control list, the others its clients "
                        "(endpoints tls/HOST:PORT, default tls/127.0.0.1:7447; docs/security.md)")
    p.add_argument("--key-fd", type=int, metavar="FD", help=argparse.SUPPRESS)  # cmda run: this node's private
    # key on an inherited pipe (no key file in the run folder); read once at start
    g.add_argument("--insecure", action="store_true",
                   help="plain TCP peers, no authentication: anyone who reaches the port can command the agents "
                        "(the default without --tls; said on every start)")


def warn_insecure(name: str, endpoints: list[str] | None) -> None:
    """Say on stderr, on every start, that this node runs without security."""
    where = ", ".join(endpoints) if endpoints else "its Zenoh endpoints"
    print(f"cmda {name}: INSECURE: plain TCP without authentication; anyone who can reach {where} can command the "
          f"agents and read every message (use --tls DIR, docs/security.md)", file=sys.stderr, flush=True)


def add_await_dashboard(p: argparse.ArgumentParser) -> None:
    p.add_argument("--await-dashboard", type=float, default=0.0, metavar="S",
                   help="before the first telemetry, wait up to S seconds until a telemetry subscriber "
                        "(a dashboard) matches, then warn and go on (default 0: do not wait)")


def await_dashboard(tr: Any, key: str, seconds: float, who: str, stop: threading.Event,
                    give_up: Any = None) -> None:
    """``--await-dashboard``: wait until a subscriber matches ``key``, at most ``seconds`` (or until
    ``stop`` is set, or ``give_up()`` is true); say how it went."""
    if seconds <= 0:
        return
    import time

    t0 = time.monotonic()
    t_end = t0 + seconds
    while True:
        if tr.wait_matched(key, min(0.1, max(0.0, t_end - time.monotonic())), stop):
            print(f"{who}: a telemetry subscriber (dashboard) matched after {time.monotonic() - t0:.2f} s",
                  flush=True)
            return
        if stop.is_set():
            return
        if give_up is not None and give_up():
            print(f"{who}: warning: an agent arrived before any telemetry subscriber (dashboard) matched {key}; "
                  f"serving it (a dashboard that attaches later misses the start)", flush=True)
            return
        if time.monotonic() >= t_end:
            print(f"{who}: warning: no telemetry subscriber (dashboard) matched {key} within {seconds:g} s; "
                  f"going on (a dashboard that attaches later misses the start)", flush=True)
            return


def open_zenoh(name: str, args: argparse.Namespace, *, listen_default: list[str] | None, lease_s: float = 2.0) -> Any:
    """A plain Zenoh transport from the node flags (says it is insecure); a session that cannot open is one line.
    ``lease_s``: the scenario's ``runtime.lease``."""
    from cmda.transport.zenoh import ZenohTransport

    listen = args.listen or listen_default
    warn_insecure(name, (listen or []) + (args.connect or []))
    try:
        return ZenohTransport(name, listen=listen, connect=args.connect, config_file=args.zenoh_config,
                              lease_ms=int(round(lease_s * 1000)))
    except Exception as exc:  # zenoh.ZError and config errors: one line for the user
        raise CliError(f"zenoh: could not open a session ({exc})") from None


def load_certs(args: argparse.Namespace) -> Any:
    """The certificate directory of ``--tls DIR`` (one line for the user if it is not one)."""
    from cmda.transport.security import load_run_certs

    try:
        rc = load_run_certs(args.tls)
        if not rc.hosts and not rc.shards:  # no host or shard: nothing to read (no cryptography to import at start)
            return rc
        from cmda.transport.certs import with_host_agents

        return with_host_agents(rc)  # the agents of each host certificate, read from it
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None


def own_key(args: argparse.Namespace, node: Any) -> Any:
    """``node``'s files with its private key read from ``--key-fd`` (the pipe is read once and closed), if given."""
    fd = getattr(args, "key_fd", None)
    if fd is None:
        return node
    from dataclasses import replace

    try:
        with os.fdopen(fd, "rb") as fh:
            pem = fh.read(1 << 16)
    except OSError as exc:
        raise CliError(f"--key-fd {fd}: could not read this node's private key ({exc})") from None
    if b"PRIVATE KEY" not in pem:
        raise CliError(f"--key-fd {fd}: expected a PEM private key, got {len(pem)} bytes of something else")
    return replace(node, key_pem=pem)


def open_secure(name: str, args: argparse.Namespace, settings_of: Any, *, what: str) -> Any:
    """A secured Zenoh transport with the settings ``settings_of()`` builds; any failure is one line for the user.

    ``what`` names who this session is, for the message when it cannot open (a refused client).
    """
    from cmda.transport.zenoh import ZenohTransport

    try:
        settings = settings_of()
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None
    try:
        return ZenohTransport(name, settings=settings, config_file=args.zenoh_config)
    except Exception as exc:  # zenoh.ZError: one line for the user
        where = settings.get("listen/endpoints") if settings.get("mode") == "router" else settings["connect/endpoints"]
        hint = ("" if settings.get("mode") == "router" else
                f" within {settings['connect/timeout_ms'] / 1000:g} s: the coordinator is not up there, does not "
                f"trust this certificate, or another session already holds the identity {what} (one session per "
                f"identity)")
        raise CliError(f"zenoh: could not open a mutual-TLS session as {what} on {', '.join(where)}{hint} "
                       f"({str(exc).splitlines()[0][:200]})") from None


def open_tls_client(name: str, args: argparse.Namespace, role: str, pick: Any, *,
                    open_timeout_s: float, lease_s: float = 2.0) -> tuple[Any, list[str], str]:
    """``--tls DIR`` for a client of the coordinator's router (an agent, an observer): one line for the user
    on any failure. ``pick(certs)`` returns ``(certificate, identity)`` or raises :class:`CliError`;
    returns ``(transport, connect endpoints, identity)``."""
    from cmda.transport import security

    if args.listen:
        raise CliError(f"--listen: with --tls {role} is a client of the coordinator; expected --connect only")
    rc = load_certs(args)
    cert, identity = pick(rc)
    cert = own_key(args, cert)
    connect = args.connect or [DEFAULT_TLS_ENDPOINT]
    tr = open_secure(name, args, lambda: security.client_settings(rc.ca, cert, connect, open_timeout_s=open_timeout_s,
                                                                  lease_ms=int(round(lease_s * 1000))),
                     what=identity)
    return tr, connect, identity


def design(exp: Any) -> Any:
    """Every agent's offline design (bounds, sets, LQR terms); a failure is one line naming the agent."""
    from cmda.harness import build

    try:
        return build.designs(exp)
    except build.BuildError as exc:
        raise CliError(str(exc)) from None
