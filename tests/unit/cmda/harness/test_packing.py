"""How ``cmda run`` packs agents into processes (cmda.harness.packing)."""

from __future__ import annotations

import pytest

from cmda.harness.packing import AUTO_HOSTS, AUTO_SINGLE_MAX, pack


def test_auto_keeps_one_process_per_agent_for_few_agents():
    ids = [f"a{i}" for i in range(1, AUTO_SINGLE_MAX + 1)]
    groups = pack(ids)
    assert [g.agents for g in groups] == [(a,) for a in ids] and all(g.host is None for g in groups)
    assert groups[0].name == "agent a1" and groups[0].log == "agent-a1.log"


@pytest.mark.parametrize("M", [AUTO_SINGLE_MAX + 1, 100, 1000, 1001])
def test_auto_packs_many_agents_into_a_few_hosts_in_order(M):
    ids = [f"a{i}" for i in range(1, M + 1)]
    groups = pack(ids)
    assert len(groups) == AUTO_HOSTS
    assert [a for g in groups for a in g.agents] == ids
    assert [g.host for g in groups] == [f"h{k}" for k in range(1, AUTO_HOSTS + 1)]
    assert groups[0].name == "host h1" and groups[0].log == "host-h1.log"


def test_a_requested_count_per_process():
    ids = [f"a{i}" for i in range(1, 11)]
    assert [len(g.agents) for g in pack(ids, 4)] == [4, 4, 2]
    assert all(g.host is None for g in pack(ids, 1))
    with pytest.raises(ValueError, match=">= 1"):
        pack(ids, 0)
