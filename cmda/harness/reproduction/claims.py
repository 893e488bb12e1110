"""The sentences docs/reproduction.md states, as claims: each with the value behind it and whether it holds.

A claim is ``Claim(group, text, holds, measured)``; its key is ``"<group>: <text>"``. ``holds`` is
``True``/``False`` (``None``: not computable, e.g. a tail window longer than the run). Every claim is
written the way the doc states it, so in a correct doc every claim holds: ``cmda reproduce`` exits 1
when one does not, and ``--quick`` when one differs from the reference JSON. The thresholds below are
qualitative ("far from", "within 10 %"), an order of magnitude or more from today's values.
"""

from __future__ import annotations

from typing import Any, Iterable

from cmda.harness.reproduction.claim import Claim, g
from cmda.harness.reproduction.coupling import coupling_claims
from cmda.harness.reproduction.study_claims import claims as study_claims

KW_REL = 1e-6         # "K_T = -W": ||K_T + W|| below this fraction of ||W||
FAR_REL = 0.1         # "K_T does not reach -W": ||K_T + W|| above this fraction of ||W||
NO_CONVERGENCE = 1e-3  # "no asymptotic convergence": the tail's largest error stays above this
SMALL = 0.10          # "small advantage": within 10 %
SAME = 1e-9           # "the same closed loop": relative difference below this


def _lt(a: float | None, b: float | None) -> bool | None:
    return None if a is None or b is None else bool(a < b)


def _rel(a: float, b: float) -> str:
    return f"{(a / b - 1) * 100:+.0f} %" if b else "–"


# --------------------------------------------------------------------------- per case


def _agents(res: dict[str, Any]) -> Iterable[tuple[str, dict[str, Any], dict[str, Any]]]:
    ad, bl = res["modes"]["adaptive"], res["modes"]["baseline"]
    for aid in ad:
        yield aid, ad[aid], bl[aid]


def common(name: str, res: dict[str, Any]) -> list[Claim]:
    out = []
    for aid, a, b in _agents(res):
        out.append(Claim(name, f"{aid}: V_a never increases (adaptive)", bool(a["lyapunov_monotone"]),
                         g(a["lyapunov_monotone"])))
        viol = max(m[k] for m in (a, b) for k in ("max_state_violation", "max_input_violation"))
        out.append(Claim(name, f"{aid}: within X and U at every step (both modes)", viol == 0.0,
                         f"largest violation {g(viol)}"))
    return out


def lowers(name: str, res: dict[str, Any], metric: str, what: str) -> list[Claim]:
    return [Claim(name, f"{aid}: adaptation lowers {what}", _lt(a[metric], b[metric]),
                  f"{g(a[metric])} vs {g(b[metric])}") for aid, a, b in _agents(res)]


def settles_earlier(name: str, res: dict[str, Any]) -> list[Claim]:
    out = []
    for aid, a, b in _agents(res):
        sa, sb = a["settling_step"], b["settling_step"]
        holds = (sb is None or sa < sb) if sa is not None else (None if sb is None else False)
        out.append(Claim(name, f"{aid}: adaptation converges faster (settling step)", holds,
                         f"step {g(sa) if sa is not None else 'never'} vs {g(sb) if sb is not None else 'never'}"))
    return out


def k_learned(name: str, res: dict[str, Any], W_norm: dict[str, float], *, learned: bool, why: str) -> list[Claim]:
    out = []
    for aid, a, _ in _agents(res):
        e, w = a["weight_error_paper"], W_norm[aid]
        holds = e < KW_REL * w if learned else e > FAR_REL * w
        text = f"{aid}: K_T = -W ({why})" if learned else f"{aid}: K_T does not reach -W ({why})"
        out.append(Claim(name, text, bool(holds), f"||K_T + W|| = {g(e)} of ||W|| = {g(w)} (paper units)"))
    return out


