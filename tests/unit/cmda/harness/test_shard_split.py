"""A fleet split over coordinator shards (issue #22, cmda.harness.shards): the split, the processes of a sharded
run, the shard identities and their ACL, and the merge of the shards' records."""

from __future__ import annotations

import pytest

from cmda.harness import shards as sh
from cmda.transport import security
from cmda.transport.certs import with_host_agents, write_run_certs


def test_the_split_is_contiguous_in_scenario_order_and_even():
    ids = [f"a{i}" for i in range(1, 11)]
    got = sh.split(ids, 3)
    assert [s.agents for s in got] == [tuple(ids[:4]), tuple(ids[4:7]), tuple(ids[7:])]
    assert [s.spec for s in got] == ["1/3", "2/3", "3/3"]
    assert [s.identity for s in got] == ["coordinator", "coordinator-s2", "coordinator-s3"]
    assert [s.router for s in got] == [True, False, False]
    assert sh.shard_of(ids, "2/3") == got[1]
    assert sh.split(ids, 1)[0].agents == tuple(ids)


@pytest.mark.parametrize("spec", ["0/3", "4/3", "3", "a/b", "1/0", "-1/2"])
def test_a_bad_shard_spec_says_what_was_expected(spec):
    with pytest.raises(ValueError, match="expected k/N"):
        sh.parse_spec(spec)


def test_more_shards_than_agents_is_refused():
    with pytest.raises(ValueError, match="one agent at least per shard"):
        sh.split(["a1", "a2"], 3)


def test_hosts_never_straddle_shards_and_are_numbered_across_them():
    ids = [f"a{i}" for i in range(1, 101)]
    placed = sh.groups(sh.split(ids, 2), None)  # auto: 4 hosts in all above 16 agents, 2 per shard
    assert [g.host for _, g in placed] == ["h1", "h2", "h3", "h4"]
    for s, g in placed:
        assert set(g.agents) <= set(s.agents)
    assert sorted(a for _, g in placed for a in g.agents) == sorted(ids)
    small = sh.groups(sh.split(ids[:6], 2), None)  # auto below 17 agents: one process each
    assert [g.host for _, g in small] == [None] * 6
    three = sh.groups(sh.split(ids[:6], 2), 3)
    assert [(s.index, g.host, g.agents) for s, g in three] == [(1, "h1", ("a1", "a2", "a3")),
                                                               (2, "h2", ("a4", "a5", "a6"))]


def test_a_shard_certificate_names_its_agents_and_the_acl_lets_it_command_only_them(tmp_path):
    ids = [f"a{i}" for i in range(1, 7)]
    parts = sh.split(ids, 3)
    rc = write_run_certs(tmp_path, ids, ["dashboard"], agent_hosts={"h1": ids[:2], "h2": ids[2:4], "h3": ids[4:]},
                         shard_agents={s.index: s.agents for s in parts[1:]})
    assert sorted(rc.shards) == [2, 3] and rc.shards[2].cert.name == "coordinator-s2.pem"
    loaded = with_host_agents(security.load_run_certs(tmp_path))
    assert loaded.shard_agents == {2: ("a3", "a4"), 3: ("a5", "a6")}
    who = security.identities_from_certs(loaded, ids)
    assert who.shards[2][0] == "coordinator-s2" and who.expected()["coordinator-s3"] == security.zid_for_cert(
        rc.shards[3].cert)
    acl = security.build_acl("run", who)
    rules = {r["id"]: r for r in acl["rules"]}
    put = set(rules["shard_2_put"]["key_exprs"])
    assert {"cmda/run/cmd/a3", "cmda/run/cmd/a4", "cmda/run/tel/coordinator/coordinator"} <= put
    assert not [k for k in put if "/cmd/" in k and not k.endswith(("/a3", "/a4"))]  # no other agent's commands
    assert "cmda/run/cmdb/h2" in put and not [k for k in put if "/cmdb/" in k and not k.endswith("/h2")]
    assert set(rules["shard_2_rx"]["key_exprs"]) == {"cmda/run/obs/a3", "cmda/run/obs/a4", "cmda/run/obsb/h2"}
    assert set(rules["shard_3_watch_rx"]["key_exprs"]) == {"cmda/run/alive/agent/a5", "cmda/run/alive/agent/a6"}
    # the hosts' rules are unchanged: a host receives commands of its agents only, whoever publishes them
    assert set(rules["host_h3_rx"]["key_exprs"]) == {"cmda/run/cmd/a5", "cmda/run/cmd/a6", "cmda/run/cmdb/h3"}
    subj = {s["id"]: s for s in acl["subjects"]}
    assert subj["s_shard_2"]["cert_common_names"] == ["coordinator-s2"]


def test_the_fleet_tick_counters_sum_counts_and_keep_the_worst_times():
    a = {"ticks": 10, "late": 1, "tick_ms": {"p50": 1.0, "p99": 5.0}, "overloaded": False}
    b = {"ticks": 7, "late": 0, "tick_ms": {"p50": 2.0, "p99": 3.0}, "overloaded": False}
    got = sh._sum_ticks([a, b, None])
    assert got == {"ticks": 17, "late": 1, "tick_ms": {"p50": 2.0, "p99": 5.0}, "overloaded": False}
    assert sh._sum_ticks([None]) is None
