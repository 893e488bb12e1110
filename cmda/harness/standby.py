"""Hot-standby coordinators (issue #26): the processes of ``cmda run --standby N`` and what they report.

``cmda run ... --standby N`` starts, in this order: the run's router (``cmda coordinator --router-only``,
identity ``router``: it only routes, with the run's ACL, so that no coordinator's death or stall takes the
links down), the active coordinator (identity ``coordinator``, term 1) and ``N`` standbys (``coordinator-<k>``),
each a client of the router (``coordinator/standby.py``). Agents, the dashboard and the launcher connect to the
router's endpoint. A coordinator killed by a signal is restarted (by ``runtime.restart``) as a standby with a
record directory of its own: it joins again warm, it does not resume (the lease has moved on).

Records: the first active coordinator records to ``nodes/`` (what the report merges as "the coordinator"),
standby ``k`` to ``nodes/standby-<k>/`` (its solves, published or not). The agents' records say which
coordinator served each step (:func:`served_by`); :func:`standby_metrics` is the ``standby`` entry of
``metrics.json``: every take-over (when, why, its first command), the failover time of each (from the
decision to the first command, and from the last command of the previous coordinator an agent applied),
the steps each agent ran on its fallback law and on its buffered plan, and which coordinator served what.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cmda.records import read_piece


def parse_outage(text: str) -> tuple[str, float, float]:
    """``WHAT@START-END`` (``a2@3-8``, ``lease@3-8``): seconds since the coordinator's first observation."""
    try:
        what, window = text.split("@", 1)
        a, b = (float(v) for v in window.split("-", 1))
    except ValueError:
        raise ValueError(f"--outage: expected WHAT@START-END (an agent id or 'lease', seconds), got {text!r}") from None
    if not what or not 0 <= a < b:
        raise ValueError(f"--outage: expected WHAT@START-END with 0 <= START < END, got {text!r}")
    return what, a, b


def record_dir(nodes: Path, k: int) -> Path:
    """Where standby ``k`` records (the first active coordinator, k = 0, records to ``nodes/`` itself)."""
    return nodes if k == 0 else nodes / f"standby-{k}"


def lease_reports(nodes: Path) -> list[dict[str, Any]]:
    """Every coordinator's lease report (from its record's counters: ``coordinator.meta.json`` pieces)."""
    out = []
    for meta in sorted(nodes.glob("**/coordinator*.json")):
        try:
            c = json.loads(meta.read_text())
        except (OSError, ValueError):
            continue
        lease = c.get("lease") if isinstance(c, dict) else None
        if isinstance(lease, dict):
            out.append(lease | {"record": str(meta.parent.relative_to(nodes)) or "."})
    return out


def _sources(nodes: Path, aid: str) -> np.ndarray:
    """The agent's applied source per step (0 fresh, 1 plan, 2 fallback), from its record pieces."""
    steps, src = [], []
    for p in sorted(nodes.glob(f"agent-{aid}.*.rec")):
        try:
            rows = read_piece(p)[0]
        except (OSError, ValueError):
            continue
        if rows.get("step") is not None and rows.get("source") is not None:
            steps.append(np.asarray(rows["step"]))
            src.append(np.asarray(rows["source"]))
    if not steps:
        return np.zeros(0)
    st, so = np.concatenate(steps), np.concatenate(src)
    out = np.full(int(st.max()) + 1, -1.0)
    out[st.astype(int)] = so
    return out