def case_claims(name: str, res: dict[str, Any], W_norm: dict[str, float]) -> list[Claim]:
    """The claims of one case (``W_norm``: ||W||_F per agent in the paper's units)."""
    out = common(name, res)
    if name == "wingrock":
        out += lowers(name, res, "tail_rms", "the tail RMS (the MPC alone oscillates more)")
        out += settles_earlier(name, res)
        out += lowers(name, res, "cost", "the cost")
        b = res["modes"]["baseline"]
        out.append(Claim(name, "the MPC alone oscillates more for agent 2 (tail RMS, baseline)",
                         _lt(b["a1"]["tail_rms"], b["a2"]["tail_rms"]),
                         f"a2 {g(b['a2']['tail_rms'])} vs a1 {g(b['a1']['tail_rms'])}"))
        out += k_learned(name, res, W_norm, learned=False, why="no persistent excitation: phi -> 0")
    elif name in ("wingrock-reference", "wingrock_tube-reference"):
        out += lowers(name, res, "tail_rms", "the tail RMS")
        out += lowers(name, res, "cost", "the cost")
    elif name == "wingrock-deg-phi":
        out += lowers(name, res, "tail_rms", "the tail RMS")
        out += k_learned(name, res, W_norm, learned=False, why="no persistent excitation: phi -> 0")
    elif name == "wingrock_tube":
        out += lowers(name, res, "cost", "the cost")
        for aid, a, b in _agents(res):
            out.append(Claim(name, f"{aid}: adaptation does not lower the tail RMS (paper terminal)",
                             not _lt(a["tail_rms"], b["tail_rms"]),
                             f"{g(a['tail_rms'])} vs {g(b['tail_rms'])} ({_rel(a['tail_rms'], b['tail_rms'])})"))
            worst = max(abs(a[k] / b[k] - 1) for k in ("tail_rms", "cost"))
            out.append(Claim(name, f"{aid}: adaptive and baseline within {SMALL:.0%} on tail RMS and cost",
                             bool(worst < SMALL), f"largest difference {worst * 100:.0f} %"))
    elif name.startswith("cstr"):
        for aid, a, b in _agents(res):
            ia, ib = a.get("ignition_s"), b.get("ignition_s")
            out.append(Claim(name, f"{aid}: the reactor ignites in both modes", ia is not None and ib is not None,
                             f"adaptive {g(ia)} s, baseline {g(ib)} s"))
            if a.get("secant_min") is not None:
                out.append(Claim(name, f"{aid}: the secant condition holds at every step (adaptive)",
                                 bool(a["secant_min"] >= 0), f"smallest value {g(a['secant_min'])}"))
        out += k_learned(name, res, W_norm, learned=True, why="sin t is persistently exciting")
        if name in ("cstr", "cstr-reference"):
            for aid, a, b in _agents(res):
                ia, ib = a.get("ignition_s"), b.get("ignition_s")
                out.append(Claim(name, f"{aid}: adaptation ignites the reactor later than the baseline",
                                 None if ia is None or ib is None else bool(ia > ib), f"{g(ia)} s vs {g(ib)} s"))
        if name == "cstr":
            out += lowers(name, res, "tail_rms", "the tail RMS on its window")
            for aid, a, b in _agents(res):
                out.append(Claim(name, f"{aid}: no asymptotic convergence in either mode (tail max > "
                                       f"{NO_CONVERGENCE:g})", bool(min(a["tail_max"], b["tail_max"]) > NO_CONVERGENCE),
                                 f"{g(a['tail_max'])}, {g(b['tail_max'])}"))
                out.append(Claim(name, f"{aid}: adaptation raises the input part of the cost (R ||u - u^r||^2 "
                                       f"counts the cancelling u^a)", bool(a["cost_u"] > b["cost_u"]),
                                 f"{g(a['cost_u'])} vs {g(b['cost_u'])}; state part {g(a['cost_x'])} vs "
                                 f"{g(b['cost_x'])}"))
        if name == "cstr_outage":
            for aid, a, b in _agents(res):
                out.append(Claim(name, f"{aid}: the blackout is played from the buffered plan, no fallback step "
                                       f"(both modes)", all(m["plan_steps"] >= m["commands_missed"] > 0
                                                            and m["fallback_steps"] == 0 for m in (a, b)),
                                 f"commands missed {a['commands_missed']}, {b['commands_missed']}; plan steps "
                                 f"{a['plan_steps']}, {b['plan_steps']}; fallback {a['fallback_steps']}, "
                                 f"{b['fallback_steps']}"))
        if name.startswith("cstr_assumptions"):
            out += lowers(name, res, "tail_rms", "the tail RMS")
            out += lowers(name, res, "final_error", "the final error")
    return out


