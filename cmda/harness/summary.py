"""What a run says when it ends: the metrics table, the link counters, the verdicts and the exit status.

``cmda run`` prints :func:`report_text` and exits with :func:`exit_status`; the Python API returns the
same table as a DataFrame (``Result.summary()``, ``Comparison.summary()``: one row per agent and
metric, one column per mode and, for a comparison, ``ratio`` = adaptive / baseline). Pure functions
of the ``metrics.json`` data of each mode (no pandas here: the command line does not need it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from cmda.harness.verdict import DEGRADED, FAILED, OK, summary_line, worst

# the per-agent metrics of the table, in order (metrics.json's names)
METRICS = ("final_error", "tail_rms", "tracking_iae", "cost", "weight_error", "max_state_violation",
           "max_input_violation", "saturated_steps", "deadline_misses")
EXIT_OK, EXIT_FAILED, EXIT_DEGRADED = 0, 1, 3


def _ratio(a: Any, b: Any) -> float | None:
    if a is None or b is None:
        return None
    a, b = float(a), float(b)
    if b == 0.0:
        return 1.0 if a == 0.0 else None
    return a / b


def summary_rows(metrics: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (agent, metric): ``{"agent", "metric", <mode>: value, ...}`` plus ``"ratio"``
    (first mode / second mode) when there are two modes. ``metrics``: mode -> metrics.json data."""
    modes = list(metrics)
    first = metrics[modes[0]]["agents"] if modes else {}
    rows = []
    for aid in first:
        for name in METRICS:
            row: dict[str, Any] = {"agent": aid, "metric": name}
            for mode in modes:
                row[mode] = metrics[mode]["agents"].get(aid, {}).get(name)
            if len(modes) == 2:
                row["ratio"] = _ratio(row[modes[0]], row[modes[1]])
            rows.append(row)
    return rows


def _cell(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    return f"{float(v):.4g}"


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as an aligned text table (``n/a``: no value, e.g. a run shorter than the tail window)."""
    if not rows:
        return ""
    cols = list(rows[0])
    cells = [cols] + [[_cell(r[c]) if c not in ("agent", "metric") else str(r[c]) for c in cols] for r in rows]
    width = [max(len(line[i]) for line in cells) for i in range(len(cols))]
    out = []
    for line in cells:
        out.append("  ".join(v.ljust(w) if i < 2 else v.rjust(w) for i, (v, w) in enumerate(zip(line, width)))
                   .rstrip())
    return "\n".join(out)


def link_lines(metrics: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The realised link counters per mode, agent and direction (runs with emulated links)."""
    out = []
    for mode, m in metrics.items():
        for aid, links in m.get("links", {}).items():
            for d, c in links.items():
                if c:
                    out.append(f"{mode:9s} {aid}/{d}: sent={c['sent']} delivered={c['delivered']} "
                               f"dropped={c['dropped']} duplicated={c['duplicated']} in_flight={c['in_flight']} "
                               f"loss={c['realised_loss_rate']:.3f} mean_burst={c['mean_burst']:.2f}")
    return out


def report_text(metrics: Mapping[str, Mapping[str, Any]], folder: Path | None, compare: bool) -> str:
    """What ``cmda run`` prints on stdout: the table, the link counters, the folder, one verdict line per mode."""
    lines = [format_table(summary_rows(metrics)), *link_lines(metrics)]
    if folder is not None:
        lines.append(f"outputs in {folder}")
    for mode, m in metrics.items():
        if m.get("couplings"):  # issue #27: the true closed loop against each coupling constraint
            lines.append(f"couplings ({mode}): " + ", ".join(
                f"{n} {'kept' if c['kept'] else 'BROKEN'} (least slack {c['least_slack']:+.3g} at step {c['step']})"
                for n, c in m["couplings"].items()))
        lines.append(summary_line(m["verdict"], mode if compare else None))
    return "\n".join(lines)


def exit_status(metrics: Mapping[str, Mapping[str, Any]], allow_degraded: bool = False) -> int:
    """0 only when every verdict is ``ok`` (or ``degraded`` with ``allow_degraded``); 3 degraded; 1 failed."""
    status = worst([m["verdict"]["status"] for m in metrics.values()])
    if status == OK or (status == DEGRADED and allow_degraded):
        return EXIT_OK
    return EXIT_FAILED if status == FAILED else EXIT_DEGRADED


def exit_message(metrics: Mapping[str, Mapping[str, Any]], folder: Path | None, compare: bool,
                 allow_degraded: bool = False) -> str | None:
    """The stderr line of a non-zero exit status (None for 0)."""
    code = exit_status(metrics, allow_degraded)
    if code == EXIT_OK:
        return None
    status = worst([m["verdict"]["status"] for m in metrics.values()])
    where = "" if folder is None else f" (see {folder if compare else folder / 'metrics.json'})"
    return f"cmda: the verdict is {status!r}{where}; exit status {code}"
