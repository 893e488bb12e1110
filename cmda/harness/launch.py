"""``cmda run`` over Zenoh: start, supervise and stop one process per node, then merge.

The coordinator listens on a free ``tls/127.0.0.1`` port (``tcp/`` with ``insecure``) that is
passed to every agent (and to the dashboard). Children die with the launcher (``PR_SET_PDEATHSIG``), Ctrl-C/SIGTERM are
forwarded to every child at once (SIGKILL half a second later) and the run is gone within 2 s
(:mod:`cmda.harness.interrupt`), a child that fails is named and the others are stopped. Each node records to
``<out>/nodes``; the launcher merges those records into the same outputs as the in-process
runner.

Start order (docs/dashboard.md): the coordinator first, since it is the one that listens; once it
has written its ready file (it listens), the launcher's own Zenoh session (progress, readiness)
opens and waits until it is linked to it. Then the
dashboard, when there is one: the launcher waits for its ready file and for its liveliness token
``cmda/<run>/alive/dashboard/<id>``, declared once it has subscribed. Only then the agents, each
with ``--await-dashboard``: before its first telemetry it waits until its publisher's matching
status says a subscriber is there (the coordinator does the same before it serves). Every wait is
bounded; a dashboard that is not there in time is warned about, never waited for forever, since
the run does not depend on it. The dashboard's closing report is ``logs/dashboard.json``.

Supervision (issue #20, docs/reliability.md): a node that dies by a signal (SIGKILL, SIGSEGV, the OOM
killer: an outside fault) is restarted by the scenario's ``runtime.restart`` policy, after a backoff
that doubles per restart: an agent with its state file (``<work>/state/agent-<id>.npz``, a host of many
agents ``host-<name>.npz``: it resumes
its step, state and learned ``K`` exactly), the coordinator with ``--resume`` on the same endpoint and
certificates (a new incarnation; the agents follow it, and it rebuilds their controllers from their
reports). Every node streams its record (``cmda.records``), so a killed incarnation's record ends at its
last complete chunk and the report merges the pieces. A node that exits with an error (a reported
failure, exit 1 or 2) is not restarted: the run fails and names it.

Secured by default: the launcher makes an ephemeral CA and one certificate per node in
``<work>/certs`` (public certificates only: the private keys stay in the launcher's memory and each
node gets its own on a pipe it inherits, ``--key-fd``, at every start; the CA's key is never kept;
the folder is deleted when the run ends, whatever happens; the dashboard's identity exists only
when a dashboard runs), the coordinator runs as a Zenoh router with mutual TLS and
the run's access-control list on a free ``tls/127.0.0.1`` port, and the agents, the dashboard and
the launcher's own session are its clients, each with its own certificate (docs/security.md).
With ``insecure`` every node is a plain TCP peer, as before, and says so when it starts.
"""

from __future__ import annotations

import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from cmda.harness.children import Child, stop_all
from cmda.harness.interrupt import CHILD_STOP_S, arm_hard_stop
from cmda.transport.base import free_port

COORDINATOR_UP_S = 60.0     # the coordinator's session links to ours (it imports, loads, listens)
READY_S_PER_AGENT = 0.1     # ... and its ready file: this much more per agent it designs (issue #22: 1000 agents
#                             take ~35 s of CPU to design, and shards design theirs at once on shared cores)
DASHBOARD_READY_S = 30.0    # the dashboard writes its ready file (it waits for its own link first)
DASHBOARD_TOKEN_S = 15.0    # then its liveliness token reaches us
AWAIT_DASHBOARD_S = 10.0    # agents: --await-dashboard (the coordinator: twice that, or until an agent is there)


