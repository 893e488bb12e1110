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
