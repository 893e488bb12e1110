"""A fleet split over several coordinator processes run as one (issue #22, "beyond one machine").

``cmda run --shards N`` (``runtime.shards``) splits the scenario's agents, in scenario order, into ``N``
contiguous slices of nearly equal size (:func:`split`); each slice is served by its own coordinator
process, ``cmda coordinator SCENARIO --shard k/N``, which resolves, designs and serves only its agents
(:func:`shard_of`). Agents are packed into processes within their shard (:func:`groups`), so a host never
speaks to two coordinators.

* **Topology.** Shard 1 is the run's Zenoh router (identity ``coordinator``, the secured router with the
  run's access-control list, as an unsharded coordinator is); shards 2..N are its clients, as the
  agents, the dashboard and the launcher are. Every node dials one endpoint, shard 1's.
* **Identity.** Shard ``k >= 2`` presents ``coordinator-s<k>.pem``, whose HOSTED_AGENTS extension (the
  one host certificates carry, signed by the run's CA) names its agents: the router's ACL lets it
  receive only their observations and liveliness and publish commands only to them
  (:func:`cmda.transport.security.build_acl`).
* **Following.** Every shard draws its own incarnation and declares its token
  ``alive/coordinator/<incarnation>``; an agent's gate (``agent/gate.py``) follows the first incarnation
  whose command reaches it, and only its shard may command it (the ACL; with ``--insecure``, only its
  shard does). A restarted shard is a new incarnation its agents switch to, as after an unsharded
  coordinator's restart; the other shards' agents never see a command of it.
* **Supervision.** The launcher starts shard 1, waits for its ready file and its link, then the other
  shards (their ready files: each has prepared its fleet), then the dashboard and the agents; each shard
  is a supervised child restarted (``--resume``) by ``runtime.restart``.
* **Records.** Shard ``k`` streams ``nodes/coordinator-s<k>.<piece>.rec``; :func:`merge_coordinators`
  merges each shard over its incarnations and the shards into one coordinator record, so the report and
  ``metrics.json`` hold every agent, with the per-shard tick counters under ``coordinator.shards``.
* **Telemetry.** Every shard publishes on the keys and with the header sender of the one coordinator
  (``tel/coordinator/coordinator``, ``tel/event/coordinator``): a dashboard sees every shard's
  ``CoordinatorTick`` without knowing there are shards.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROUTER = 1            # the shard that is the run's Zenoh router
RECORD_PREFIX = "coordinator-s"
_SPEC = re.compile(r"([1-9][0-9]*)/([1-9][0-9]*)")


@dataclass(frozen=True)
class Shard:
    index: int                 # 1..count
    count: int
    agents: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"s{self.index}"

    @property
    def spec(self) -> str:
        """``k/N``, as ``cmda coordinator --shard`` takes it."""
        return f"{self.index}/{self.count}"

    @property
    def router(self) -> bool:
        return self.index == ROUTER

    @property
    def identity(self) -> str:
        """The certificate CN: the router is ``coordinator``, shard ``k`` another ``coordinator-s<k>``."""
        return "coordinator" if self.router else shard_identity(self.index)

    @property
    def record(self) -> str:
        """The name of its record pieces in ``nodes/``."""
        return f"{RECORD_PREFIX}{self.index}"

    @property
    def child(self) -> str:
        """Its name in the launcher's messages and logs (shard 1 is ``coordinator``, as unsharded)."""
        return "coordinator" if self.router else f"coordinator {self.name}"

    @property
    def log(self) -> str:
        return "coordinator.log" if self.router else f"coordinator-{self.name}.log"

    @property
    def ready(self) -> str:
        return "coordinator.ready" if self.router else f"coordinator-{self.name}.ready"


def shard_identity(index: int) -> str:
    """The certificate CN of shard ``index >= 2`` (``coordinator-s2``)."""
    if index < 2:
        raise ValueError(f"shard: expected an index >= 2 (shard 1 is the router, identity 'coordinator'), got {index}")
    return f"coordinator-s{int(index)}"


