"""Tests for cmda.keys: key builders, id validation, and ``matches`` against Zenoh's semantics."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmda.wire import keys


def test_builders():
    assert keys.obs("r1", "a1") == "cmda/r1/obs/a1"
    assert keys.cmd("r1", "a_2") == "cmda/r1/cmd/a_2"
    assert keys.telemetry("run-x", "agent", "a1") == "cmda/run-x/tel/agent/a1"
    assert keys.alive("r", "coordinator", "c0") == "cmda/r/alive/coordinator/c0"
    assert keys.all_obs("r") == "cmda/r/obs/*"
    assert keys.all_telemetry("r") == "cmda/r/tel/**"
    assert keys.all_alive("r") == "cmda/r/alive/*/*"
    assert keys.all_alive("r", "agent") == "cmda/r/alive/agent/*"
    assert keys.whole_run("r") == "cmda/r/**"
    assert keys.last_chunk("cmda/r/obs/a1") == "a1"
    assert keys.last_chunk("a1") == "a1"


def test_wildcards_select_the_builders_keys():
    run = "r1"
    assert keys.matches(keys.all_obs(run), keys.obs(run, "a1"))
    assert not keys.matches(keys.all_obs(run), keys.cmd(run, "a1"))
    assert not keys.matches(keys.all_obs("r2"), keys.obs(run, "a1"))
    assert keys.matches(keys.all_telemetry(run), keys.telemetry(run, "agent", "a1"))
    assert keys.matches(keys.all_telemetry(run), keys.telemetry(run, "event", "coordinator"))
    assert not keys.matches(keys.all_telemetry(run), keys.obs(run, "a1"))
    assert keys.matches(keys.all_alive(run), keys.alive(run, "agent", "a1"))
    assert keys.matches(keys.all_alive(run, "coordinator"), keys.alive(run, "coordinator", "c"))
    assert not keys.matches(keys.all_alive(run, "coordinator"), keys.alive(run, "agent", "a1"))
    for k in (keys.obs(run, "a"), keys.cmd(run, "a"), keys.telemetry(run, "agent", "a"), keys.alive(run, "agent", "a")):
        assert keys.matches(keys.whole_run(run), k)
        assert not keys.matches(keys.whole_run("other"), k)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "a b", "ä", "x" * 65, "a$b", "a?", "a#", "a\n"])
def test_invalid_ids_rejected(bad):
    for build in (lambda: keys.obs(bad, "a"), lambda: keys.obs("r", bad), lambda: keys.cmd("r", bad),
                  lambda: keys.telemetry(bad, "agent", "a"), lambda: keys.telemetry("r", "agent", bad),
                  lambda: keys.alive("r", "agent", bad), lambda: keys.all_obs(bad), lambda: keys.whole_run(bad),
                  lambda: keys.all_telemetry(bad), lambda: keys.all_alive(bad)):
        with pytest.raises(ValueError, match="expected 1-64 characters"):
            build()


@pytest.mark.parametrize("ok", ["a", "A-z_0", "x" * 64, "-", "_"])
def test_valid_ids_accepted(ok):
    assert keys.obs(ok, ok) == f"cmda/{ok}/obs/{ok}"


@pytest.mark.parametrize("pattern, key, expected", [
    ("a/b", "a/b", True),
    ("a/b", "a/c", False),
    ("a/*", "a/b", True),
    ("a/*", "a", False),             # * is exactly one chunk
    ("a/*", "a/b/c", False),
    ("*/b", "a/b", True),
    ("a/**", "a", True),             # ** matches zero chunks
    ("a/**", "a/b/c/d", True),
    ("**", "a/b", True),
    ("**/d", "a/b/c/d", True),
    ("**/d", "d", True),
    ("a/**/d", "a/d", True),
    ("a/**/d", "a/b/c/d", True),
    ("a/**/d", "a/b/c", False),
    ("a/*/**", "a", False),
    ("a/*/**", "a/b", True),
    ("a/b", "a/b/c", False),
    ("a/b/c", "a/b", False),
    ("cmda/r/tel/**", "cmda/r/telx/y", False),
])
def test_matches_zenoh_semantics_cases(pattern, key, expected):
    assert keys.matches(pattern, key) is expected


CHUNKS_P = st.sampled_from(["a", "b", "*", "**"])
CHUNKS_K = st.sampled_from(["a", "b", "c"])


@given(p=st.lists(CHUNKS_P, min_size=1, max_size=5), k=st.lists(CHUNKS_K, min_size=1, max_size=6))
@settings(max_examples=250, deadline=None)
def test_matches_agrees_with_zenoh(p, k):
    zenoh = pytest.importorskip("zenoh")
    pattern, key = "/".join(p), "/".join(k)
    canon = zenoh.KeyExpr.autocanonize(pattern)
    assert keys.matches(pattern, key) == zenoh.KeyExpr(str(canon)).includes(zenoh.KeyExpr(key)), (pattern, key)