def standby_metrics(nodes: Path, agents: dict[str, tuple], dt: float) -> dict[str, Any]:
    """The ``standby`` entry of metrics.json (see the module docstring); ``agents``: the report's records."""
    reports = lease_reports(nodes)
    takeovers = sorted((t | {"by": r["name"]} for r in reports for t in r.get("takeovers", [])),
                       key=lambda t: t["at"])
    for t in takeovers:
        if t.get("first_command_at") is not None:
            t["failover_ms"] = round((t["first_command_at"] - t["at"]) * 1e3, 3)
    per_agent = {}
    for aid, (_, meta) in agents.items():
        src = _sources(nodes, aid)
        inc = meta.get("incarnation", {}) if isinstance(meta, dict) else {}
        per_agent[aid] = {"served_by": inc.get("served_by", []), "term": inc.get("term"),
                          "fallback_steps": int(np.sum(src == 2)), "plan_steps": int(np.sum(src == 1)),
                          "refused": {k: v for k, v in meta.get("rejected", {}).items()
                                      if k in ("fenced-term", "foreign-incarnation", "retired-incarnation")}}
    return {"coordinators": [{k: r.get(k) for k in ("name", "record", "active", "term", "incarnation",
                                                    "commands_sent_while_active")}
                             for r in reports],
            "takeovers": takeovers, "standdowns": [s | {"by": r["name"]} for r in reports
                                                   for s in r.get("standdowns", [])],
            "failover_ms": max((t["failover_ms"] for t in takeovers if "failover_ms" in t), default=None),
            "dt_ms": dt * 1e3,
            "fallback_steps": sum(a["fallback_steps"] for a in per_agent.values()),
            "agents": per_agent}


def _with(argv: list[str], flag: str, value: str) -> list[str]:
    """``argv`` with ``flag``'s value replaced."""
    out = list(argv)
    out[out.index(flag) + 1] = value
    return out


def standby_children(launch: Any, coord: list[str], endpoint: str, nodes: Path,
                     logs: Path) -> tuple[list[str], list[str]]:
    """Add the router and the standbys to ``launch.children``; return the active coordinator's argv and its
    restart argv (a standby with a record directory of its own). ``coord``: the argv of a coordinator that is
    the router (``--listen endpoint``)."""
    from cmda.harness.children import Child
    from cmda.transport.failover import ROUTER, standby_identity

    i = coord.index("--listen")
    client = [*coord[:i], "--connect", endpoint, *coord[i + 2:]]
    base = [a for a in client if a != "--resume"]
    router = [*coord[:coord.index("coordinator") + 2], "--run-id", launch.run_id, "--tls", str(launch.certs_dir),
              "--router-only", "--listen", endpoint, "--standbys", str(launch.standby),
              "--ready-file", str(logs / "router.ready")]
    if launch.zenoh_config:
        router += ["--zenoh-config", launch.zenoh_config]
    launch.children.append(Child(ROUTER, router, logs / "router.log", critical=False, key=launch.keys.get(ROUTER)))
    for k in range(1, launch.standby + 1):
        d = record_dir(nodes, k)
        d.mkdir(parents=True, exist_ok=True)
        argv = _with(_with(base, "--record-dir", str(d)), "--ready-file", str(logs / f"standby-{k}.ready"))
        argv += ["--standby", "--identity", standby_identity(k)]
        launch.children.append(Child(f"standby-{k}", argv, logs / f"standby-{k}.log", restart_argv=argv,
                                     key=launch.keys.get(standby_identity(k))))
    active = [*base, "--leased", "--identity", standby_identity(0)]
    again = nodes / "standby-0"
    again.mkdir(parents=True, exist_ok=True)
    restart = [*_with(base, "--record-dir", str(again)), "--standby", "--identity", standby_identity(0)]
    return active, restart


def start_group(launch: Any, which: str, wait: Any, stop_requested: list[int], timeout: float,
                failed: type[Exception]) -> None:
    """Start the router (``which="router"``) or the standbys (``"standbys"``) and wait for their ready files
    (``failed``: the exception to raise when one is not ready in time)."""
    kids = [c for c in launch.children if (c.name == "router") == (which == "router")
            and (c.name == "router" or c.name.startswith("standby-"))]
    for c in kids:
        c.start()
    for c in kids:
        ready = launch.work / "logs" / f"{c.name}.ready"
        if not wait(ready.exists, timeout, f"the {c.name}'s ready file", c, stop_requested):
            raise failed(f"the {c.name} did not start within {timeout:g} s:\n{c.tail()}")
