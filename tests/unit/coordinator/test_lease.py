"""coordinator.lease: who of an active coordinator and its standbys commands (pure state machine, issue #26)."""

from __future__ import annotations

from coordinator import lease as lz

A, B, C = "aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbb", "cccccccccccccccc"


def test_the_first_active_holds_term_1_and_a_standby_none():
    a = lz.start(A, active=True, now=0.0)
    b = lz.start(B, active=False, now=0.0)
    assert (a.active, a.term, a.holder) == (True, 1, A)
    assert (b.active, b.term, b.holder) == (False, 0, None)


def test_a_standby_follows_the_beats_and_takes_over_when_the_token_goes():
    b = lz.start(B, active=False, now=0.0)
    b, ch = lz.on_beat(b, A, 1, 0.1)
    assert ch.action is None and (b.term, b.holder, b.heard_any) == (1, A, True)
    b, ch = lz.on_token(b, C, False, 0.2)  # another token: nothing
    assert ch.action is None
    b, ch = lz.on_token(b, A, False, 0.2)
    assert ch.action == lz.TAKE_OVER and "token" in ch.why
    b = lz.take_over(b, 0.2)
    assert (b.active, b.term, b.holder, b.took_over) == (True, 2, B, 1)


def test_a_standby_takes_over_after_the_lease_without_a_beat_and_not_before():
    b = lz.start(B, active=False, now=0.0, lease_s=0.5)
    b, _ = lz.on_beat(b, A, 1, 1.0)
    for t in (1.2, 1.5):
        b, ch = lz.on_tick(b, t)
        assert ch.action is None, t
    b, ch = lz.on_tick(b, 1.51)
    assert ch.action == lz.TAKE_OVER and "no lease beat" in ch.why


def test_a_standby_that_never_heard_a_beat_waits_the_start_up_grace():
    b = lz.start(B, active=False, now=0.0, lease_s=0.5)
    b, ch = lz.on_tick(b, 0.5 + lz.STARTUP_S)
    assert ch.action is None
    b, ch = lz.on_tick(b, 0.51 + lz.STARTUP_S)
    assert ch.action == lz.TAKE_OVER


def test_an_active_one_that_hears_a_higher_term_stands_down_and_ignores_lower_ones():
    a = lz.start(A, active=True, now=0.0)
    a, ch = lz.on_beat(a, C, 0, 0.1)
    assert ch.action is None and a.active
    a, ch = lz.on_beat(a, B, 2, 0.2)
    assert ch.action == lz.STAND_DOWN and not a.active and (a.term, a.holder, a.stood_down) == (2, B, 1)
    a, ch = lz.on_beat(a, A, 9, 0.3)  # its own beats (the transport echoes nothing, but if it did): ignored
    assert ch.action is None and a.term == 2


def test_two_that_took_the_same_term_keep_the_higher_incarnation():
    b = lz.take_over(lz.start(B, active=False, now=0.0), 1.0)
    c = lz.take_over(lz.start(C, active=False, now=0.0), 1.0)
    assert b.term == c.term == 1
    b, ch_b = lz.on_beat(b, C, 1, 1.1)
    c, ch_c = lz.on_beat(c, B, 1, 1.1)
    assert ch_b.action == lz.STAND_DOWN and ch_c.action is None and c.active and not b.active


def test_a_standby_ignores_an_older_holder_once_it_knows_a_newer_term():
    b = lz.start(B, active=False, now=0.0)
    b, _ = lz.on_beat(b, C, 3, 1.0)
    b, _ = lz.on_beat(b, A, 1, 1.4)  # a stalled, superseded coordinator's late beat
    assert (b.term, b.holder, b.heard_at) == (3, C, 1.0)