class LaunchFailed(RuntimeError):
    pass


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT reached the launcher: every child was stopped (the CLI exits 130)."""


@dataclass
class Launch:
    scenario: Path
    run_id: str
    work: Path            # the partial output directory
    adapt: bool = True
    steps: int | None = None
    clock: str = "lockstep"
    time_scale: float = 1.0
    viewer: str = "save"
    zenoh_config: str | None = None
    timeout: float = 1800.0
    seed: int | None = None
    replay_links: str | None = None
    keep_viewer: bool = True  # serve: keep the web viewer up after the run until Ctrl-C
    insecure: bool = False    # plain TCP peers instead of mutual TLS + ACL
    restart: object | None = None  # the scenario's RestartPolicy (None: no restarts)
    agents_per_process: int | None = None  # None: auto (cmda.harness.packing)
    shards: int = 1           # coordinator processes, each serving a slice of the agents (cmda.harness.shards)
    children: list[Child] = field(default_factory=list)
    restarted: list[dict] = field(default_factory=list)  # what the supervisor restarted (logs/launcher.json)
    keys: dict = field(default_factory=dict)  # identity -> private key PEM (in memory only, secured runs)
    certs: object | None = None  # the run's certificates (cmda.transport.security.RunCerts) when secured

    @property
    def certs_dir(self) -> Path:
        return self.work / "certs"

    def _cli(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "cmda.cli", *args]

    def build(self, agent_ids: list[str]) -> str:
        from cmda.harness import shards as sh
        from cmda.scenario.ids import compact

        shard_list = sh.split(agent_ids, self.shards)
        self.ready_s = COORDINATOR_UP_S + READY_S_PER_AGENT * max(len(s.agents) for s in shard_list)
        placed = sh.groups(shard_list, self.agents_per_process)
        groups = [g for _, g in placed]
        port = free_port()
        nodes = self.work / "nodes"
        logs = self.work / "logs"
        if self.insecure:
            endpoint = f"tcp/127.0.0.1:{port}"
            sec = ["--insecure"]
            dash_sec = ["--insecure"]
        else:
            from cmda.transport.certs import write_run_certs

            endpoint = f"tls/127.0.0.1:{port}"
            # the private keys stay in this process: each node gets its own on a pipe when it (re)starts; the
            # observer identity of the dashboard exists only when a dashboard runs
            observers = ["launcher", *(["dashboard"] if self.viewer != "none" else [])]
            self.certs = write_run_certs(self.certs_dir, agent_ids, observers, days=2, keys=self.keys,
                                         agent_hosts={g.host: g.agents for g in groups if g.host is not None},
                                         shard_agents={s.index: s.agents for s in shard_list[1:]})
            sec = ["--tls", str(self.certs_dir)]
            dash_sec = [*sec, "--observer", "dashboard"]
        common = ["--run-id", self.run_id, *sec]
        if self.seed is not None:
            common += ["--seed", str(self.seed)]
        if self.replay_links:
            common += ["--replay-links", str(self.replay_links)]
        if self.zenoh_config:
            common += ["--zenoh-config", self.zenoh_config]
        extra = [] if self.adapt else ["--no-adapt"]
        awaiting = []
        if self.viewer != "none":
            awaiting = ["--await-dashboard", str(AWAIT_DASHBOARD_S)]
        coord = self._cli("coordinator", str(self.scenario), *common, "--listen", endpoint, "--record-dir", str(nodes),
                          "--clock", self.clock, "--time-scale", str(self.time_scale),
                          "--ready-file", str(logs / "coordinator.ready"), *extra)
        for shard in shard_list:  # one coordinator, or one per shard: shard 1 listens, the others connect to it
            argv = coord if self.shards == 1 else sh.shard_argv(coord, shard, logs)
            resume = [*argv, "--resume"]  # a restart: agents are there already, no dashboard to wait for
            if awaiting:
                argv = [*argv, "--await-dashboard", str(2 * AWAIT_DASHBOARD_S)]
            self.children.append(Child(shard.child, argv, logs / shard.log, restart_argv=resume,
                                       key=self.keys.get(shard.identity)))
        if self.viewer != "none":
            rrd = self.work / "run.rrd"
            dash = self._cli("dashboard", "--run-id", self.run_id, "--connect", endpoint, "--viewer", self.viewer,
                             "--out", str(rrd), "--ready-file", str(logs / "dashboard.ready"),
                             "--scenario", str(self.scenario),
                             "--summary-file", str(self.summary_path), *dash_sec)
            if self.zenoh_config:
                dash += ["--zenoh-config", self.zenoh_config]
            self.children.append(Child("dashboard", dash, logs / "dashboard.log", critical=False,
                                       key=self.keys.get("observer-dashboard")))
        for g in groups:  # one process per agent, or hosts of many (a host killed: all of its agents restart)
            state = (["--state-file", str(self.work / "state" / f"agent-{g.agents[0]}.npz")] if g.host is None else
                     ["--host", g.host, "--state-dir", str(self.work / "state")])
            args = self._cli("agent", str(self.scenario), "--id", compact(g.agents), *common, "--connect", endpoint,
                             "--record-dir", str(nodes), "--clock", self.clock, "--time-scale", str(self.time_scale),
                             *state, *extra, *awaiting)
            if self.steps is not None:
                args += ["--steps", str(self.steps)]
            identity = f"agent-{g.agents[0]}" if g.host is None else f"host-{g.host}"
            self.children.append(Child(g.name, args, logs / g.log, key=self.keys.get(identity)))
        return endpoint

    @property
    def summary_path(self) -> Path:
        """The dashboard's closing report (``cmda dashboard --summary-file``)."""
        return self.work / "logs" / "dashboard.json"

    def _session(self, endpoint: str):
        from cmda.transport.zenoh import ZenohTransport

        try:
            if self.certs is None:
                return ZenohTransport("launcher", listen=[], connect=[endpoint], config_file=self.zenoh_config)
            from cmda.transport.security import client_settings

            rc = self.certs
            return ZenohTransport("launcher", settings=client_settings(rc.ca, rc.observers["launcher"], [endpoint],
                                                                        open_timeout_s=10),
                                  config_file=self.zenoh_config)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError and config errors
            raise LaunchFailed(f"the launcher could not open its Zenoh session to {endpoint} ({exc})") from None

    def _watch_progress(self, tr, on_step) -> None:
        """Observe the agents' telemetry to report progress (an observer like the dashboard)."""
        from cmda.wire import codec, keys
        from cmda.wire.messages import AgentTelemetry

        steps: dict[str, int] = {}

        def on_sample(key: str, payload: bytes) -> None:
            try:
                msg = codec.decode(payload, AgentTelemetry)
            except codec.DecodeError:
                return
            steps[keys.last_chunk(key)] = msg.header.step + 1
            on_step(min(steps.values()) if len(steps) == self.n_agents else 0)

        tr.subscribe(keys.telemetry_of_kind(self.run_id, "agent"), on_sample)

    def _wait(self, cond, timeout: float, what: str, child: Child, stop_requested: list[int]) -> bool:
        """Poll ``cond`` until true (True) or ``timeout`` (False); ``child`` exiting is a LaunchFailed."""
        t_end = time.monotonic() + timeout
        while not cond():
            if stop_requested:
                raise Interrupted(f"signal {stop_requested[0]} while waiting for {what}; stopped every process")
            if child.poll() is not None:
                raise LaunchFailed(f"{child.name} exited with code {child.returncode} while the launcher waited "
                                   f"for {what}:\n{child.tail()}")
            if time.monotonic() > t_end:
                return False
            time.sleep(0.02)
        return True

    def _start_dashboard(self, dash: Child, tr, stop_requested: list[int]) -> None:
        """Start the dashboard and wait (bounded) until it is ready and has subscribed (its token)."""
        import threading

        from cmda.wire import keys

        announced = threading.Event()
        tr.watch_liveliness(keys.all_alive(self.run_id, "dashboard"), lambda k, alive: alive and announced.set())
        dash.start()
        ready = self.work / "logs" / "dashboard.ready"
        if not self._wait(ready.exists, DASHBOARD_READY_S, "the dashboard's ready file", dash, stop_requested):
            raise LaunchFailed(f"the dashboard was not ready within {DASHBOARD_READY_S:g} s:\n{dash.tail()}")
        if self.viewer == "serve":
            print(f"cmda: live dashboard at {ready.read_text().strip()}", file=sys.stderr, flush=True)
        if not self._wait(announced.is_set, DASHBOARD_TOKEN_S, "the dashboard's liveliness token", dash,
                          stop_requested):
            print(f"cmda: warning: the dashboard did not announce itself within {DASHBOARD_TOKEN_S:g} s; starting "
                  f"the agents anyway (the recording may miss their first steps)", file=sys.stderr, flush=True)

    def run(self, agent_ids: list[str], on_progress=None, on_step=None) -> None:
        endpoint = self.build(agent_ids)
        self.n_agents = len(agent_ids)
        tr = None
        stop_requested: list[int] = []

        finished: list[bool] = []  # the run is over and the kept web viewer waits for Ctrl-C: not an interruption

        def on_signal(signum, frame):  # noqa: ARG001
            if not finished:
                arm_hard_stop()  # gone within HARD_STOP_S whatever happens next (cmda/harness/interrupt.py)
            stop_requested.append(signum)

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            # the coordinator first: it is the one that listens on `endpoint`
            coord = next(c for c in self.children if c.name == "coordinator")
            coord.start()
            shards = [c for c in self.children if c.name.startswith("coordinator ")]  # cmda.harness.shards
            for c in shards:  # at once: each prepares its own agents (a TLS client retries until the router listens)
                c.start()
            # its ready file: it listens (a TLS client, unlike a peer, does not retry a port nobody listens on)
            ready = self.work / "logs" / "coordinator.ready"
            if not self._wait(ready.exists, self.ready_s, "the coordinator's ready file", coord, stop_requested):
                raise LaunchFailed(f"the coordinator did not start serving within {self.ready_s:g} s:\n"
                                   f"{coord.tail()}")
            tr = self._session(endpoint)
            if not self._wait(tr.linked, COORDINATOR_UP_S, "the coordinator's Zenoh session", coord, stop_requested):
                raise LaunchFailed(f"the coordinator did not come up on {endpoint} within {COORDINATOR_UP_S:g} s:\n"
                                   f"{coord.tail()}")
            for c in shards:  # the other coordinator shards (they connect to the first): each has prepared its agents
                ready = self.work / "logs" / f"{c.log.stem}.ready"
                if not self._wait(ready.exists, self.ready_s, f"{c.name}'s ready file", c, stop_requested):
                    raise LaunchFailed(f"{c.name} did not start serving within {self.ready_s:g} s:\n{c.tail()}")
            dash = next((c for c in self.children if c.name == "dashboard"), None)
            if dash is not None:
                self._start_dashboard(dash, tr, stop_requested)
            if on_step is not None:
                self._watch_progress(tr, on_step)
            for c in self.children:
                if c.proc is None:
                    c.start()
            t_end = time.monotonic() + self.timeout
            nodes = [c for c in self.children if c.critical]
            while True:
                if stop_requested:
                    raise Interrupted(f"signal {stop_requested[0]}; stopped every process")
                for c in nodes:
                    self._supervise(c)
                if shards and coord.restart_at is None and all(c.poll() == 0 for c in nodes if c is not coord):
                    shards = [] if coord.terminate() else shards  # once: the router lingers until the others are done
                if all(c.poll() == 0 for c in nodes):
                    break
                if time.monotonic() > t_end:
                    raise LaunchFailed(f"timed out after {self.timeout:.0f} s; still running: "
                                       f"{[c.name for c in nodes if c.poll() is None]}")
                if on_progress is not None:
                    on_progress()
                time.sleep(0.05)
            if dash is not None and self.viewer == "serve" and self.keep_viewer:
                print("cmda: run finished; the web viewer stays up until Ctrl-C", file=sys.stderr, flush=True)
                finished.append(True)  # Ctrl-C now ends the viewer and the outputs are written as usual
                while not stop_requested and dash.poll() is None:
                    time.sleep(0.1)
                stop_requested.clear()
            if dash is not None:
                dash.stop(30)
        finally:
            if tr is not None:
                tr.close()
            stop_all(self.children, CHILD_STOP_S if stop_requested else 10.0)
            if self.certs is not None:  # ephemeral: no key of the run outlives it
                shutil.rmtree(self.certs_dir, ignore_errors=True)
            for s, h in old.items():
                signal.signal(s, h)

    def _supervise(self, c: Child) -> None:
        """Restart ``c`` if it died by a signal and the policy allows; a failure that is not a signal (or a
        signal past the policy) is a LaunchFailed naming it."""
        if c.restart_at is not None:
            if time.monotonic() >= c.restart_at:
                c.restart_at = None
                c.start()
            return
        rc = c.poll()
        if rc in (None, 0):
            return
        pol = self.restart
        if rc < 0 and pol is not None and c.restarts < pol.max_restarts:  # type: ignore[attr-defined]
            wait = pol.wait(c.restarts)  # type: ignore[attr-defined]
            c.restarts += 1
            sig = signal.Signals(-rc).name if -rc in signal.Signals._value2member_map_ else str(-rc)
            self.restarted.append({"node": c.name, "signal": sig, "restart": c.restarts, "wait_s": wait,
                                   "at": time.time()})
            print(f"cmda: {c.name} died ({sig}); restarting it in {wait:g} s (restart {c.restarts} of "
                  f"{pol.max_restarts})", file=sys.stderr, flush=True)  # type: ignore[attr-defined]
            c.restart_at = time.monotonic() + wait
            return
        how = (f"died ({signal.Signals(-rc).name if -rc in signal.Signals._value2member_map_ else -rc})"
               f"{' after ' + str(c.restarts) + ' restarts' if c.restarts else ''}" if rc < 0 else
               f"failed with exit code {rc}")
        raise LaunchFailed(f"{c.name} {how}:\n{c.tail()}")

    def dashboard_report(self) -> tuple[dict | None, str | None]:
        """The dashboard's closing report (None if it wrote none), and why there is none."""
        import json

        dash = next((c for c in self.children if c.name == "dashboard"), None)
        if dash is None:
            return None, None
        try:
            return json.loads(self.summary_path.read_text()), None
        except (OSError, ValueError):
            return None, f"the dashboard wrote no report (exit code {dash.returncode}; see logs/dashboard.log)"
