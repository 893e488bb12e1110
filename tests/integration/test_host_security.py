"""A host speaks only for the agents it hosts (issue #22, docs/security.md "Agent hosts").

Certificates from ``cmda certs --host h1=a1,a2 --host h2=a3,a4``: one ``host-<name>`` identity per
process, its agents written into its certificate, the coordinator's ACL giving it exactly their keys.
The real host h2 runs a3 and a4 (``cmda agent --id a3,a4 --host h2 --tls``). A rogue session holding
host h1's certificate, key and session id -- a legitimate identity of the run -- floods forged
observations of a3 and a4, forged commands (with the real incarnation) and telemetry for them, and
subscribes to the whole run; the run uses host batches (``runtime.host_messages``), and the rogue also
forges those: on h2's batch key, on its own (with a3 in it) and a command batch to h2. Its puts on its own
agents' keys arrive (positive control: the identity is bound and authorised); everything it sends about
a3 and a4 is dropped at the router, or by the coordinator (a3's row in h1's own batch), it receives
none of a3's commands, nothing forged reaches the coordinator or the host, and a3's and a4's
trajectories equal the in-process run's.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path

import numpy as np
import pytest
from _runtime_helpers import coordinator_argv, node_records, run_cli
from test_security import Rogue, _hdr

import cmda
from cmda.transport import security
from cmda.transport.base import free_port
from cmda.wire import codec, keys
from cmda.wire import messages as msg

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
STEPS = 120


def _forged(run: str, inc: str) -> list[list[str]]:
    out = []
    for t in range(0, STEPS, 5):
        c = msg.Command(_hdr(run, keys.COORDINATOR, t, 10**6 + t), inc, 10**6 + t, t, np.full((20, 1), 59.0),
                        np.zeros((21, 2)), np.zeros(2), np.zeros(1), True, 0.1, False)
        out.append([keys.cmd(run, "a4"), codec.encode(c).hex()])
    for a in ("a3", "a4"):
        for t in range(1, STEPS, 20):
            o = msg.Observation(_hdr(run, a, t, 10**6 + t), np.array([14.0, -7.0]), np.zeros(1), -1, -1,
                                np.zeros(1), 0, False)
            out.append([keys.obs(run, a), codec.encode(o).hex()])
        out.append([keys.telemetry(run, "agent", a), b"FORGED".hex()])
        out.append([keys.telemetry(run, "status", a), b"FORGED".hex()])
    out.append([keys.telemetry(run, "agent", "a1"), b"FORGED".hex()])  # its own agent's key: allowed (control)
    # host batches (runtime.host_messages): a3's observation in h2's batch key (the ACL: only h2 may put there),
    # in its own batch key (allowed: the coordinator drops the row, h1's certificate does not name a3), and
    # a command batch to h2 (only the coordinator may put command batches)
    rows = [msg.Observation(_hdr(run, "a3", t, 10**6 + t), np.array([14.0, -7.0]), np.zeros(1), -1, -1, np.zeros(1),
                            0, False) for t in (1, 2)]
    for h in ("h1", "h2"):
        ob = msg.ObservationBatch.of(_hdr(run, h, 1, 10**6), rows[:1] if h == "h1" else rows)
        out.append([keys.obs_batch(run, h), codec.encode(ob).hex()])
    cb = msg.CommandBatch.of(_hdr(run, keys.COORDINATOR, 1, 10**6), inc, ["a4"], [msg.Command(
        _hdr(run, keys.COORDINATOR, 1, 10**6), inc, 10**6, 1, np.full((20, 1), 59.0), np.zeros((21, 2)), np.zeros(2),
        np.zeros(1), True, 0.1, False)])
    out.append([keys.cmd_batch(run, "h2"), codec.encode(cb).hex()])
    return out


@pytest.mark.timeout(300)
def test_a_host_cannot_speak_for_an_agent_it_does_not_host(spawn, tmp_path, run_id, zsession):
    exp = cmda.load(ROOT / "scenarios" / "swarm.yaml").replace(agents={"count": 4},
                                                                runtime={"join_timeout": 5.0, "host_messages": True})
    scen = tmp_path / "swarm4.yaml"
    scen.write_text(exp.to_yaml())
    certs = tmp_path / "certs"
    code, so, se = run_cli(["certs", str(certs), "--agents", "a1-a4", "--host", "h1=a1,a2", "--host", "h2=a3,a4"],
                           60, tmp_path / "logs", name="certs")
    assert code == 0, se
    rc = security.load_run_certs(certs)
    assert sorted(rc.hosts) == ["h1", "h2"] and rc.agents == {}  # hosted agents have no identity of their own
    ep = f"tls/127.0.0.1:{free_port()}"
    rec = tmp_path / "records"
    coord = spawn("coordinator", coordinator_argv(run_id, ep, rec, "--tls", str(certs), scenario=scen))
    coord.wait_output("serving", 90)
    inc = re.search(r"\(incarnation ([0-9a-f]{16})\)", coord.stdout()).group(1)

    spy = zsession(ep, certs)  # an observer: what reaches telemetry subscribers
    seen: dict[str, int] = {}
    lock = threading.Lock()

    def on_tel(s) -> None:
        if s.payload.to_bytes() == b"FORGED":
            with lock:
                seen[str(s.key_expr)] = seen.get(str(s.key_expr), 0) + 1

    sub = spy.declare_subscriber(keys.all_telemetry(run_id), on_tel)
    forged = _forged(run_id, inc)
    rogue = Rogue("host-h1", {"settings": security.client_settings(rc.ca, rc.hosts["h1"], [ep]), "puts": forged,
                              "subs": [keys.whole_run(run_id)], "rate_hz": 50, "max_s": 200}, tmp_path)
    try:
        assert rogue.opened()  # host h1's own certificate and session id: it connects
        host = spawn("host-h2", [*_cli(), "agent", str(scen), "--id", "a3,a4", "--host", "h2", "--run-id", run_id,
                                 "--tls", str(certs), "--connect", ep, "--record-dir", str(rec), "--steps", str(STEPS),
                                 "--state-dir", str(tmp_path / "state"), "--wait", "60"])
        assert host.wait(200) == 0, host.describe()
        assert coord.wait(120) == 0, coord.describe()
        got = rogue.result()
    finally:
        rogue.kill()
        sub.undeclare()
    assert got["sent"] > 5 * len(forged), got["sent"]
    with lock:
        forged_seen = dict(seen)
    # control: the rogue is host h1, bound and authorised for its own agents' keys
    assert forged_seen.get(keys.telemetry(run_id, "agent", "a1"), 0) > 0, forged_seen
    # nothing it said about a3 or a4 reached anyone
    assert not [k for k in forged_seen if k.endswith(("/a3", "/a4"))], forged_seen
    assert got["received"].get(keys.cmd(run_id, "a3"), 0) == 0, got["received"]  # it reads none of a3's commands
    # nor h2's command batches: what it gets on cmdb/h2 is its own forgery (a session receives its own puts),
    # put once per round of its list after a3's forged status, which it gets no more often
    rx = got["received"]
    assert 0 < rx.get(keys.cmd_batch(run_id, "h2"), 0) <= rx.get(keys.telemetry(run_id, "status", "a3"), 0), rx
    meta = node_records(rec, scen)
    # the one forgery the ACL lets through (a3's row in h1's own batch key) is dropped by the coordinator
    rejected = meta["coordinator"]["rejected"]
    assert set(rejected) == {"not-hosted"} and rejected["not-hosted"] > 0, rejected
    assert meta["coordinator"]["host_messages"]["batches_in"] > 0  # h2's own batches came in
    assert meta["agent-a3"]["rejected"] == {} and meta["agent-a4"]["rejected"] == {}
    assert {"host-h1", "host-h2"} <= set(meta["coordinator"]["sessions"]["bound"])
    assert "host-h2 connected" in coord.stdout()

    from cmda.harness import report
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment

    mine = load_experiment(scen, "a3,a4")
    c_arr, _, agents = report.load_nodes(rec, mine)
    hosted = report.merge(mine, c_arr, agents)
    run = run_inproc(mine, run_id, steps=STEPS)
    for node in run.agents:
        ref = node.arrays()
        for k in ("x", "u", "K"):
            a, b = np.asarray(hosted[f"{node.sender}/{k}"]), ref[k]
            assert a.shape == b.shape, (node.sender, k)
            d = float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b))))
            assert d <= 1e-10, f"{node.sender}/{k} differs by {d:.3g} of its scale"


def _cli() -> list[str]:
    import sys

    return [sys.executable, "-m", "cmda.cli"]
