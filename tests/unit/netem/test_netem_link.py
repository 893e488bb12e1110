"""Link behaviour: ordering, reorder/gap, rate, outages, schedule, seeds, transparency, clocks."""

import hashlib
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from netem import (
    BernoulliLoss,
    DelayConfig,
    GilbertElliottLoss,
    Link,
    LinkConfig,
    LinksConfig,
    RateConfig,
    ReorderConfig,
    links_for_agent,
    stable_hash,
    tx_time,
)

GE = GilbertElliottLoss(p=0.05, r=0.3)


def originals(link):
    return [r for r in link.trace if not r.duplicate]


def run(link, n, dt=1e-3, size=0):
    for i in range(n):
        link.send(i, i * dt, size=size)
    return link.poll(math.inf)


# ----------------------------------------------------------------- transparency
def test_zero_impairment_is_transparent():
    link = Link(LinkConfig(), seed=0, name="a1/up")
    t = 0.0
    for k in range(200):
        objs = [object() for _ in range(k % 3 + 1)]
        for o in objs:
            link.send(o, t)
        out = link.poll(t)
        assert [d.payload for d in out] == objs and all(a is b for a, b in zip((d.payload for d in out), objs))
        assert all(d.deliver_at == t and d.sent_at == t and not d.duplicate for d in out)
        assert link.next_due() is None
        t += 0.01 * (k % 4)
    c = link.counters()
    assert c["dropped"] == 0 and c["delivered"] == c["sent"] and c["delay_mean"] == 0.0


# ----------------------------------------------------------------- ordering
def test_fifo_never_reorders():
    cfg = LinkConfig(delay=DelayConfig(base=0.02, jitter=0.05, distribution="normal", order="fifo"))
    out = run(Link(cfg, 1, "x"), 5000)
    seqs = [d.seq for d in out]
    assert seqs == sorted(seqs)
    assert all(a.deliver_at <= b.deliver_at for a, b in zip(out, out[1:]))


def test_reorder_mode_with_large_jitter_reorders():
    cfg = LinkConfig(delay=DelayConfig(base=0.02, jitter=0.01, order="reorder"))
    link = Link(cfg, 1, "x")
    out = run(link, 5000, dt=1e-3)  # jitter 10 ms >> 1 ms inter-send
    assert link.counters()["reordered"] > 1000
    assert all(a.deliver_at <= b.deliver_at for a, b in zip(out, out[1:]))
    # jitter well below the inter-send time: no inversions
    link2 = Link(LinkConfig(delay=DelayConfig(base=0.02, jitter=0.0004, order="reorder")), 1, "x")
    run(link2, 2000, dt=1e-3)
    assert link2.counters()["reordered"] == 0


def test_reorder_gap_follows_netem_rule():
    cfg = LinkConfig(delay=DelayConfig(base=0.01), reorder=ReorderConfig(probability=1.0, gap=5))
    link = Link(cfg, 0, "x")
    run(link, 50, dt=1e-3)
    immediate = [r.seq for r in link.trace if r.deliver_at == r.sent_at]
    assert immediate == list(range(4, 50, 5))  # packets 5, 10, 15, ... (1-based)
    assert all(r.reason == "reorder" for r in link.trace if r.seq in immediate)
    assert all(r.deliver_at == pytest.approx(r.sent_at + 0.01) for r in link.trace if r.seq not in immediate)
    assert link.counters()["gap_reordered"] == 10


def test_reorder_probability_with_gap():
    cfg = LinkConfig(delay=DelayConfig(base=0.01), reorder=ReorderConfig(probability=0.25, gap=5))
    link = Link(cfg, 3, "x")
    n = 20_000
    for i in range(n):
        link.send(i, i * 1e-3)
    flags = [r.reason == "reorder" for r in link.trace]
    since, eligible, hits = 0, 0, 0
    for f in flags:
        if since >= 4:
            eligible += 1
            hits += f
        else:
            assert not f  # never before gap - 1 normally delayed messages
        since = 0 if f else since + 1
    assert hits / eligible == pytest.approx(0.25, abs=0.02)


