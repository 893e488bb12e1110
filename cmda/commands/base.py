"""What every subcommand shares: the user-facing error, exit codes, common flags and helpers."""

from __future__ import annotations

import argparse
import re
import signal
import threading
from enum import IntEnum
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class CliError(Exception):
    """An error for the user: printed as one line, exit code 2."""


class ExitCode(IntEnum):
    OK = 0
    FAILED = 1
    USAGE = 2
    INTERRUPTED = 130


def load_experiment(path: str, seed: int | None = None) -> Any:
    """The resolved experiment of a scenario file, with ``--seed`` applied; errors are one line."""
    from cmda.scenario.errors import ScenarioError
    from cmda.scenario.experiment import with_seed
    from cmda.scenario.load import load_experiment as _load

    try:
        exp = _load(path)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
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


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT (nodes stop their loop and save their record)."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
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


def open_zenoh(name: str, args: argparse.Namespace, *, listen_default: list[str] | None) -> Any:
    """A Zenoh transport from the node flags; a session that cannot open is one line for the user."""
    from cmda.transport.zenoh import ZenohTransport

    listen = args.listen or listen_default
    try:
        return ZenohTransport(name, listen=listen, connect=args.connect, config_file=args.zenoh_config)
    except Exception as exc:  # zenoh.ZError and config errors: one line for the user
        raise CliError(f"zenoh: could not open a session ({exc})") from None
