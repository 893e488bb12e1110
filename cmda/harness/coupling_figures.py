"""Figures of a coupled fleet (issue #27), from the in-process true closed loop (cmda.harness.coupled_loop):

* ``<name>_paths.png``: every agent's true path in the plane of the separation's output ``C x``, the plans
  the coordinator made at a few steps (dashed) and a ``d_min`` disc about each agent at the closest approach;
* ``<name>_couplings.png``: the least true slack of the separation and of the budget per step, tightened
  against untightened, with and without lost commands (``lost``: two agents miss every command of steps
  18-29), on a symmetric-log axis (the untightened loss of margin is ~1e-4 m without loss).

    .venv/bin/python -m cmda.harness.coupling_figures scenarios/formation.yaml --out docs/img
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cmda.harness.coupled_loop import simulate  # noqa: E402
from cmda.scenario.load import load_experiment  # noqa: E402
from coordinator.design import design_all  # noqa: E402

PLAN_STEPS = (15, 24, 30)


def lost_pair(aid: str, t: int) -> bool:
    return aid in ("v1", "v3") and 18 <= t < 30


def figures(scenario: str | Path, out: Path) -> list[Path]:
    exp = load_experiment(scenario)
    ds = design_all(exp)
    sep = next(c for c in exp.couplings if c.kind == "separation")
    runs = {
        "tightened": simulate(exp, ds, keep_plans=PLAN_STEPS),
        "untightened": simulate(exp, ds, tighten=False),
        "tightened, lost commands": simulate(exp, ds, lost=lost_pair),
        "untightened, lost commands": simulate(exp, ds, lost=lost_pair, tighten=False, hedge=False),
    }
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    run = runs["tightened"]
    C = np.asarray(sep.C)
    Y = run.x @ C.T  # (T+1, M, p)
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    t_close = int(np.argmin(run.true[sep.name]))
    for r, aid in enumerate(run.ids):
        col = colours[r % len(colours)]
        ax.plot(Y[:, r, 0], Y[:, r, 1], color=col, lw=1.6, label=aid)
        ax.plot(*Y[0, r], "o", color=col)
        ax.add_patch(plt.Circle(tuple(Y[t_close, r]), sep.d_min / 2, color=col, alpha=0.25))
        for t in PLAN_STEPS:
            P = run.plans[t][aid] @ C.T
            ax.plot(P[:, 0], P[:, 1], "--", color=col, lw=0.8, alpha=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("east position [m]")
    ax.set_ylabel("north position [m]")
    ax.set_title(f"{exp.name}: true paths, plans at steps {', '.join(map(str, PLAN_STEPS))} (dashed),\n"
                 f"discs of d_min/2 at the closest approach (step {t_close})", fontsize=9)
    ax.legend(loc="upper center", ncol=len(run.ids), fontsize=8)
    p = out / f"{exp.name}_paths.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    names = [c.name for c in exp.couplings if c.is_constraint]
    fig, axes = plt.subplots(len(names), 1, figsize=(7.5, 2.6 * len(names)), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        for label, rr in runs.items():
            s = rr.true[name]
            ax.plot(np.arange(s.size) * exp.dt, s, lw=1.2, label=f"{label} (least {s.min():+.2g})")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_ylabel(f"{name}: true slack")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title("least true slack of each coupling constraint (< 0: broken); lost: v1, v3 miss steps "
                         "18-29", fontsize=9)
    p = out / f"{exp.name}_couplings.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--out", type=Path, default=Path("runs") / "figures")
    args = ap.parse_args()
    for p in figures(args.scenario, args.out):
        print(p)


if __name__ == "__main__":
    main()