# ----------------------------------------------------------------- rate
def test_rate_spaces_back_to_back_messages_by_tx_time():
    rate = RateConfig(bytes_per_s=1e6, overhead_bytes=24)
    cfg = LinkConfig(delay=DelayConfig(base=0.02, jitter=0.01, order="reorder"), rate=rate)
    link = Link(cfg, 2, "x")
    for i in range(200):
        link.send(i, 0.0, size=976)
    out = link.poll(math.inf)
    tx = tx_time(976, rate)
    assert tx == pytest.approx(1e-3)
    assert [d.seq for d in out] == list(range(200))  # rate serialises: jitter cannot reorder
    gaps = np.diff([d.deliver_at for d in out])
    assert gaps.min() >= tx - 1e-12
    # once the queue is longer than the jitter, spacing is exactly tx
    assert np.allclose(gaps[20:], tx, rtol=0, atol=1e-12)
    # ATM-like cells: 50 B -> 2 cells of 48 + 5
    assert tx_time(50, RateConfig(bytes_per_s=106.0, cell_size=48, cell_overhead=5)) == pytest.approx(1.0)


def test_rate_idle_link_adds_only_tx_time():
    cfg = LinkConfig(delay=DelayConfig(base=0.005), rate=RateConfig(bytes_per_s=1e5))
    link = Link(cfg, 0, "x")
    for i in range(10):
        link.send(i, i * 1.0, size=100)
    assert [d.deliver_at for d in link.poll(math.inf)] == pytest.approx([i + 0.005 + 1e-3 for i in range(10)])


# ----------------------------------------------------------------- outages and schedule
def test_outage_drops_exactly_messages_sent_inside():
    cfg = LinkConfig.model_validate(
        {"delay": {"base": 0.01}, "outages": [{"start": 1.0, "duration": 0.5}, {"start": 2.5, "duration": 0.25}]}
    )
    link = Link(cfg, 0, "x")
    times = [i * 0.01 for i in range(300)]
    for i, t in enumerate(times):
        link.send(i, t)
    inside = {i for i, t in enumerate(times) if 1.0 <= t < 1.5 or 2.5 <= t < 2.75}
    dropped = {r.seq for r in link.trace if r.fate == "dropped"}
    assert dropped == inside
    assert all(r.reason == "outage" for r in link.trace if r.fate == "dropped")
    assert {d.seq for d in link.poll(math.inf)} == set(range(300)) - inside
    assert link.counters()["burst_lengths"] == {50: 1, 25: 1}


def test_schedule_changes_parameters_at_the_right_time():
    cfg = LinkConfig.model_validate(
        {
            "delay": {"base": 0.01},
            "schedule": [
                {"at": 1.0, "delay": {"base": 0.1}},
                {"at": 2.0, "loss": {"model": "bernoulli", "p": 1.0}},
                {"at": 3.0, "loss": {"model": "none"}, "delay": {"base": 0.0}},
            ],
        }
    )
    link = Link(cfg, 0, "x")
    for i in range(400):
        link.send(i, i * 0.01)
    for r in link.trace:
        t = r.sent_at
        if t < 1.0:
            assert r.fate == "delivered" and r.deliver_at == pytest.approx(t + 0.01)
        elif t < 2.0:
            assert r.fate == "delivered" and r.deliver_at == pytest.approx(t + 0.1)
        elif t < 3.0:
            assert r.fate == "dropped" and r.reason == "loss"
        else:
            assert r.fate == "delivered" and r.deliver_at == t


# ----------------------------------------------------------------- seeds and streams
def fates(link):
    return [(r.seq, r.fate, r.reason, r.deliver_at) for r in link.trace]


def test_same_seed_identical_trace_different_seed_differs():
    cfg = LinkConfig(loss=GE, delay=DelayConfig(base=0.01, jitter=0.01, order="reorder"), duplicate=0.1)
    a, b, c = (Link(cfg, s, "a1/up") for s in (7, 7, 8))
    for link in (a, b, c):
        run(link, 3000)
    assert a.trace == b.trace and a.counters() == b.counters()
    assert fates(a) != fates(c)


def test_different_names_give_independent_streams():
    cfg = LinkConfig(loss=BernoulliLoss(p=0.3))
    a, b = Link(cfg, 7, "a1/up"), Link(cfg, 7, "a1/down")
    run(a, 20_000)
    run(b, 20_000)
    la = np.array([r.fate == "dropped" for r in a.trace], float)
    lb = np.array([r.fate == "dropped" for r in b.trace], float)
    assert abs(np.corrcoef(la, lb)[0, 1]) < 0.03
    assert abs(la.mean() - 0.3) < 0.015 and abs(lb.mean() - 0.3) < 0.015