# --------------------------------------------------------------------------- across cases


def cross_claims(cases: dict[str, dict[str, Any]]) -> list[Claim]:
    out: list[Claim] = []
    for base in ("wingrock", "wingrock_tube", "cstr_assumptions"):
        eq, ref = cases.get(base), cases.get(f"{base}-reference")
        if eq is None or ref is None:
            continue
        for mode in ("adaptive", "baseline"):
            for aid, m in eq["modes"][mode].items():
                r = ref["modes"][mode][aid]
                out.append(Claim("terminal", f"{base} {aid} {mode}: the paper's terminal tracks the reference worse "
                                             f"(tracking_iae and cost higher than about x^r_(t+N))",
                                 bool(m["tracking_iae"] > r["tracking_iae"] and m["cost"] > r["cost"]),
                                 f"iae {g(m['tracking_iae'])} vs {g(r['tracking_iae'])}, cost {g(m['cost'])} vs "
                                 f"{g(r['cost'])}"))
    wr, deg = cases.get("wingrock"), cases.get("wingrock-deg-phi")
    if wr is not None and deg is not None:
        for aid, m in wr["modes"]["adaptive"].items():
            d = deg["modes"]["adaptive"][aid]
            out.append(Claim("units", f"{aid}: with the paper's epsilon adaptation settles later than with the "
                                      f"degree reading of phi", _lt(d["settling_step"], m["settling_step"]),
                             f"step {g(m['settling_step'])} vs {g(d['settling_step'])}"))
            b, bd = wr["modes"]["baseline"][aid], deg["modes"]["baseline"][aid]
            rel = abs(b["cost"] / bd["cost"] - 1)
            out.append(Claim("units", f"{aid}: without adaptation both readings are the same closed loop (cost)",
                             bool(rel < SAME), f"{g(b['cost'])} vs {g(bd['cost'])}"))
    return out


# --------------------------------------------------------------------------- design


def _row(d: dict[str, Any], key: str) -> dict[str, Any]:
    return d["rows"][key]