def parse_spec(text: str) -> tuple[int, int]:
    """``k/N`` -> (k, N) with ``1 <= k <= N``; ValueError naming what was expected."""
    m = _SPEC.fullmatch(text.strip())
    if m is None or not 1 <= int(m.group(1)) <= int(m.group(2)):
        raise ValueError(f"expected k/N with 1 <= k <= N (e.g. 2/3), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def split(agent_ids: Sequence[str], count: int) -> list[Shard]:
    """``count`` shards of contiguous agents in scenario order, sizes differing by at most one."""
    n = len(agent_ids)
    if not 1 <= count <= max(n, 1):
        raise ValueError(f"shards: expected 1 to {n} (one agent at least per shard), got {count}")
    base, extra = divmod(n, count)
    out, i = [], 0
    for k in range(count):
        size = base + (k < extra)
        out.append(Shard(k + 1, count, tuple(agent_ids[i:i + size])))
        i += size
    return out


def shard_of(agent_ids: Sequence[str], spec: str) -> Shard:
    k, n = parse_spec(spec)
    return split(agent_ids, n)[k - 1]


def groups(shards: Sequence[Shard], requested: int | None) -> list[tuple[Shard, Any]]:
    """The agent processes of a sharded run: each shard's agents packed on their own
    (:func:`cmda.harness.packing.pack`), host names numbered across shards (h1, h2, ...)."""
    from dataclasses import replace

    from cmda.harness.packing import AUTO_HOSTS, pack, per_process

    out, h = [], 0
    total = sum(len(s.agents) for s in shards)
    for s in shards:
        per = requested
        if per is None and per_process(total, None) > 1:  # auto: AUTO_HOSTS hosts in all, at least one a shard
            per = -(-len(s.agents) // -(-AUTO_HOSTS // len(shards)))
        for g in pack(list(s.agents), per if per is not None else 1):
            if g.host is not None:
                h += 1
                g = replace(g, host=f"h{h}")
            out.append((s, g))
    return out


# --------------------------------------------------------------------------- records


def shard_records(nodes: Path) -> list[str]:
    """The record names of the shards that wrote to ``nodes`` (``coordinator-s1``, ...), by index."""
    names = {p.name.split(".")[0] for p in nodes.glob(f"{RECORD_PREFIX}*.*")}
    return sorted((n for n in names if n[len(RECORD_PREFIX):].isdigit()), key=lambda n: int(n[len(RECORD_PREFIX):]))


def merge_coordinators(nodes: Path, dims: Mapping[str, tuple[int, int]]) -> tuple[dict[str, np.ndarray],
                                                                                   dict[str, Any]]:
    """The coordinator record of a run: one coordinator's (:func:`cmda.harness.pieces.merge_coordinator`),
    or the shards' merged. Each agent's rows and counters come from the shard that served it; events,
    rejections and decode errors are summed; ``restarts`` counts the restarts of every shard;
    ``shards`` holds each shard's tick counters, incarnations and restarts."""
    from cmda.harness.pieces import merge_coordinator
    from cmda.records import load_pieces, percentiles

    names = shard_records(nodes)
    if not names:
        return merge_coordinator(nodes, dims)
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"agents": {}, "events": [], "rejected": {}, "decode_errors": 0, "failed": None,
                            "restarts": 0, "incarnations": [], "truncated_pieces": [], "timed_out": False,
                            "links": {}, "shards": {}}
    for name in names:
        served = {a for p in load_pieces(nodes, name) for a in (p[2].get("agents") or {})}
        served |= {k.split("/")[0] for p in load_pieces(nodes, name) for k in p[0]}
        mine = {a: d for a, d in dims.items() if a in served}
        arr, m = merge_coordinator(nodes, mine, name=name)
        arrays.update(arr)
        meta["agents"].update(m.get("agents", {}))
        meta["events"] += m.get("events", [])
        for k, v in (m.get("rejected") or {}).items():
            meta["rejected"][k] = meta["rejected"].get(k, 0) + v
        meta["decode_errors"] += int(m.get("decode_errors", 0) or 0)
        meta["failed"] = meta["failed"] or m.get("failed")
        meta["restarts"] += int(m.get("restarts", 0))
        meta["incarnations"] += m.get("incarnations", [])
        meta["truncated_pieces"] += [f"{name}.{i}" for i in m.get("truncated_pieces", [])]
        meta["timed_out"] = meta["timed_out"] or bool(m.get("timed_out"))
        meta["links"].update(m.get("links") or {})
        if m.get("sessions") is not None:  # the router's view of the sessions
            meta["sessions"] = m["sessions"]
        meta["shards"][name.removeprefix("coordinator-")] = {
            "agents": len(mine), "restarts": int(m.get("restarts", 0)), "incarnations": m.get("incarnations", []),
            "ticks": m.get("ticks")}
    meta["ticks"] = _sum_ticks([s["ticks"] for s in meta["shards"].values()])
    for a in dims:  # an agent no shard ever wrote about still gets its (empty) columns
        if f"{a}/steps" not in arrays:
            from coordinator.record import coordinator_arrays

            arrays.update(coordinator_arrays({a: dims[a]}, {}, {}))
    cat = [arrays[f"{a}/solve_ms"] for a in dims if f"{a}/solve_ms" in arrays]
    cat_step = [arrays[f"{a}/step_ms"] for a in dims if f"{a}/step_ms" in arrays]
    meta["solve_ms"] = percentiles(np.concatenate(cat) if cat else np.zeros(0))
    meta["step_ms"] = percentiles(np.concatenate(cat_step) if cat_step else np.zeros(0))
    return arrays, meta


def _sum_ticks(ticks: list[Any]) -> dict[str, Any] | None:
    """The fleet's tick counters: counts summed over the shards, times (``tick_ms``: p50/p99/max) the worst shard's."""
    ticks = [t for t in ticks if isinstance(t, dict)]
    if not ticks:
        return None
    out: dict[str, Any] = {}
    for t in ticks:
        for k, v in t.items():
            if isinstance(v, dict):
                old = out.setdefault(k, {})
                for q, x in v.items():
                    if isinstance(x, (int, float)) and not isinstance(x, bool):
                        old[q] = max(old.get(q, x), x)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                out[k] = out.get(k, 0) + v
            else:
                out.setdefault(k, v)
    return out


def select(scenario: str, spec: str) -> tuple[Shard, list[str]]:
    """``cmda coordinator --shard k/N``: this shard and every agent id of the run (the ids only: the agents of
    the other shards are not resolved). ValueError (a bad spec) and ScenarioError go to the caller."""
    from cmda.scenario.load import scenario_agent_ids

    fleet = scenario_agent_ids(scenario)
    return shard_of(fleet, spec), fleet


def shard_argv(coord: list[str], shard: Shard, logs: Path) -> list[str]:
    """The launcher's command line of ``shard``, from the one coordinator's ``coord`` (which listens on
    the endpoint): ``--shard k/N``, its own ready file; shard 1 lingers, shards 2..N connect to its endpoint."""
    argv = list(coord)
    i = argv.index("--listen")
    if not shard.router:
        argv[i] = "--connect"
    else:  # the others' router: it stays up (routing) until the launcher stops it, once every other node is done
        argv.append("--linger")
    j = argv.index("--ready-file")
    argv[j + 1] = str(logs / shard.ready)
    return [*argv, "--shard", shard.spec]