def test_stable_hash_is_not_pythons_salted_hash():
    want = int.from_bytes(hashlib.blake2b(b"a1/up", digest_size=8).digest(), "little")
    assert stable_hash("a1/up") == want
    code = (
        "from netem import *; l=Link(LinkConfig(loss=BernoulliLoss(p=0.5)),3,'a1/up');"
        "[l.send(i,0.0) for i in range(64)]; print(''.join('01'[r.fate=='dropped'] for r in l.trace))"
    )
    outs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True,
            env={"PYTHONHASHSEED": str(h), "PYTHONPATH": os.pathsep.join(sys.path)},
        ).stdout
        for h in (1, 2)
    }
    assert len(outs) == 1


def test_duplication_leaves_loss_trace_unchanged():
    base = dict(loss=GE, delay=DelayConfig(base=0.01, jitter=0.005, order="reorder"))
    off = Link(LinkConfig(**base), 11, "a3/down")
    on = Link(LinkConfig(**base, duplicate=0.3), 11, "a3/down")
    run(off, 5000)
    run(on, 5000)
    fo = [(r.seq, r.fate, r.reason, r.deliver_at) for r in originals(off)]
    fn = [(r.seq, r.fate, r.reason, r.deliver_at) for r in originals(on)]
    assert fo == fn  # same loss draws and (no rate, reorder order) same delays for originals
    c = on.counters()
    assert c["duplicated"] == pytest.approx(0.3 * 5000, rel=0.08)
    assert c["realised_loss_rate"] == off.counters()["realised_loss_rate"]
    # netem count rule: a lost original that was duplicated still gets one copy through
    dropped = {o.seq for o in originals(on) if o.fate == "dropped"}
    lost_dup = [r.seq for r in on.trace if r.duplicate and r.seq in dropped]
    assert lost_dup and all(
        any(r.duplicate and r.fate == "delivered" for r in on.trace if r.seq == s) for s in lost_dup
    )


# ----------------------------------------------------------------- step clock
def test_step_clock_common_random_numbers():
    cfg = LinkConfig(clock="step", loss=GE, delay=DelayConfig(base=0.005))
    dense, sparse = Link(cfg, 5, "a2/down"), Link(cfg, 5, "a2/down")
    for k in range(3000):
        dense.send(k, k * 0.01, step=k)
        if k % 3 == 0:
            for j in range(k % 2 + 1):  # sometimes two messages in one step
                sparse.send((k, j), k * 0.01, step=k)
    fate_at = {r.step: r.fate for r in dense.trace}
    assert all(r.fate == fate_at[r.step] for r in sparse.trace)
    # the step chain has the GE statistics
    lost = np.array([fate_at[k] == "dropped" for k in range(3000)])
    assert lost.mean() == pytest.approx(0.05 / 0.35, abs=0.03)
    with pytest.raises(ValueError, match="expected step"):
        dense.send("x", 100.0)
    with pytest.raises(ValueError, match="non-decreasing step"):
        dense.send("x", 100.0, step=5)


def test_step_clock_tick_advances_chain_without_sending():
    cfg = LinkConfig(clock="step", loss=GE)
    a, b = Link(cfg, 9, "n"), Link(cfg, 9, "n")
    for k in range(500):
        a.send(k, k * 0.1, step=k)
        b.tick(k * 0.1, step=k)
        if k % 7 == 0:
            b.send(k, k * 0.1, step=k)
    fate_a = {r.step: r.fate for r in a.trace}
    assert all(r.fate == fate_a[r.step] for r in b.trace)


def test_message_clock_advances_per_message():
    cfg = LinkConfig(loss=BernoulliLoss(p=0.5))
    link = Link(cfg, 1, "m")
    for i in range(100):
        link.send(i, 0.0, step=0)  # step is only recorded
    assert 20 < sum(r.fate == "dropped" for r in link.trace) < 80


def test_links_for_agent_names_and_resolution():
    links = LinksConfig.model_validate(
        {"default": {"up": {"loss": {"model": "bernoulli", "p": 0.1}}}, "agents": {"a2": {"down": {"duplicate": 0.5}}}}
    )
    up, down = links_for_agent(links, "a2", seed=1)
    assert (up.name, down.name) == ("a2/up", "a2/down")
    assert up.config.loss.p == 0.1 and down.config.duplicate == 0.5


def test_send_time_must_not_go_backwards():
    link = Link(LinkConfig(), 0, "x")
    link.send(1, 1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        link.send(2, 0.5)