def design_claims(designs: dict[str, dict[str, Any]]) -> list[Claim]:
    out: list[Claim] = []
    wr = designs.get("wingrock.yaml")
    if wr is not None:
        grp = "design: wingrock.yaml"
        for aid, a in wr["agents"].items():
            out.append(Claim(grp, f"{aid}: Lemma 2 holds (u^a_max < u_max)", bool(a["ua_max"] < a["u_max"]),
                             f"{g(a['ua_max'])} < {g(a['u_max'])}"))
            out.append(Claim(grp, f"{aid}: the automatic tube (ball W', LQR ancillary gain) is empty",
                             a["auto_tube_empty"], f"U_r = [{g(a['auto_U_r'][0][0])}, {g(a['auto_U_r'][1][0])}]"))
        a1, a2 = wr["agents"]["a1"], wr["agents"]["a2"]
        out.append(Claim(grp, "a2: the matched disturbance needs more input than U' leaves (w_bound delta_phi > "
                              "half-width of U')", bool(a2["matched_bound"] > a2["u_prime_half"]),
                         f"{g(a2['matched_bound'])} > {g(a2['u_prime_half'])}"))
        out.append(Claim(grp, "a1: the matched disturbance fits in U' (w_bound delta_phi < half-width of U'): its "
                              "empty tube comes from the ball-W'/LQR construction",
                         bool(a1["matched_bound"] < a1["u_prime_half"]),
                         f"{g(a1['matched_bound'])} < {g(a1['u_prime_half'])}"))
        for aid, b in wr.get("degree_beta", {}).items():
            out.append(Claim(grp, f"{aid}: beta on degrees: u^a_max far above u_max and no feasible reference",
                             bool(b["ua_max"] > 10 * wr["agents"][aid]["u_max"] and b["governor_feasible"] is False),
                             f"u^a_max = {g(b['ua_max'])}, governor feasible {g(b['governor_feasible'])}"))
        b2 = wr.get("degree_beta", {}).get("a2")
        if b2 is not None:
            out.append(Claim(grp, "a2: beta on degrees: the disturbance at x0 exceeds u_max",
                             bool(b2["disturbance_at_x0"] > a2["u_max"]),
                             f"|W phi(x0)| = {g(b2['disturbance_at_x0'])} deg/s^2 vs {g(a2['u_max'])}"))
    tube = designs.get("wingrock_tube.yaml")
    if tube is not None:
        for aid, a in tube["agents"].items():
            out.append(Claim("design: wingrock_tube.yaml", f"{aid}: the automatic tube is non-empty",
                             not a["auto_tube_empty"],
                             f"U_r = [{g(a['auto_U_r'][0][0])}, {g(a['auto_U_r'][1][0])}]"))
    for name, fails in (("cstr.yaml", True), ("cstr_assumptions.yaml", False)):
        d = designs.get(name)
        if d is None:
            continue
        grp = f"design: {name}"
        for row in ("(e) u_max > 2 w_bound delta_phi", "Lemma 2: u_max > u^a_max",
                    "U_r subset U', tightened sets non-empty"):
            r = _row(d, f"reactor: {row}")
            want = False if fails else True
            out.append(Claim(grp, f"cmda check: {row} {'FAILS' if fails else 'holds'}", r["holds"] is want,
                             r["detail"]))
        if fails:
            out.append(Claim(grp, "holding x_e needs an input outside U on part of every period",
                             bool(d["hold_input_outside_U"] > 0),
                             f"u_e - W sin t in [{g(d['hold_input'][0])}, {g(d['hold_input'][1])}], outside U on "
                             f"{d['hold_input_outside_U'] * 100:.0f} % of the period"))
        if d.get("bounds"):
            r = _row(d, "reactor: model: its integration is accurate on X")
            out.append(Claim(grp, "cmda check: the 4-substep RK4 is not accurate on all of X (model row FAILS)",
                             r["holds"] is False, r["detail"][:90]))
            n_ok = sum(1 for v in d["rows"].values() if v["holds"] is True)
            if not fails:
                out.append(Claim(grp, "cmda check: every row but the model's accuracy holds",
                                 n_ok == len(d["rows"]) - 1, f"{n_ok} of {len(d['rows'])} hold"))
            else:
                r = _row(d, "reactor: (c) g h bounded (w_max)")
                out.append(Claim(grp, "cmda check: (c) is unknown (no finite w_max for W = 2)", r["holds"] is None,
                                 r["detail"][:90]))
    return out


# --------------------------------------------------------------------------- the study

def all_claims(results: dict[str, Any]) -> list[Claim]:
    """Every claim of a reproduction.json-shaped ``results`` (``cases``, ``designs``, ``study``)."""
    cases = results.get("cases", {})
    designs = results.get("designs", {})
    W_norm: dict[str, dict[str, float]] = {}
    for name, res in cases.items():
        W_norm[name] = {aid: float(v) for aid, v in res.get("W_norm_paper", {}).items()}
    out: list[Claim] = []
    for name, res in cases.items():
        out += case_claims(name, res, W_norm[name])
    out += cross_claims(cases)
    out += design_claims(designs)
    if results.get("study"):
        out += study_claims(results["study"])
    for name, res in results.get("couplings", {}).items():  # issue #27
        out += coupling_claims(name, res)
    return out


__all__ = ["Claim", "all_claims", "case_claims", "cross_claims", "design_claims", "g", "study_claims"]
