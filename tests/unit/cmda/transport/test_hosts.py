"""Agent hosts' identities (issue #22, docs/security.md): the agents a host speaks for are in its
certificate, and the router's ACL gives it exactly their keys."""

from __future__ import annotations

import pytest

from cmda.transport import security
from cmda.transport.certs import host_agents, with_host_agents, write_run_certs


def test_a_host_certificate_names_its_agents_and_they_get_no_identity_of_their_own(tmp_path):
    ids = [f"a{i}" for i in range(1, 8)]
    rc = write_run_certs(tmp_path, ids, ["dashboard"], agent_hosts={"h1": ids[:5], "h2": ["a6"]})
    assert sorted(rc.agents) == ["a7"] and sorted(rc.hosts) == ["h1", "h2"]
    assert host_agents(rc.hosts["h1"].cert) == tuple(ids[:5]) and host_agents(rc.agents["a7"].cert) == ()
    loaded = with_host_agents(security.load_run_certs(tmp_path))
    assert loaded.host_agents == {"h1": tuple(ids[:5]), "h2": ("a6",)}
    who = security.identities_from_certs(loaded, ids)
    assert sorted(who.agents) == ["a7"] and who.hosts["h1"][0] == "host-h1" and who.hosts["h1"][2] == tuple(ids[:5])
    assert who.expected()["host-h1"] == security.zid_for_cert(rc.hosts["h1"].cert)


def test_the_acl_gives_a_host_exactly_its_agents_keys(tmp_path):
    ids = ["a1", "a2", "a3"]
    rc = with_host_agents(write_run_certs(tmp_path, ids, [], agent_hosts={"h1": ["a1", "a2"], "h2": ["a3"]}))
    acl = security.build_acl("run", security.identities_from_certs(rc, ids))
    rules = {r["id"]: r for r in acl["rules"]}
    put = set(rules["host_h1_put"]["key_exprs"])
    assert {"cmda/run/obs/a1", "cmda/run/obs/a2", "cmda/run/tel/status/a2", "cmda/run/tel/link/a1-up"} <= put
    assert not [k for k in put if k.endswith(("/a3", "a3-up"))]
    # and its own batch keys (runtime.host_messages): out obsb/h1, in cmdb/h1, none of h2's
    assert "cmda/run/obsb/h1" in put and not [k for k in put if "/obsb/" in k and k != "cmda/run/obsb/h1"]
    assert set(rules["host_h1_rx"]["key_exprs"]) == {"cmda/run/cmd/a1", "cmda/run/cmd/a2", "cmda/run/cmdb/h1"}
    assert set(rules["host_h1_sub"]["key_exprs"]) == {"cmda/run/cmd/a1", "cmda/run/cmd/a2", "cmda/run/cmdb/h1"}
    assert set(rules["host_h2_rx"]["key_exprs"]) == {"cmda/run/cmd/a3", "cmda/run/cmdb/h2"}
    assert not [k for r in rules.values() if r["id"].startswith("agent_") for k in r["key_exprs"] if "/cmdb/" in k
                or "/obsb/" in k]  # an agent alone has no batch keys
    subj = {s["id"]: s for s in acl["subjects"]}
    assert subj["s_host_h1"]["cert_common_names"] == ["host-h1"]


def test_an_agent_spoken_for_twice_is_refused(tmp_path):
    rc = with_host_agents(write_run_certs(tmp_path / "x", ["a1", "a2"], [], agent_hosts={"h1": ["a1"]}))
    both = security.RunCerts(rc.dir, rc.ca, rc.coordinator, {**rc.agents, "a1": rc.hosts["h1"]}, rc.observers,
                             rc.hosts, rc.host_agents)
    with pytest.raises(ValueError, match="one identity per agent"):
        security.identities_from_certs(both, ["a1", "a2"])
    two = security.RunCerts(rc.dir, rc.ca, rc.coordinator, rc.agents, rc.observers, rc.hosts,
                            {"h1": ("a1",), "h9": ("a1",)})
    with pytest.raises(ValueError, match="in one host certificate"):
        security.identities_from_certs(two, ["a1", "a2"])
    with pytest.raises(ValueError, match="at most one host"):
        write_run_certs(tmp_path / "y", ["a1", "a2"], [], agent_hosts={"h1": ["a1"], "h2": ["a1"]})
