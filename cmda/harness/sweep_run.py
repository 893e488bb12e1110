"""One run of ``cmda sweep`` (the worker side): a grid point in-process, reduced to the sweep's numbers.

**Designs once per sweep.** An agent's offline design (:func:`coordinator.design.design_agent`:
bounds, ``u^a_max``, the tightened sets, ``Q_f``) depends on nominal information only: the agent
without ``W`` (:class:`coordinator.design.NominalAgent`) and four numbers of the experiment (``steps``,
``dt``, ``Gamma``, ``epsilon``). A grid point changes the links, the runtime policy and the seed, none
of which it reads, so every run of a sweep needs the same designs. :class:`DesignCache` (one per
process: :data:`DESIGNS`) keys a design on a digest of exactly those inputs and computes it from
them alone (:class:`DesignInputs`: a design that came to read anything else of the experiment fails
loudly instead of being reused stale). A grid that changed what the design reads (a seed that drew
the initial states, say) would get one design per distinct key, as it should. Each worker process
designs once per distinct agent (a design holds CasADi functions and numpy closures: it is built where
it is used rather than shipped).

**No telemetry without an observer.** The run is :func:`cmda.harness.inproc.run_inproc` without a
dashboard, whose bus drops unobserved publications when they are published.

``reuse_designs=False, telemetry=True`` is the run as it was before both (the baseline of
``benchmarks/sweep.py`` and of the test that the table is unchanged).
"""

from __future__ import annotations

import collections
import hashlib
import threading
import time
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

import numpy as np

from cmda.harness.sweep import CONVERGED_FRACTION


@dataclass(frozen=True)
class DesignInputs:
    """What :func:`coordinator.design.design_agent` reads of the experiment besides the agent: it is
    given this instead of the experiment, so a design reading anything else raises ``AttributeError``."""

    steps: int
    dt: float
    Gamma: np.ndarray
    epsilon: float

    @classmethod
    def of(cls, exp: Any) -> DesignInputs:
        return cls(int(exp.steps), float(exp.dt), np.asarray(exp.Gamma), float(exp.epsilon))


class Uncacheable(TypeError):
    """A design input with no stable digest (a CasADi callback of a plug-in, an unknown object)."""


def _feed(h: Any, v: Any) -> None:
    """Feed ``v`` into the hash ``h`` unambiguously (type tags and lengths), by value."""
    if is_dataclass(v) and not isinstance(v, type):
        h.update(f"<{type(v).__module__}.{type(v).__qualname__}".encode())
        for f in fields(v):
            if f.compare:  # a field left out of equality (a numpy fast path of the same function) is derived
                h.update(f"|{f.name}=".encode())
                _feed(h, getattr(v, f.name))
        h.update(b">")
    elif isinstance(v, np.ndarray):
        h.update(f"a{v.dtype.str}{v.shape}".encode())
        h.update(np.ascontiguousarray(v).tobytes())
    elif v is None or isinstance(v, (bool, int, float, str, np.generic)):
        h.update(f"s{type(v).__name__}:{v!r};".encode())
    elif isinstance(v, (tuple, list)):
        h.update(f"l{len(v)}(".encode())
        for x in v:
            _feed(h, x)
        h.update(b")")
    elif isinstance(v, dict):
        h.update(f"d{len(v)}(".encode())
        for k in sorted(v, key=repr):
            _feed(h, k)
            _feed(h, v[k])
        h.update(b")")
    elif type(v).__module__.split(".")[0] == "casadi" and hasattr(v, "serialize"):
        try:
            text = v.serialize()
        except Exception as exc:  # noqa: BLE001 - a callback-based function cannot be serialized
            raise Uncacheable(f"casadi {type(v).__name__}: {exc}") from None
        h.update(f"c{len(text)}:".encode())
        h.update(text.encode())
    else:
        raise Uncacheable(f"no digest for a {type(v).__module__}.{type(v).__qualname__}")


def design_key(exp: Any, agent: Any) -> str:
    """The digest of everything an agent's design is computed from (``agent``: an ``AgentSpec`` or a
    ``NominalAgent``); raises :class:`Uncacheable` when an input has none."""
    from coordinator.design import NominalAgent, nominal

    a = agent if isinstance(agent, NominalAgent) else nominal(agent)
    h = hashlib.sha256()
    _feed(h, (DesignInputs.of(exp), a))
    return h.hexdigest()


class DesignCache:
    """Agents' designs by :func:`design_key` (least recently used beyond ``size``); thread-safe.
    ``computed``: designs computed, ``reused``: designs served from the cache, ``uncacheable``: designs
    computed because an input had no digest."""

    def __init__(self, size: int = 256):
        self.size = int(size)
        self._designs: collections.OrderedDict[str, Any] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.computed = self.reused = self.uncacheable = 0

    def clear(self) -> None:
        with self._lock:
            self._designs.clear()
            self.computed = self.reused = self.uncacheable = 0

    def designs(self, exp: Any) -> dict[str, Any]:
        """Every agent's design for ``exp`` (what ``coordinator.design.design_all`` gives)."""
        from coordinator.design import design_agent, nominal

        out: dict[str, Any] = {}
        for spec in exp.agents:
            a = nominal(spec)
            try:
                key: str | None = design_key(exp, a)
            except Uncacheable:
                key = None
            with self._lock:
                d = self._designs.get(key) if key is not None else None
                if d is not None:
                    self._designs.move_to_end(key)
                    self.reused += 1
            if d is None:
                d = design_agent(DesignInputs.of(exp), a)  # type: ignore[arg-type] - the inputs it reads
                with self._lock:
                    self.computed += 1
                    if key is None:
                        self.uncacheable += 1
                    else:
                        self._designs[key] = d
                        while len(self._designs) > self.size:
                            self._designs.popitem(last=False)
            out[spec.id] = d
        return out


