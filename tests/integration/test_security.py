"""Security with real processes and real Zenoh sessions on loopback (issue #12, docs/security.md).

* A secured run (certificates from ``cmda certs``, the coordinator a mutual-TLS router with the run's
  ACL, agents its clients) against rogue sessions, each in its own process: no certificate, another
  CA's certificate, plain TCP, a copy of agent a1's certificate from another session id (it connects
  and floods forged commands, observations and tokens), and a1's certificate and session id while
  a1 is connected. Nothing forged reaches any node and the lockstep trajectories equal the
  in-process run's exactly. A negative control shows the same forger getting through without the ACL.
* One session per identity: a second ``cmda agent --id a1`` is refused while a1 runs.
* ``--insecure``: NaN, wrong-shape, oversized, far-future, badly acknowledged and foreign-incarnation
  messages are dropped and counted per reason, no process crashes, no constraint is violated, the
  trajectories are unchanged.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _runtime_helpers import (
    ROOT,
    SCENARIO,
    TelemetryWatch,
    agent_argv,
    coordinator_argv,
    max_abs_diff,
    node_records,
    run_cli,
    traj_from_records,
    wait_for,
)

from cmda.transport import security
from cmda.transport.base import free_port
from cmda.wire import codec, keys
from cmda.wire import messages as msg

pytestmark = pytest.mark.integration
AGENTS = ("a1", "a2")
ROGUE = Path(__file__).resolve().parent / "_rogue.py"
FAKE_INC = "feedfacecafebeef"
OTHER_ZID = "abcdef0123456789abcdef0123456789"


class Rogue:
    """One scripted session (``_rogue.py``) in its own process group, driven over stdin/stdout."""

    def __init__(self, name: str, spec: dict, tmp: Path):
        self.name = name
        path = tmp / f"rogue-{name}.json"
        path.write_text(json.dumps(spec))
        self.p = subprocess.Popen([sys.executable, str(ROGUE), str(path)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  start_new_session=True)
        self.lines: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            with self._cv:
                self.lines.append(line.strip())
                self._cv.notify_all()
        with self._cv:
            self.lines.append("EOF")
            self._cv.notify_all()

    def expect(self, *prefixes: str, timeout: float = 60) -> str:
        """The first line starting with one of ``prefixes`` (AssertionError at the deadline or at EOF)."""
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                for line in self.lines:
                    if line.startswith(prefixes):
                        return line
                    if line == "EOF":
                        raise AssertionError(f"rogue {self.name} exited: {self.lines}; {self.p.stderr.read()[-2000:]}")
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"rogue {self.name}: no {prefixes} within {timeout} s: {self.lines}")
                self._cv.wait(left)

    def send(self, line: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def opened(self) -> bool:
        return self.expect("READY", "OPEN-FAILED").startswith("READY")

    def result(self) -> dict:
        self.send("stop")
        return json.loads(self.expect("RESULT ")[len("RESULT "):])

    def kill(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.p.wait(10)


@pytest.fixture
def rogues(tmp_path):
    made: list[Rogue] = []

    def _make(name: str, spec: dict) -> Rogue:
        r = Rogue(name, spec, tmp_path)
        made.append(r)
        return r

    yield _make
    for r in made:
        r.kill()


def _hdr(run: str, sender: str, step: int, seq: int = 1) -> msg.Header:
    return msg.Header(msg.PROTOCOL_VERSION, run, sender, seq, step, time.time())


def _forged(run: str, inc: str, steps: int) -> list[list[str]]:
    """Well-formed forgeries that a node would act on if they reached it: commands with the real incarnation
    and extreme inputs for every step, observations of a far-off state, design telemetry."""
    out = []
    for a in AGENTS:
        for t in range(0, steps, 5):
            c = msg.Command(_hdr(run, keys.COORDINATOR, t, 10**6 + t), inc, 10**6 + t, t, np.full((20, 1), 59.0),
                            np.zeros((21, 2)), np.zeros(2), np.zeros(1), True, 0.1, False)
            out.append([keys.cmd(run, a), codec.encode(c).hex()])
        for t in range(1, steps, 25):
            o = msg.Observation(_hdr(run, a, t, 10**6 + t), np.array([25.0, -25.0]), np.zeros(1), -1, -1,
                                np.zeros(1), 0, False)
            out.append([keys.obs(run, a), codec.encode(o).hex()])
    out.append([keys.telemetry(run, "design", "a2"), b"FORGED".hex()])
    out.append([keys.telemetry(run, "agent", "a1"), b"FORGED".hex()])
    return out


def _client(rc: security.RunCerts, node: security.NodeFiles, ep: str, **over) -> dict:
    return {**security.client_settings(rc.ca, node, [ep]), **over}


@pytest.mark.timeout(240)
def test_rogue_sessions_cannot_change_what_any_agent_does(spawn, tmp_path, run_id, inproc_trajectories, zsession,
                                                          rogues):
    steps = 300
    certs, other = tmp_path / "certs", tmp_path / "other"
    rc_, so, se = run_cli(["certs", str(certs), "--agents", "a1,a2"], 60, tmp_path / "logs", name="certs")
    assert rc_ == 0 and "its private key was not kept" in so, se
    assert run_cli(["certs", str(other), "--agents", "a1"], 60, tmp_path / "logs", name="certs-other")[0] == 0
    rc, orc = security.load_run_certs(certs), security.load_run_certs(other)
    assert not (certs / "ca.key").exists() and sorted(rc.agents) == ["a1", "a2"]
    ep = f"tls/127.0.0.1:{free_port()}"
    rec = tmp_path / "records"
    coord = spawn("coordinator", coordinator_argv(run_id, ep, rec, "--tls", str(certs)))
    coord.wait_output("serving", 60)
    inc = re.search(r"\(incarnation ([0-9a-f]{16})\)", coord.stdout()).group(1)

    a1_cfg = security.client_settings(rc.ca, rc.agents["a1"], [ep])
    no_cert = {k: v for k, v in a1_cfg.items() if "connect_certificate" not in k and "connect_private_key" not in k
               and k != "id"}
    foreign = security.client_settings(rc.ca, orc.agents["a1"], [ep])  # trusts our CA, presents another CA's cert
    plain = {k: v for k, v in no_cert.items() if not k.startswith("transport/link/tls")}
    plain.update({"connect/endpoints": [ep.replace("tls/", "tcp/")], "transport/link/protocols": ["tcp"]})
    spy = {"subs": [keys.whole_run(run_id)], "max_s": 120}
    forged = _forged(run_id, inc, steps)
    tokens = [keys.coordinator_token(run_id, FAKE_INC), keys.alive(run_id, "agent", "a2")]
    refused = {name: rogues(name, {"settings": cfg, **spy}) for name, cfg in
               (("no-certificate", no_cert), ("other-ca", foreign), ("plain-tcp", plain))}
    copy = rogues("a1-copy", {"settings": dict(a1_cfg, id=OTHER_ZID), "puts": forged, "tokens": tokens,
                              "rate_hz": 100, **spy})
    same = rogues("a1-same-session-id", {"settings": a1_cfg, "puts": forged, "wait_go": True, **spy})
    assert {name: r.opened() for name, r in refused.items()} == dict.fromkeys(refused, False)
    assert copy.opened()  # it connects (a valid certificate) and floods from now until the run is over
    same.expect("WAITING")

    ags = [spawn(f"agent-{a}", agent_argv(a, run_id, ep, rec, "--tls", str(certs), steps=steps)) for a in AGENTS]
    tel = TelemetryWatch(zsession(ep, certs), run_id)
    tel.wait_step("a1", 2, 60, watch=(coord, *ags))
    same.send("go")  # a1's certificate and session id, while a1 is connected
    assert not same.opened()
    assert tel.step("a1") < steps - 1, "a1 had finished before the second session tried: the test proved nothing"
    for p in (*ags, coord):
        assert p.wait(120) == 0, p.describe()
    got = copy.result()
    tel.close()

    # the forger ran during the whole run, and received nothing but its own puts (seen locally)
    assert got["sent"] > 10 * len(forged), got["sent"]
    own = {k for k, _ in forged}
    assert set(got["received"]) <= own, got["received"]
    meta = node_records(rec)
    c = meta["coordinator"]
    assert c["rejected"] == {} and meta["agent-a1"]["rejected"] == {} and meta["agent-a2"]["rejected"] == {}
    followed = {k: meta["agent-a1"]["incarnation"][k] for k in ("followed", "switches", "retired")}
    assert followed == {"followed": inc, "switches": 0, "retired": []}  # (and term 0: no standby in this run)
    assert meta["agent-a1"]["incarnation"]["term"] == 0
    assert c["sessions"]["impostor_attempts"] == 1 and set(c["sessions"]["bound"]) == {
        "agent-a1", "agent-a2", "observer-dashboard"}
    assert "a second session presents agent-a1's certificate" in coord.stdout()
    diff = max_abs_diff(traj_from_records(rec), inproc_trajectories(steps))
    print(f"\n{got['sent']} forged puts from a copy of a1's certificate during the run; refused: "
          f"{sorted(refused)} and a1's own session id; max difference to the in-process run {diff:g}")
    assert diff == 0.0


@pytest.mark.timeout(120)
def test_control_without_the_acl_the_same_forger_gets_through(tmp_path, run_id, rogues):
    """Negative control for the test above: mutual TLS alone does not authorise (the rogue script works)."""
    from cmda.transport.certs import write_run_certs
    from cmda.transport.zenoh import ZenohTransport

    rc = write_run_certs(tmp_path / "certs", AGENTS, [])
    ep = f"tls/127.0.0.1:{free_port()}"
    settings = security.router_settings(run_id, rc, [ep], AGENTS)
    del settings["access_control"]
    router = ZenohTransport("router", settings=settings)
    got: list[str] = []
    try:
        router.subscribe(keys.all_obs(run_id), lambda k, p: got.append(k))
        copy = rogues("copy", {"settings": dict(security.client_settings(rc.ca, rc.agents["a1"], [ep]), id=OTHER_ZID),
                               "puts": [[keys.obs(run_id, "a2"), b"FORGED".hex()]], "rate_hz": 100})
        assert copy.opened()
        wait_for(lambda: len(got) > 20, 30, "forged observations at the router without the ACL")
        copy.result()
    finally:
        router.close()
    assert set(got) == {keys.obs(run_id, "a2")}


@pytest.mark.timeout(150)
def test_a_second_session_with_an_agents_identity_is_refused(spawn, tmp_path, run_id, zsession):
    """One session per identity (refuse): ``cmda agent --id a1`` again while a1 runs cannot connect; a1 is unharmed."""
    from cmda.transport.certs import write_run_certs

    steps = 120
    certs = tmp_path / "certs"
    write_run_certs(certs, AGENTS)
    ep = f"tls/127.0.0.1:{free_port()}"
    rec, rec2 = tmp_path / "records", tmp_path / "records-dup"
    rt = ("--tls", str(certs), "--clock", "realtime")
    coord = spawn("coordinator", coordinator_argv(run_id, ep, rec, *rt))
    coord.wait_output("serving", 60)
    ags = [spawn(f"agent-{a}", agent_argv(a, run_id, ep, rec, *rt, steps=steps)) for a in AGENTS]
    tel = TelemetryWatch(zsession(ep, certs), run_id)
    tel.wait_step("a1", 5, 60, watch=(coord, *ags))
    dup = spawn("agent-a1-again", agent_argv("a1", run_id, ep, rec2, *rt, "--wait", "2", steps=steps))
    assert dup.wait(60) == 2, dup.describe()
    at = tel.step("a1")
    assert at < steps - 1, "a1 had finished before the second session tried"
    err = dup.stderr()
    assert "another session already holds the identity agent-a1" in err and "Traceback" not in err, err
    for p in (*ags, coord):
        assert p.wait(60) == 0, p.describe()
    tel.close()
    meta = node_records(rec)
    assert meta["agent-a1"]["steps"] == steps and meta["agent-a1"]["rejected"] == {}
    assert not meta["agent-a1"]["coordinator_lost"] and meta["coordinator"]["agents"]["a1"]["done"]
    assert not rec2.exists()
    print(f"\nthe second `cmda agent --id a1` was refused while a1 was at step {at} of {steps}")


# --------------------------------------------------------------------------- --insecure: the wire checks


def _bad_commands(run: str, step: int, inc: str) -> list[tuple[str, bytes]]:
    """(expected reason, payload) of commands that decode but must not be used."""
    def cmd(u, *, start=step, incarnation=inc, x_plan=None):
        u = np.asarray(u, float)
        return codec.encode(msg.Command(_hdr(run, keys.COORDINATOR, start, 5), incarnation, start, start, u,
                                        np.zeros((21, 2)) if x_plan is None else x_plan, np.zeros(2), np.zeros(1),
                                        True, 0.1, False))
    return [("non-finite", cmd(np.full((20, 1), np.nan))),
            ("wrong-shape", cmd(np.zeros((20, 3)))),
            ("oversized", cmd(np.zeros((200_000, 1)))),
            ("step-window", cmd(np.full((20, 1), 1.0), start=step + 10**6)),
            ("bad-incarnation", cmd(np.full((20, 1), 1.0), incarnation="not-an-incarnation")),
            ("gate", cmd(np.full((20, 1), 1.0)))]  # well formed, but not the followed coordinator's incarnation


def _bad_observations(run: str, step: int) -> list[tuple[str, bytes]]:
    def obs(x, *, at=step, source=0, u=np.zeros(1)):
        return codec.encode(msg.Observation(_hdr(run, "a1", at, 5), np.asarray(x, float), u, -1, -1, u, source,
                                            False))
    return [("non-finite", obs([np.nan, 0.0])),
            ("wrong-shape", obs([0.0, 0.0, 0.0])),
            ("oversized", obs(np.zeros(100_000))),
            ("step-window", obs([1.0, 1.0], at=step + 10**6)),
            ("bad-value", obs([1.0, 1.0], source=7))]


@pytest.mark.timeout(150)
def test_insecure_invalid_messages_are_dropped_counted_and_change_nothing(spawn, tmp_path, run_id, endpoint,
                                                                           zsession, inproc_trajectories):
    from cmda.scenario.load import load_experiment

    steps = 300
    rec = tmp_path / "records"
    a_ep = {a: f"tcp/127.0.0.1:{free_port()}" for a in AGENTS}
    ags = [spawn(f"agent-{a}", agent_argv(a, run_id, endpoint, rec, "--insecure", "--listen", a_ep[a], steps=steps))
           for a in AGENTS]
    s = zsession(a_ep["a1"])  # a direct link to a1 (peers), which is waiting for a coordinator
    tel = TelemetryWatch(s, run_id)
    pub_cmd = s.declare_publisher(keys.cmd(run_id, "a1"))
    wait_for(lambda: pub_cmd.matching_status.matching, 60, "a subscriber on cmd/a1 (agent a1)", watch=ags)
    sent: dict[str, dict[str, int]] = {"a1": {}, "coordinator": {}}

    def burst(kind: str, step: int, pub, gate: str = "foreign-incarnation") -> None:
        items = (_bad_commands(run_id, step, FAKE_INC) if kind == "cmd" else _bad_observations(run_id, step))
        for why, payload in items:
            pub.put(payload)
            who, why = ("a1", gate if why == "gate" else why) if kind == "cmd" else ("coordinator", why)
            sent[who][why] = sent[who].get(why, 0) + 1

    burst("cmd", 0, pub_cmd, gate="no-coordinator-token")  # before the run: handled first, no token alive yet
    coord = spawn("coordinator", coordinator_argv(run_id, endpoint, rec, "--insecure"))
    coord.wait_output("serving", 60)
    assert "INSECURE" in coord.stderr() and all("INSECURE" in a.stderr() for a in ags)
    pub_obs = zsession(endpoint).declare_publisher(keys.obs(run_id, "a1"))
    wait_for(lambda: pub_obs.matching_status.matching, 30, "a subscriber on obs/a1 (the coordinator)", watch=(coord,))
    tel.wait_step("a1", 1, 60, watch=(coord, *ags))
    at: list[int] = []
    for _ in range(3):  # during the run
        if tel.step("a1") >= steps - 30:
            break
        step = tel.step("a1") + 1
        at.append(step)
        burst("obs", step, pub_obs)
        burst("cmd", step, pub_cmd)
        time.sleep(0.05)
    for p in (*ags, coord):
        assert p.wait(90) == 0, p.describe()
    meta = node_records(rec)
    got_a1, got_c = meta["agent-a1"]["rejected"], meta["coordinator"]["rejected"]
    print(f"\nbursts at a1 steps {at}; sent {sent}; rejected: a1 {got_a1}, coordinator {got_c}, "
          f"a2 {meta['agent-a2']['rejected']}")
    assert at, "no burst was sent during the run"
    assert meta["agent-a2"]["rejected"] == {}
    for who, got in (("a1", got_a1), ("coordinator", got_c)):
        for why, n in sent[who].items():
            assert 1 <= got.get(why, 0) <= n, (who, why, got, sent[who])
    # reported once per reason (and per 10 s: this run is shorter), as events (published on tel/event/<node>)
    for who, got in (("agent-a1", got_a1), ("coordinator", got_c)):
        first = [m.group(1) for e in meta[who]["events"]
                 if (m := re.match(r"dropped a message \(([a-z-]+):", e["text"]))]
        assert sorted(first) == sorted(got), (who, first, got)
    assert all(meta[k]["steps"] == steps for k in ("agent-a1", "agent-a2"))
    traj = traj_from_records(rec)
    exp = load_experiment(SCENARIO)
    for a in exp.agents:  # no constraint is violated
        assert np.all(np.isfinite(traj[f"{a.id}/x"])) and np.all(np.isfinite(traj[f"{a.id}/u"]))
        assert max(a.X.distance_outside(x) for x in traj[f"{a.id}/x"]) == 0.0
        assert max(a.U.distance_outside(u) for u in traj[f"{a.id}/u"]) == 0.0
    assert max_abs_diff(traj, inproc_trajectories(steps)) == 0.0


@pytest.mark.timeout(60)
def test_hand_started_nodes_without_tls_say_they_are_insecure(tmp_path):
    rc, so, se = run_cli(["agent", str(SCENARIO), "--id", "a1", "--connect", "tcp/127.0.0.1:9", "--wait", "0.5"],
                         30, tmp_path / "logs")
    assert "INSECURE" in se and "--tls DIR" in se, se
    rc, so, se = run_cli(["agent", str(SCENARIO), "--id", "a1", "--tls", str(tmp_path / "nowhere")], 30,
                         tmp_path / "logs", name="cmda-tls")
    assert rc == 2 and "ca.pem" in se and "cmda certs" in se and "Traceback" not in se, se
