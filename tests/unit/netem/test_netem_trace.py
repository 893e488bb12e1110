"""Trace save -> load -> ReplayLink reproduces deliveries exactly."""

import io
import math

import pytest

from netem import Link, LinkConfig, ReplayLink, load_trace, save_trace

CFG = LinkConfig.model_validate(
    {
        "delay": {"base": 0.02, "jitter": 0.015, "distribution": "paretonormal", "order": "reorder"},
        "loss": {"model": "four_state", "p13": 0.05, "p31": 0.4, "p32": 0.1, "p23": 0.5, "p14": 0.02},
        "duplicate": 0.1,
        "reorder": {"probability": 0.2, "gap": 3},
        "outages": [{"start": 0.5, "duration": 0.1}],
    }
)


def drive(link, n=2000):
    out = []
    for i in range(n):
        t = i * 1e-3
        link.send(("msg", i), t, size=100 + i % 7, step=i)
        out += link.poll(t)
    out += link.poll(math.inf)
    return [(d.payload, d.sent_at, d.deliver_at, d.seq, d.duplicate) for d in out]


@pytest.mark.parametrize("target", ["trace.json", "trace.json.gz", "bytes", "text"])
def test_save_load_replay_identical(tmp_path, target):
    link = Link(CFG, seed=42, name="a1/down")
    want = drive(link)
    if target in ("bytes", "text"):
        buf = io.BytesIO() if target == "bytes" else io.StringIO()
        save_trace(buf, link, meta={"run": 3})
        buf.seek(0)
        records, meta = load_trace(buf, with_meta=True)
        buf.seek(0)
        replay = ReplayLink.from_file(buf)
    else:
        path = tmp_path / target
        save_trace(path, link, meta={"run": 3})
        records, meta = load_trace(path, with_meta=True)
        replay = ReplayLink.from_file(path, strict=True)
    assert records == link.trace
    assert meta["seed"] == 42 and meta["name"] == "a1/down" and meta["run"] == 3
    assert LinkConfig.model_validate(meta["config"]) == CFG
    assert replay.name == "a1/down"
    got = drive(replay)
    assert got == want
    assert replay.trace == link.trace
    assert replay.counters() == link.counters()


def test_replay_exhausted_and_strict_mismatch():
    link = Link(CFG, seed=1, name="x")
    for i in range(5):
        link.send(i, i * 0.1)
    r = ReplayLink(link.trace)
    for i in range(5):
        r.send(i, i * 0.1)
    with pytest.raises(IndexError, match="exhausted"):
        r.send(5, 1.0)
    strict = ReplayLink(link.trace, strict=True)
    with pytest.raises(ValueError, match="expected send at sent_at=0.0"):
        strict.send(0, 0.05)


def test_replay_at_shifted_times_keeps_delays():
    link = Link(CFG, seed=3, name="x")
    for i in range(100):
        link.send(i, i * 0.01)
    r = ReplayLink(link.trace)
    for i in range(100):
        r.send(i, 10.0 + i * 0.01)
    for a, b in zip(link.trace, r.trace):
        assert a.fate == b.fate and a.reason == b.reason
        if a.fate == "delivered":
            assert b.deliver_at - b.sent_at == pytest.approx(a.deliver_at - a.sent_at, abs=1e-12)


def test_load_rejects_foreign_format():
    with pytest.raises(ValueError, match="expected format"):
        load_trace(io.StringIO('{"format": "other"}'))
