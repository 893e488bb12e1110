"""Cross-machine operation, emulated with two Linux network namespaces joined by a veth pair.

Host A (namespace ``cmda-<pid>-<n>-a``, 10.213.X.1/24) runs ``cmda coordinator --listen
tcp/10.213.X.1:7447``; host B (``cmda-<pid>-<n>-b``, 10.213.X.2/24) runs both agents with
``--connect tcp/10.213.X.1:7447``. Nothing is reachable between the two but the veth link, so
the run can only work over a real (non-loopback) network path. The node records are written
to the shared filesystem and must equal an in-process run (:func:`cmda.harness.inproc.run_inproc`)
to 1e-9. ``cmda dashboard --connect tcp/10.213.X.1:7447`` runs on host B too, started by hand
before the agents (which wait for it with ``--await-dashboard``): its run.rrd must hold every
agent's data once per step, read back. The ``mtls`` case does the same secured, following
docs/security.md §6: ``cmda certs --hosts 10.213.X.1``, ``--tls`` on every node, ``tls/`` endpoints.
The sharded case (issue #22) splits a swarm over two coordinator shards, one per namespace, each
with its agent host: the second shard and its agents are linked only through the first's router.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2 (``ip``); skipped with the reason
otherwise. Only the two namespaces and the veth pair this test creates are touched, and they
are deleted at teardown whatever happens.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "wingrock.yaml"
STEPS = 50
PORT = 7447
TOL = 1e-9
_counter = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: exit {p.returncode}: {p.stderr.strip()}")
    return p


class NetnsPair:
    """Two namespaces ``a``/``b`` joined by a veth pair, addresses 10.213.X.1/24 and 10.213.X.2/24."""

    def __init__(self) -> None:
        n = next(_counter)
        tag = f"{os.getpid()}-{n}"
        self.a, self.b = f"cmda-{tag}-a", f"cmda-{tag}-b"
        # interface names: at most 15 characters, unique per test run
        short = f"{os.getpid() % 100000}{n}"
        self.veth_a, self.veth_b = f"cv{short}a"[:15], f"cv{short}b"[:15]
        self.x = (os.getpid() + n) % 250 + 1
        self.addr_a, self.addr_b = f"10.213.{self.x}.1", f"10.213.{self.x}.2"
        self.created: list[str] = []

    def create(self) -> None:
        for ns in (self.a, self.b):
            _ip("netns", "add", ns)
            self.created.append(ns)
        _ip("link", "add", self.veth_a, "netns", self.a, "type", "veth", "peer", "name", self.veth_b,
            "netns", self.b)
        for ns, dev, addr in ((self.a, self.veth_a, self.addr_a), (self.b, self.veth_b, self.addr_b)):
            _ip("-n", ns, "link", "set", "lo", "up")  # Zenoh peers also listen on 127.0.0.1 by default
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")

    def delete(self) -> list[str]:
        errors = []
        for ns in reversed(self.created):  # deleting a namespace also deletes its end of the veth pair
            p = _ip("netns", "del", ns, check=False)
            if p.returncode != 0:
                errors.append(f"ip netns del {ns}: {p.stderr.strip()}")
        self.created.clear()
        return errors

    def exec_argv(self, ns: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def counters(self, ns: str, dev: str) -> dict[str, int]:
        """Bytes received/sent on ``dev`` inside ``ns`` (``ip -j -s link``)."""
        import json

        st = json.loads(_ip("-n", ns, "-j", "-s", "link", "show", "dev", dev).stdout)[0]["stats64"]
        return {"rx": int(st["rx"]["bytes"]), "tx": int(st["tx"]["bytes"])}


@pytest.fixture
def netns_pair():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 is not installed (no `ip` command): apt-get install -y iproute2")
    pair = NetnsPair()
    try:
        pair.create()
    except (RuntimeError, subprocess.SubprocessError, OSError) as exc:
        errors = pair.delete()
        pytest.skip(f"cannot create network namespaces here (needs root with CAP_SYS_ADMIN/CAP_NET_ADMIN "
                    f"and veth support): {exc}" + (f"; cleanup: {errors}" if errors else ""))
    try:
        yield pair
    finally:
        errors = pair.delete()
        assert not errors, f"namespace cleanup failed: {errors}"


class Node:
    """One process started in a namespace, in its own process group (killed at teardown)."""

    def __init__(self, name: str, argv: list[str], logdir: Path):
        self.name, self.argv = name, argv
        self.log = logdir / f"{name}.log"
        with open(self.log, "wb") as fh:
            self.proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                         start_new_session=True)

    def wait(self, deadline: float) -> int | None:
        try:
            return self.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.proc.pid, sig)  # the group this test created (start_new_session)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(5)
                    break
                except subprocess.TimeoutExpired:
                    continue

    def describe(self) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return f"--- {self.name} (rc={self.proc.poll()}): {' '.join(self.argv)}\n{text[-3000:]}"


def _compare(name: str, got: dict[str, np.ndarray], want: dict[str, np.ndarray], skip: tuple[str, ...]) -> list[str]:
    bad = []
    keys = sorted(k for k in want if not k.endswith(skip))
    missing = [k for k in keys if k not in got]
    if missing:
        return [f"{name}: missing arrays {missing}"]
    for k in keys:
        x, y = np.asarray(got[k]).astype(float), np.asarray(want[k]).astype(float)
        if x.shape != y.shape:
            bad.append(f"{name}/{k}: shape {x.shape} != {y.shape}")
            continue
        if not np.array_equal(np.isnan(x), np.isnan(y)):
            bad.append(f"{name}/{k}: NaN at different places")
            continue
        m = ~np.isnan(x)
        if m.any():
            d = float(np.max(np.abs(x[m] - y[m])))
            if d > TOL:
                bad.append(f"{name}/{k}: max |diff| = {d:.3g} > {TOL:g}")
    return bad


@pytest.mark.integration
@pytest.mark.timeout(180)
@pytest.mark.parametrize("secure", [False, True], ids=["tcp", "mtls"])
def test_coordinator_and_agents_in_separate_network_namespaces(netns_pair: NetnsPair, tmp_path: Path,
                                                               secure: bool) -> None:
    """``mtls``: the recipe of docs/security.md §6 (``cmda certs --hosts <A>``, ``--tls`` on every node)."""
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment

    ns = netns_pair
    run_id = f"netns-{uuid.uuid4().hex[:10]}"
    records = tmp_path / "records"
    logs = tmp_path / "logs"
    logs.mkdir()
    cli = [sys.executable, "-m", "cmda.cli"]
    sec: list[str] = []
    endpoint = f"tcp/{ns.addr_a}:{PORT}"
    if secure:
        certs = tmp_path / "certs"
        made = subprocess.run([*cli, "certs", str(certs), "--agents", "a1,a2", "--hosts", ns.addr_a],
                              capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert made.returncode == 0 and ns.addr_a in made.stdout, made.stdout + made.stderr
        sec = ["--tls", str(certs)]
        endpoint = f"tls/{ns.addr_a}:{PORT}"

    # the two namespaces reach each other only through the veth pair
    ping = subprocess.run(["ip", "netns", "exec", ns.b, "ping", "-c", "1", "-W", "2", ns.addr_a],
                          capture_output=True, text=True, timeout=10) if shutil.which("ping") else None
    if ping is not None:
        assert ping.returncode == 0, f"no path {ns.b} -> {ns.addr_a}: {ping.stdout}{ping.stderr}"

    nodes: list[Node] = []
    rrd = tmp_path / "netns.rrd"
    dash: Node | None = None
    try:
        nodes.append(Node("coordinator", ns.exec_argv(ns.a, [
            *cli, "coordinator", str(SCENARIO), "--run-id", run_id, "--listen", endpoint, *sec,
            "--record-dir", str(records), "--await-dashboard", "30"]), logs))
        dash = Node("dashboard", ns.exec_argv(ns.b, [
            *cli, "dashboard", "--run-id", run_id, "--connect", endpoint, *sec, "--viewer", "save", "--out",
            str(rrd)]), logs)
        t_end = time.monotonic() + 90
        while "dashboard: ready" not in dash.log.read_text(errors="replace"):
            assert dash.proc.poll() is None and time.monotonic() < t_end, dash.describe()
            time.sleep(0.1)
        for aid in ("a1", "a2"):
            nodes.append(Node(f"agent-{aid}", ns.exec_argv(ns.b, [
                *cli, "agent", str(SCENARIO), "--id", aid, "--run-id", run_id, "--connect", endpoint, *sec,
                "--record-dir", str(records), "--steps", str(STEPS), "--wait", "90", "--await-dashboard", "10"]),
                logs))
        deadline = time.monotonic() + 150
        rcs = {n.name: n.wait(deadline) for n in nodes}
        report = "\n".join(n.describe() for n in nodes)
        assert all(rc == 0 for rc in rcs.values()), f"exit codes {rcs}\n{report}"
        dash.proc.send_signal(signal.SIGTERM)
        assert dash.wait(time.monotonic() + 30) == 0, dash.describe()
    finally:
        for n in (*nodes, *([dash] if dash is not None else [])):
            n.kill()
    from _rrd import missing_steps

    assert missing_steps(rrd, ("a1", "a2"), STEPS) == [], dash.describe()

    # the traffic went over the veth link: 2 agents x 50 steps of commands (~630 B) and observations
    veth = ns.counters(ns.a, ns.veth_a)
    assert veth["rx"] > 2 * STEPS * 100 and veth["tx"] > 2 * STEPS * 600, f"veth {ns.veth_a} counters {veth}"

    if secure:
        import json

        meta = json.loads((records / "coordinator.0.json").read_text())
        assert set(meta["sessions"]["bound"]) == {"agent-a1", "agent-a2", "observer-dashboard"}, meta["sessions"]
        assert "mutual TLS on tls/" in nodes[0].log.read_text(errors="replace")
    for name in ("coordinator", "agent-a1", "agent-a2"):
        for ext in (".0.rec", ".0.json"):
            assert (records / f"{name}{ext}").is_file(), f"missing record {name}{ext}\n{report}"

    # the same run in one process, on the deterministic in-memory bus
    from agent.engine import agent_arrays
    from cmda.records import read_piece
    from coordinator.record import coordinator_arrays

    exp = load_experiment(str(SCENARIO))
    ref = run_inproc(exp, run_id, steps=STEPS)
    problems = []
    for agent in ref.agents:
        want = agent.arrays()
        got = agent_arrays(read_piece(records / f"agent-{agent.sender}.0.rec")[0], exp.dt)
        assert got["u"].shape[0] == STEPS, f"agent {agent.sender}: {got['u'].shape[0]} steps recorded, expected {STEPS}"
        problems += _compare(f"agent-{agent.sender}", got, want, skip=("rtt_ms",))
    rows, static, _ = read_piece(records / "coordinator.0.rec")
    dims = {a.id: (a.model.d, a.model.m) for a in exp.agents}
    problems += _compare("coordinator", coordinator_arrays(dims, rows, static), ref.coordinator.arrays(),
                         skip=("solve_ms", "step_ms"))
    assert not problems, "the namespace run differs from the in-process run:\n" + "\n".join(problems)


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_a_sharded_swarm_across_two_network_namespaces(netns_pair: NetnsPair, tmp_path: Path) -> None:
    """Issue #22, beyond one machine: ``scenarios/swarm.yaml`` with 4 agents served by 2 coordinator shards,
    secured. Host A runs shard 1 (the router, ``--listen``, ``--linger``) and agent host h1 (the agents of shard
    1); host B runs shard 2 (``--connect`` to A, identity ``coordinator-s2``) and agent host h2 (the agents of
    shard 2). Shard 2 and its agents reach each other only through A's router over the veth link. Every record
    equals the unsharded in-process run to 1e-9."""
    import json

    import cmda
    from cmda.harness.inproc import run_inproc
    from cmda.harness.shards import merge_coordinators
    from cmda.scenario.load import load_experiment

    ns = netns_pair
    scen = tmp_path / "swarm4.yaml"
    scen.write_text(cmda.load(ROOT / "scenarios" / "swarm.yaml").replace(agents={"count": 4}).to_yaml())
    run_id = f"netns-shards-{uuid.uuid4().hex[:8]}"
    records, logs, certs = tmp_path / "records", tmp_path / "logs", tmp_path / "certs"
    logs.mkdir()
    cli = [sys.executable, "-m", "cmda.cli"]
    made = subprocess.run([*cli, "certs", str(certs), "--agents", "a1-a4", "--hosts", ns.addr_a, "--shards", "2",
                           "--host", "h1=a1-a2", "--host", "h2=a3-a4", "--observers", ""],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert made.returncode == 0 and "coordinator-s2" in made.stdout, made.stdout + made.stderr
    endpoint = f"tls/{ns.addr_a}:{PORT}"
    sec = ["--tls", str(certs), "--run-id", run_id, "--record-dir", str(records)]
    nodes: list[Node] = []
    try:
        router = Node("shard1", ns.exec_argv(ns.a, [*cli, "coordinator", str(scen), "--shard", "1/2", "--listen",
                                                    endpoint, "--linger", *sec]), logs)
        nodes.append(router)
        t_end = time.monotonic() + 90
        while "serving" not in router.log.read_text(errors="replace"):
            assert router.proc.poll() is None and time.monotonic() < t_end, router.describe()
            time.sleep(0.1)
        shard2 = Node("shard2", ns.exec_argv(ns.b, [*cli, "coordinator", str(scen), "--shard", "2/2", "--connect",
                                                    endpoint, *sec]), logs)
        nodes.append(shard2)
        while "serving" not in shard2.log.read_text(errors="replace"):
            assert shard2.proc.poll() is None and time.monotonic() < t_end, shard2.describe()
            time.sleep(0.1)
        hosts = [Node(f"host-{h}", ns.exec_argv(where, [*cli, "agent", str(scen), "--id", ids, "--host", h,
                                                        "--connect", endpoint, *sec, "--steps", str(STEPS),
                                                        "--state-dir", str(tmp_path / "state"), "--wait", "90"]), logs)
                 for h, ids, where in (("h1", "a1-a2", ns.a), ("h2", "a3-a4", ns.b))]
        nodes += hosts
        deadline = time.monotonic() + 150
        rcs = {n.name: n.wait(deadline) for n in (*hosts, shard2)}
        report = "\n".join(n.describe() for n in nodes)
        assert all(rc == 0 for rc in rcs.values()), f"exit codes {rcs}\n{report}"
        assert "routing for the others" in router.log.read_text(errors="replace"), router.describe()
        router.proc.send_signal(signal.SIGTERM)  # it lingers (routes) until stopped
        assert router.wait(time.monotonic() + 30) == 0, router.describe()
    finally:
        for n in nodes:
            n.kill()
    s2 = shard2.log.read_text(errors="replace")
    assert "as coordinator-s2" in s2 and "serving a3-a4" in s2, s2
    meta = json.loads((records / "coordinator-s1.0.json").read_text())
    assert {"coordinator-s2", "host-h1", "host-h2"} <= set(meta["sessions"]["bound"]), meta["sessions"]
    # shard 2's commands and its agents' observations crossed it twice (host batches: ~575 B per agent and step)
    veth = ns.counters(ns.a, ns.veth_a)
    assert veth["rx"] > 2 * 2 * STEPS * 500 and veth["tx"] > 2 * 2 * STEPS * 100, f"veth {ns.veth_a} counters {veth}"

    from agent.engine import agent_arrays
    from cmda.records import read_piece

    exp = load_experiment(str(scen))
    ref = run_inproc(exp, run_id, steps=STEPS)
    problems = []
    for agent in ref.agents:
        got = agent_arrays(read_piece(records / f"agent-{agent.sender}.0.rec")[0], exp.dt)
        assert got["u"].shape[0] == STEPS, f"agent {agent.sender}: {got['u'].shape[0]} steps recorded"
        problems += _compare(f"agent-{agent.sender}", got, agent.arrays(), skip=("rtt_ms",))
    arrays, _ = merge_coordinators(records, {a.id: (a.model.d, a.model.m) for a in exp.agents})
    for aid, d in ((a.id, (a.model.d, a.model.m)) for a in exp.agents):
        from coordinator.record import coordinator_arrays

        want = {k: v for k, v in ref.coordinator.arrays().items() if k.startswith(f"{aid}/")}
        got = {k: v for k, v in arrays.items() if k.startswith(f"{aid}/")}
        assert coordinator_arrays({aid: d}, {}, {}).keys() <= got.keys()
        problems += _compare(f"coordinator/{aid}", got, want, skip=("solve_ms", "step_ms"))
    assert not problems, "the sharded namespace run differs from the in-process run:\n" + "\n".join(problems)