DESIGNS = DesignCache()  # this process's designs (a worker's, or the caller's with one job)


def run_metrics(data: dict[str, Any], *, adapt: bool = True, steps: int | None = None, run_id: str = "sweep",
                reuse_designs: bool = True, telemetry: bool = False) -> dict[str, Any]:
    """Run one variant in-process and reduce it to the sweep's numbers (no files written).
    ``reuse_designs``: the agents' designs from :data:`DESIGNS`; ``telemetry``: publish the telemetry
    nobody observes (as before; the numbers are the same)."""
    from cmda.harness import report
    from cmda.harness.channel_metrics import plan_errors
    from cmda.harness.inproc import RunFailed, run_inproc
    from cmda.scenario.load import parse_experiment

    t0 = time.perf_counter()
    exp = parse_experiment(data, f"<sweep {run_id}>")
    designs = DESIGNS.designs(exp) if reuse_designs else None
    run = run_inproc(exp, run_id, adapt=adapt, steps=steps, designs=designs, unobserved=telemetry)
    c_arr, c_meta = run.coordinator.arrays(), run.coordinator.counters()
    if c_meta.get("failed"):
        raise RunFailed(c_meta["failed"])
    agents = {a.sender: (a.arrays(), a.counters()) for a in run.agents}
    errors = plan_errors(exp, {aid: arr for aid, (arr, _) in agents.items()})
    traj = report.merge(exp, c_arr, agents)
    mode = "adaptive" if adapt else "baseline"
    met = report.build_metrics(exp, mode, "inproc", "lockstep", traj, c_meta, agents)
    per = met["agents"]
    ratios, state_cost = {}, {}
    for a in exp.agents:
        Q = a.mpc.Q
        x, xr = traj[f"{a.id}/x"], traj[f"{a.id}/x_ref"]
        ex = x[: traj[f"{a.id}/u"].shape[0]] - xr[: traj[f"{a.id}/u"].shape[0]]
        state_cost[a.id] = float(np.einsum("ti,ij,tj->", ex, Q, ex))
        scale = float(np.linalg.norm(a.x0 - a.x_e))
        ratios[a.id] = per[a.id]["final_error"] / scale if scale > 0 else per[a.id]["final_error"]
    out: dict[str, Any] = {
        "cost": float(sum(m["cost"] for m in per.values())),
        "state_cost": float(sum(state_cost.values())),
        "tracking_iae": float(sum(m["tracking_iae"] for m in per.values())),
        "tail_rms": (float("nan") if any(m["tail_rms"] is None for m in per.values())  # shorter than the tail window
                     else float(max(m["tail_rms"] for m in per.values()))),
        "final_error": float(max(m["final_error"] for m in per.values())),
        "final_error_ratio": float(max(ratios.values())),
        "max_state_violation": float(max(m["max_state_violation"] for m in per.values())),
        "max_input_violation": float(max(m["max_input_violation"] for m in per.values())),
    }
    for k in ("commands_missed", "observations_missed", "plan_steps", "fallback_steps", "mpc_failures"):
        out[k] = int(sum(m.get(k, 0) for m in per.values()))
    for direction in ("up", "down"):
        sent = dropped = 0
        for lk in met.get("links", {}).values():
            c = lk.get(direction) or {}
            sent += int(c.get("sent", 0))
            dropped += int(c.get("dropped", 0))
        out[f"loss_{direction}"] = dropped / sent if sent else 0.0
    out.update(errors)
    out["within_x"] = out["max_state_violation"] == 0.0
    out["converged"] = out["final_error_ratio"] < CONVERGED_FRACTION
    out["agent_cost"] = {aid: float(m["cost"]) for aid, m in per.items()}
    out["wall_s"] = time.perf_counter() - t0
    return out


def run_task(task: Any, *, reuse_designs: bool = True,
             telemetry: bool = False) -> tuple[str, dict[str, Any] | None, str | None]:
    """A worker's entry (``task``: a :class:`cmda.harness.sweep.Task`): never raises (the error text
    travels back instead of an exception object, which may not unpickle in the caller)."""
    try:
        res = run_metrics(task.data, adapt=task.adapt, steps=task.steps, run_id=task.run_id,
                          reuse_designs=reuse_designs, telemetry=telemetry)
        return task.key, res, None
    except Exception as exc:  # noqa: BLE001 - reported by the parent (Ctrl-C propagates as usual)
        return task.key, None, f"{type(exc).__name__}: {exc}"
