"""Shared fixtures for the integration tests: real cmda processes over Zenoh on loopback.

Rules every test here follows:

* processes are started with :func:`spawn` (or :func:`run_cli`) in their own session
  (``start_new_session=True``), so each one leads a process group that also holds whatever
  it starts; at teardown the group is killed (SIGTERM, then SIGKILL) and the leader reaped.
  The leader is **not reaped before teardown** (its exit is observed with ``waitid(WNOWAIT)``),
  so its pid, and with it the process-group id, cannot be recycled by an unrelated process
  while the test runs: ``killpg`` only ever reaches processes the test started;
* endpoints are ``tcp/127.0.0.1:<free port>`` (:func:`cmda.transport.free_port`), or ``tls/`` for
  secured runs, Zenoh multicast scouting stays off (cmda's defaults, :func:`cmda.transport.zenoh_config`);
* every wait has a deadline (:func:`wait_for`) and every test has ``@pytest.mark.timeout``.

The plain helpers (Proc, wait_for, run_cli, TelemetryWatch, trajectory comparison) live in
``_runtime_helpers.py`` so that test modules can import them.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _runtime_helpers import SCENARIO, STEPS, Proc, TelemetryWatch, load_npz, run_cli

from cmda.transport.base import free_port


@pytest.fixture
def spawn(tmp_path: Path, request: pytest.FixtureRequest):
    """``spawn(name, argv, **kw) -> Proc``; every process group is killed and reaped at teardown.

    On a failing test the output of every process is printed (pytest shows it with the report).
    """
    procs: list[Proc] = []
    logdir = tmp_path / "proc-logs"

    def _spawn(name: str, argv: list[str], **kw: Any) -> Proc:
        p = Proc(name, argv, logdir, **kw)
        procs.append(p)
        return p

    yield _spawn
    failed = getattr(request.node, "rep_call", None)
    for p in reversed(procs):
        p.reap()
    if failed is not None and failed.failed:
        for p in procs:
            print(p.describe())


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


# --------------------------------------------------------------------------- ids, endpoints, zenoh


@pytest.fixture
def run_id() -> str:
    return f"it-{uuid.uuid4().hex[:12]}"


@pytest.fixture
def endpoint() -> str:
    """A ``tcp/127.0.0.1:P`` endpoint on a port that is free right now."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def zsession():
    """``zsession(connect_endpoint, certs=None, observer="dashboard") -> zenoh.Session``; closed at teardown.

    Without ``certs``: a plain peer with cmda's defaults. With ``certs`` (a ``cmda certs`` directory): a
    mutual-TLS client of a secured coordinator, as observer ``observer`` (read-only telemetry).
    """
    import zenoh

    from cmda.transport.zenoh import settings_config, zenoh_config

    sessions: list[Any] = []

    def _open(connect: str, certs: Path | None = None, observer: str = "dashboard") -> Any:
        if certs is None:
            s = zenoh.open(zenoh_config(connect=[connect]))
        else:
            from cmda.transport import security

            rc = security.load_run_certs(certs)
            s = zenoh.open(settings_config(security.client_settings(rc.ca, rc.observers[observer], [connect],
                                                                    open_timeout_s=10)))
        sessions.append(s)
        return s

    yield _open
    for s in reversed(sessions):
        try:
            s.close()
        except Exception:  # noqa: BLE001 - best effort
            pass


@pytest.fixture
def telemetry(zsession):
    """``telemetry(connect_endpoint, run_id) -> TelemetryWatch``, undeclared at teardown."""
    watches: list[TelemetryWatch] = []

    def _watch(connect: str, run: str, certs: Path | None = None) -> TelemetryWatch:
        w = TelemetryWatch(zsession(connect, certs), run)
        watches.append(w)
        return w

    yield _watch
    for w in watches:
        w.close()


@pytest.fixture(scope="session")
def inproc_trajectories(tmp_path_factory: pytest.TempPathFactory):
    """``inproc_trajectories(steps)``: trajectories.npz of ``cmda run wingrock --transport inproc --steps N``.

    Each step count is run once per session (the in-process runner is the reference).
    """
    cache: dict[int, dict[str, np.ndarray]] = {}

    def _get(steps: int) -> dict[str, np.ndarray]:
        if steps not in cache:
            base = tmp_path_factory.mktemp(f"inproc-{steps}")
            out = base / "out"
            rc, so, se = run_cli(["run", str(SCENARIO), "--transport", "inproc", "--steps", str(steps), "--viewer",
                                  "none", "--quiet", "--out", str(out)], 60, base / "logs")
            assert rc == 0, f"inproc reference run failed ({rc}):\n{so}\n{se}"
            cache[steps] = load_npz(out / "trajectories.npz")
        return cache[steps]

    return _get


@pytest.fixture
def inproc_reference(inproc_trajectories) -> dict[str, np.ndarray]:
    """The in-process trajectories for ``STEPS`` steps."""
    return inproc_trajectories(STEPS)
