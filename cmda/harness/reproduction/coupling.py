"""The coupled fleet's claims (issue #27, docs/coupling.md): scenarios/formation.yaml's true closed loop,
in process (cmda.harness.coupled_loop), tightened and untightened, with and without lost commands (v1 and
v3 miss every command of steps 18-29), and through the coordinator node (run_inproc: the serving path).
Each variant's least true slack per coupling constraint is the measurement."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cmda.harness.reproduction.claim import Claim, g

ROOT = Path(__file__).resolve().parents[3]
COUPLED = ("formation",)
LOST = ("v1", "v3")
LOST_STEPS = (18, 30)


def _lost(aid: str, t: int) -> bool:
    return aid in LOST and LOST_STEPS[0] <= t < LOST_STEPS[1]


def run_coupling(name: str) -> dict[str, Any]:
    from cmda.harness.coupled_loop import simulate, true_slack
    from cmda.harness.inproc import run_inproc
    from cmda.scenario.load import load_experiment
    from coordinator.design import design_all

    exp = load_experiment(ROOT / "scenarios" / f"{name}.yaml")
    ds = design_all(exp)
    variants = {"tightened": dict(), "untightened": dict(tighten=False),
                "tightened, lost": dict(lost=_lost), "untightened, lost": dict(lost=_lost, tighten=False, hedge=False)}
    out: dict[str, Any] = {"scenario": f"scenarios/{name}.yaml", "steps": exp.steps, "variants": {}}
    for label, kw in variants.items():
        run = simulate(exp, ds, **kw)
        out["variants"][label] = {"least_slack": {k: float(v.min()) for k, v in run.true.items()},
                                  "least_planned": {k: float(np.nanmin(v)) for k, v in run.planned.items()},
                                  "failures": run.failures, "lost": run.lost}
    node = run_inproc(exp, f"{name}-coupled")
    ids = tuple(a.id for a in exp.agents)
    arrs = {n.sender: n.arrays() for n in node.agents}
    X = np.stack([arrs[a]["x"] for a in ids], axis=1)
    U = np.stack([arrs[a]["u"] for a in ids], axis=1)
    out["node"] = {"least_slack": {k: float(v.min()) for k, v in true_slack(exp.couplings, ids, X, U).items()},
                   "coupled_solves": int(node.coordinator.batcher.coupled)}
    return out


def coupling_claims(name: str, res: dict[str, Any]) -> list[Claim]:
    v = res["variants"]
    grp = f"coupling: {name}"

    def least(label: str) -> str:
        return ", ".join(f"{k} {g(s)}" for k, s in v[label]["least_slack"].items())

    kept = lambda label: all(s >= 0.0 for s in v[label]["least_slack"].values())  # noqa: E731
    node = res["node"]["least_slack"]
    lo, hi = LOST_STEPS
    return [
        Claim(grp, "tightened, the true closed loop keeps every coupling constraint (adaptive)", kept("tightened"),
              f"least true slack: {least('tightened')}"),
        Claim(grp, "untightened, every plan keeps the separation but the true states break it",
              v["untightened"]["least_planned"]["apart"] >= 0.0 and v["untightened"]["least_slack"]["apart"] < 0.0,
              f"least planned {g(v['untightened']['least_planned']['apart'])}, true "
              f"{g(v['untightened']['least_slack']['apart'])}"),
        Claim(grp, f"{' and '.join(LOST)} missing steps {lo}-{hi - 1}: tightened with the hedge, every coupling is "
              "kept on the buffered plans", kept("tightened, lost"), f"least true slack: {least('tightened, lost')}"),
        Claim(grp, "the same losses untightened break the separation and the budget",
              all(s < 0.0 for s in v["untightened, lost"]["least_slack"].values()),
              f"least true slack: {least('untightened, lost')}"),
        Claim(grp, "through the coordinator node (serving path), the true closed loop keeps every coupling",
              all(s >= 0.0 for s in node.values()), ", ".join(f"{k} {g(s)}" for k, s in node.items())),
    ]
