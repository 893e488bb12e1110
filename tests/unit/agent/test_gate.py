"""agent.gate: an agent follows one coordinator incarnation at a time (pure state machine)."""

from __future__ import annotations

from agent import gate

A, B = "aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbb"


def _cmds(g, *cmds):
    out = []
    for inc, plan in cmds:
        g, v = gate.on_command(g, inc, plan)
        out.append(v.reason)
    return g, out


def test_a_token_alone_captures_nothing_and_the_first_live_command_is_adopted():
    g = gate.Gate()
    g, out = _cmds(g, (A, 1))
    assert out == [gate.NO_TOKEN] and g.current is None
    g, _ = gate.on_token(g, A, True)
    g, v = gate.on_command(g, A, 1)
    assert v.accepted and v.adopted == A and v.replaced is None and g.following


def test_while_followed_other_incarnations_and_old_plans_are_dropped():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 5)
    g, _ = gate.on_token(g, B, True)  # a second (forged or real) token appears: A stays followed
    g, out = _cmds(g, (B, 10**9), (A, 5), (A, 4), (A, 6))
    assert out == [gate.FOREIGN, gate.STALE, gate.STALE, gate.ACCEPT]
    assert g.current == A and g.last_plan_id == 6 and g.drops == {gate.FOREIGN: 1, gate.STALE: 2}


def test_switch_only_when_the_old_token_is_gone_and_the_old_one_is_retired():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 1)
    g, ev = gate.on_token(g, A, False)
    assert ev.lost == A
    g, out = _cmds(g, (A, 2), (B, 1))
    assert out == [gate.GONE, gate.NO_TOKEN]
    g, _ = gate.on_token(g, B, True)
    g, v = gate.on_command(g, B, 1)
    assert v.accepted and v.adopted == B and v.replaced == A and g.switches == 1
    g, _ = gate.on_token(g, A, True)  # the old incarnation is back: never followed again
    g, out = _cmds(g, (A, 100))
    assert out == [gate.RETIRED] and g.current == B


def test_the_followed_token_coming_back_resumes_its_plan_order():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 7)
    g, _ = gate.on_token(g, A, False)
    g, ev = gate.on_token(g, A, True)
    assert ev.resumed == A
    g, out = _cmds(g, (A, 7), (A, 8))
    assert out == [gate.STALE, gate.ACCEPT]


def test_malformed_tokens_and_incarnations_are_counted():
    g, ev = gate.on_token(gate.Gate(), None, True)
    assert ev.bad and g.drops == {gate.BAD_TOKEN: 1}
    g, v = gate.on_command(g, "x", 1, well_formed=False)
    assert v.reason == gate.BAD_INCARNATION


# --------------------------------------------------------------------------- the lease's fencing token (issue #26)


def test_a_higher_term_is_adopted_at_once_even_while_the_old_token_is_alive():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 5, term=1)
    g, _ = gate.on_token(g, B, True)  # the standby's token (alive all along)
    g, v = gate.on_command(g, B, 6, term=2)  # A stalled: B took the lease; A's token has not gone yet
    assert v.accepted and v.adopted == B and v.replaced == A
    assert g.current == B and g.term == 2 and A in g.retired and g.switches == 1


def test_a_lower_term_is_refused_whoever_sends_it():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_token(g, B, True)
    g, _ = gate.on_command(g, A, 5, term=1)
    g, _ = gate.on_command(g, B, 6, term=2)
    # A comes back from a stall and sends its term-1 plans: retired (its incarnation) before fenced (its term)
    g, v = gate.on_command(g, A, 7, term=1)
    out = [v.reason]
    C = "cccccccccccccccc"
    g, _ = gate.on_token(g, C, True)
    g, v = gate.on_command(g, C, 8, term=1)  # a fresh incarnation of a lower term: fenced
    out.append(v.reason)
    assert out == [gate.RETIRED, gate.FENCED] and g.current == B and g.last_plan_id == 6
    assert g.drops == {gate.RETIRED: 1, gate.FENCED: 1}


def test_a_higher_term_needs_a_live_token_and_an_unretired_incarnation():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 1, term=1)
    g, v = gate.on_command(g, B, 2, term=5)  # no token of B: a forged term captures nothing
    assert v.reason == gate.NO_TOKEN and g.current == A and g.term == 1


def test_terms_zero_keep_the_old_rules():
    g, _ = gate.on_token(gate.Gate(), A, True)
    g, _ = gate.on_command(g, A, 1)
    g, _ = gate.on_token(g, B, True)
    g, v = gate.on_command(g, B, 2)
    assert v.reason == gate.FOREIGN and g.term == 0
