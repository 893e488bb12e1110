"""Figures of a run (matplotlib, headless): states vs reference, controls, weights vs -W.

:func:`make_figures` builds them as :class:`matplotlib.figure.Figure` objects without pyplot (no
backend is chosen or changed, so a notebook keeps its own); :func:`write_figures` saves them as
``<agent>_states.png``, ``<agent>_controls.png``, ``<agent>_weights.png``. Axes and legends name the
states, inputs and features with the scenario's names and units (``names:``; without them ``x_1``,
``u``, ``K_j`` as before).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from cmda.scenario.experiment import Experiment, Signal, signals_of


def axis_label(sig: Signal, default: str) -> str:
    """``roll angle phi [deg]`` for a named signal; ``default`` for one the scenario did not name."""
    if not sig.given:
        return default
    text = f"{sig.label} {sig.name}" if sig.label else sig.name
    return f"{text} [{sig.unit}]" if sig.unit else text


def _save(fig: Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    tmp.replace(path)


FIGURE_AGENTS = 12  # a run folder holds the figures of at most this many agents (the first ones): a swarm's
# thousand agents would be 3000 PNGs and minutes of matplotlib (the fleet is the dashboard's, issue #22)


def write_figures(out: Path, exp: Experiment, traj: dict[str, np.ndarray], *,
                  baseline: dict[str, np.ndarray] | None = None) -> list[Path]:
    """The figures of the first :data:`FIGURE_AGENTS` agents into ``out`` (``Result.figures()`` has any)."""
    paths = []
    shown = replace(exp, agents=exp.agents[:FIGURE_AGENTS])
    for name, fig in make_figures(shown, traj, baseline=baseline).items():
        p = out / f"{name}.png"
        _save(fig, p)
        paths.append(p)
    return paths


def make_figures(exp: Experiment, traj: dict[str, np.ndarray], *,
                 baseline: dict[str, np.ndarray] | None = None) -> dict[str, Figure]:
    """Per agent: ``<id>_states``, ``<id>_controls``, ``<id>_weights`` (with ``baseline``: the
    states of the run without adaptation in the same axes)."""
    figs: dict[str, Figure] = {}
    for a in exp.agents:
        if f"{a.id}/x" not in traj:
            continue
        names = signals_of(a)
        t = traj[f"{a.id}/t"]
        x, xr = traj[f"{a.id}/x"], traj[f"{a.id}/x_ref"]
        d = x.shape[1]
        fig = Figure(figsize=(7, 2.4 * d))
        axes = fig.subplots(d, 1, sharex=True, squeeze=False)
        for i in range(d):
            ax = axes[i, 0]
            ax.plot(t, xr[:, i], "k--", lw=1.2, label="reference $x^r$")
            if baseline is not None and f"{a.id}/x" in baseline:
                ax.plot(baseline[f"{a.id}/t"], baseline[f"{a.id}/x"][:, i], color="tab:orange", lw=1.2,
                        label="tube MPC (no adaptation)")
            ax.plot(t, x[:, i], color="tab:blue", lw=1.4, label="adaptive" if baseline is not None else "state")
            ax.axhline(a.X.lo[i], color="tab:red", lw=0.6, alpha=0.5)
            ax.axhline(a.X.hi[i], color="tab:red", lw=0.6, alpha=0.5)
            ax.set_ylabel(axis_label(names.states[i], f"$x_{i + 1}$"))
            ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="best", fontsize=8)
        axes[0, 0].set_title(f"{exp.name} / {a.id}: states")
        axes[-1, 0].set_xlabel("time [s]")
        figs[f"{a.id}_states"] = fig

        tu = t[:-1]
        m = a.model.m
        fig = Figure(figsize=(7, 2.6 * m))
        axes = fig.subplots(m, 1, sharex=True, squeeze=False)
        for i in range(m):
            ax = axes[i, 0]
            ax.plot(tu, traj[f"{a.id}/u_mpc"][:, i], label="$u^m$ (MPC)")
            ax.plot(tu, traj[f"{a.id}/u_adapt"][:, i], label="$u^a$ (adaptive)")
            ax.plot(tu, traj[f"{a.id}/u"][:, i], "k", lw=1.0, label="$u$ applied")
            ax.plot(tu, traj[f"{a.id}/u_ref"][:, i], "k--", lw=0.8, label="$u^r$")
            ax.axhline(a.U.lo[i], color="tab:red", lw=0.6, alpha=0.5)
            ax.axhline(a.U.hi[i], color="tab:red", lw=0.6, alpha=0.5)
            if names.inputs[i].given:
                ax.set_ylabel(axis_label(names.inputs[i], ""))
            ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="best", fontsize=8)
        axes[0, 0].set_title(f"{exp.name} / {a.id}: control components")
        axes[-1, 0].set_xlabel("time [s]")
        figs[f"{a.id}_controls"] = fig

        K = traj[f"{a.id}/K"]
        fig = Figure(figsize=(7, 3))
        ax = fig.subplots()
        mq = K.shape[1] * K.shape[2]
        Kf = K.reshape(K.shape[0], mq)
        negW = (-a.W).reshape(mq)
        colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
        named = any(s.given for s in names.inputs + names.features)
        for j in range(mq):
            c = colors[j % len(colors)]
            i, k = divmod(j, K.shape[2])
            lab = f"K[{names.inputs[i].name}, {names.features[k].name}]" if named else f"$K_{{{j + 1}}}$"
            ax.plot(t, Kf[:, j], color=c, lw=1.2, label=lab)
            ax.axhline(negW[j], color=c, ls=":", lw=1.0)
        ax.set_title(f"{exp.name} / {a.id}: learned weights $K_t$ (dotted: $-W$, plant ground truth)")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7, ncol=min(mq, 5))
        figs[f"{a.id}_weights"] = fig
    return figs
