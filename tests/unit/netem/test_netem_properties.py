"""Hypothesis: counters invariant sent + duplicated == delivered + dropped + in_flight, always."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from netem import Link, LinkConfig, ReplayLink

prob = st.floats(0.0, 1.0)
losses = st.one_of(
    st.just({"model": "none"}),
    st.builds(lambda p: {"model": "bernoulli", "p": p}, prob),
    st.builds(lambda p, r: {"model": "markov", "p": p, "rho": r}, prob, st.floats(0.0, 0.99)),
    st.builds(lambda p, r, h, k: {"model": "gilbert_elliott", "p": p, "r": r, "one_minus_h": h, "one_minus_k": k},
              prob, prob, prob, prob),
    st.builds(lambda P, L: {"model": "burst", "rate": P, "mean_burst": L},
              st.floats(0.0, 0.5), st.floats(1.0, 10.0)),
    st.builds(lambda a, b, c, d: {"model": "four_state", "p13": a / 2, "p14": b / 2, "p31": c / 2, "p32": d / 2,
                                  "p23": 0.5}, prob, prob, prob, prob),
)


@st.composite
def configs(draw):
    base = draw(st.sampled_from([0.0, 0.001, 0.02]))
    cfg = {
        "clock": draw(st.sampled_from(["message", "step"])),
        "delay": {"base": base, "jitter": draw(st.sampled_from([0.0, 0.005, 0.05])),
                  "distribution": draw(st.sampled_from(["uniform", "normal", "pareto", "paretonormal"])),
                  "order": draw(st.sampled_from(["fifo", "reorder"]))},
        "loss": draw(losses),
        "duplicate": draw(st.sampled_from([0.0, 0.3, 1.0])),
        "outages": draw(st.lists(st.builds(lambda s, d: {"start": s, "duration": d},
                                           st.floats(0, 1), st.floats(0.01, 0.3)), max_size=2)),
    }
    if base > 0 and draw(st.booleans()):
        cfg["reorder"] = {"probability": draw(prob), "gap": draw(st.integers(1, 4))}
    if draw(st.booleans()):
        cfg["rate"] = {"bytes_per_s": draw(st.sampled_from([1e3, 1e5])), "overhead_bytes": 8}
    if draw(st.booleans()):
        cfg["schedule"] = [{"at": 0.5, "loss": draw(losses), "duplicate": draw(prob)}]
    return LinkConfig.model_validate(cfg)


ops = st.lists(st.tuples(st.sampled_from(["send", "send", "poll", "tick"]), st.floats(0.0, 0.05),
                         st.integers(0, 1500), st.integers(0, 2)), max_size=60)


def invariant(c):
    return c["sent"] + c["duplicated"] == c["delivered"] + c["dropped"] + c["in_flight"]


def drive(link, seq, check=False):
    t, step, got = 0.0, 0, []
    for i, (kind, dt, size, dstep) in enumerate(seq):
        t += dt
        step += dstep
        if kind == "send":
            link.send(i, t, size=size, step=step)
        elif kind == "tick":
            link.tick(t, step)
        else:
            out = link.poll(t)
            got += [(d.payload, d.sent_at, d.deliver_at, d.seq, d.duplicate) for d in out]
            if check:
                assert all(d.sent_at <= d.deliver_at <= t for d in out)
                assert all(a.deliver_at <= b.deliver_at for a, b in zip(out, out[1:]))
        if check:
            c = link.counters()
            assert invariant(c)
            assert (c["in_flight"] == 0) == (link.next_due() is None)
    got += [(d.payload, d.sent_at, d.deliver_at, d.seq, d.duplicate) for d in link.poll(math.inf)]
    return got


@settings(max_examples=150, deadline=None, database=None)
@given(configs(), ops, st.integers(0, 2**32 - 1))
def test_counters_invariant(cfg, seq, seed):
    link = Link(cfg, seed, "prop")
    delivered = drive(link, seq, check=True)
    c = link.counters()
    assert invariant(c) and c["in_flight"] == 0 and link.next_due() is None
    assert len(link.trace) == c["sent"] + c["duplicated"]
    assert sum(c["dropped_by_reason"].values()) == c["dropped"]
    # the recorded trace replays to the same deliveries and counters
    replay = ReplayLink(link.trace, strict=True)
    assert drive(replay, seq) == delivered
    assert replay.counters() == c
