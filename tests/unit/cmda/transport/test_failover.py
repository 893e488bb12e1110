"""cmda.transport.failover: the router of a run with hot standbys and the coordinators' ACL (issue #26)."""

from __future__ import annotations

import pytest

from cmda.harness.standby import parse_outage
from cmda.transport import failover, security
from cmda.transport.certs import write_run_certs


def test_identities():
    assert failover.identities(2) == ["coordinator", "coordinator-1", "coordinator-2", "router"]
    with pytest.raises(ValueError):
        failover.standby_identity(-1)


def test_the_router_admits_each_coordinator_identity_with_its_own_session(tmp_path):
    rc = write_run_certs(tmp_path / "c", ["a1", "a2"], ["dashboard"], extra=failover.identities(1)[1:])
    router = failover.node(rc, failover.ROUTER)
    d = failover.router_only_settings("r1", rc, router, ["tls/127.0.0.1:7447"], ["a1", "a2"], 1)
    assert d["mode"] == "router" and d["id"] == security.zid_for_cert(router.cert)
    assert d["transport/link/tls/listen_certificate"] == str(router.cert)
    acl = d["access_control"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    for cn in ("coordinator", "coordinator-1"):
        s = subjects[f"s_{cn.replace('-', '_')}"]
        assert s["cert_common_names"] == [cn] and s["zids"] == [security.zid_for_cert(failover.node(rc, cn).cert)]
    rules = {r["id"]: r for r in acl["rules"]}
    put = rules["coordinator_1_put"]
    assert put["flows"] == ["ingress"] and "cmda/r1/cmd/*" in put["key_exprs"] and "cmda/r1/lease/*" in put["key_exprs"]
    # nobody else may put commands or lease beats
    others = [r for r in acl["rules"] if not r["id"].startswith("coordinator") and "put" in r["messages"]
              and r["flows"] == ["ingress"]]
    assert others and not any(k.startswith(("cmda/r1/cmd", "cmda/r1/lease")) for r in others for k in r["key_exprs"])


def test_a_missing_standby_certificate_is_named(tmp_path):
    rc = write_run_certs(tmp_path / "c", ["a1"], [])
    with pytest.raises(FileNotFoundError, match="coordinator-1"):
        failover.node(rc, "coordinator-1")


def test_parse_outage():
    assert parse_outage("a2@3-7.5") == ("a2", 3.0, 7.5)
    for bad in ("a2", "a2@7-3", "@1-2", "a2@x-2"):
        with pytest.raises(ValueError, match="--outage"):
            parse_outage(bad)
