"""Agent id selections: ``a1-a500``, ``a1-a3,a7`` (``cmda agent --id``), checked against a scenario's ids.

Pure string work (no schema): an item is an id of the scenario, or a range ``<prefix><n>-<prefix><k>``
(the same prefix, ``n <= k``) of ids that all exist. Every problem is one line (:class:`SelectionError`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence

MAX_RANGE = 100_000  # ids one range may name (checked before any id is made)
_RANGE = re.compile(r"(.*?)(\d+)-(.*?)(\d+)")
_NUMBERED = re.compile(r"(.*?)(\d+)")


class SelectionError(ValueError):
    """A selection that names no agent, an unknown agent, or one twice."""


def _runs(ids: Sequence[str]) -> list[str]:
    """Runs of one prefix with consecutive numbers written as ranges (``a1-a1000``), other ids as they are."""
    parts: list[str] = []
    run: list[tuple[str, int, str]] = []  # (prefix, number, id) of the current run

    def flush() -> None:
        if run:
            parts.append(run[0][2] if len(run) == 1 else f"{run[0][2]}-{run[-1][2]}")
            run.clear()

    for i in ids:
        m = _NUMBERED.fullmatch(i)
        canon = m is not None and str(int(m.group(2))) == m.group(2)  # a1, not a01
        if canon and run and m.group(1) == run[-1][0] and int(m.group(2)) == run[-1][1] + 1:
            run.append((m.group(1), int(m.group(2)), i))
            continue
        flush()
        if canon:
            run.append((m.group(1), int(m.group(2)), i))
        else:
            parts.append(i)
    flush()
    return parts


def describe(ids: Sequence[str], limit: int = 6) -> str:
    """The ids in short, for messages (``a1-a1000, b``)."""
    parts = _runs(ids)
    more = f", ... ({len(parts) - limit} more)" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more


def select(spec: str, ids: Sequence[str]) -> list[str]:
    """The ids ``spec`` names, in its order; raises :class:`SelectionError` (one line)."""
    known = set(ids)
    items = [s.strip() for s in str(spec).split(",")]
    if not spec or any(not s for s in items):
        raise SelectionError(f"expected ids or ranges separated by commas (e.g. a1-a3,a7), got {spec!r}")
    out: list[str] = []
    for item in items:
        if item in known:
            out.append(item)
            continue
        m = _RANGE.fullmatch(item)
        if m is None:
            raise SelectionError(f"expected an agent of the scenario ({describe(ids)}), got {item!r}")
        p1, n1, p2, n2 = m.group(1), int(m.group(2)), m.group(3), int(m.group(4))
        if p1 != p2 or n1 > n2:
            raise SelectionError(f"expected a range <prefix><n>-<prefix><k> with one prefix and n <= k "
                                 f"(e.g. a1-a500), got {item!r}")
        if n2 - n1 >= MAX_RANGE:
            raise SelectionError(f"expected a range of at most {MAX_RANGE} ids, got {item!r}")
        for k in range(n1, n2 + 1):
            aid = f"{p1}{k}"
            if aid not in known:
                raise SelectionError(f"{item!r} names {aid!r}, which is not an agent of the scenario "
                                     f"({describe(ids)})")
            out.append(aid)
    seen: set[str] = set()
    for aid in out:
        if aid in seen:
            raise SelectionError(f"expected each agent once, got {aid!r} twice in {spec!r}")
        seen.add(aid)
    return out


def expand(spec: str) -> list[str]:
    """The ids a selection names, without a scenario to check them against (a host certificate's list)."""
    out: list[str] = []
    for item in (s.strip() for s in str(spec).split(",")):
        m = _RANGE.fullmatch(item)
        if m and m.group(1) == m.group(3) and int(m.group(2)) <= int(m.group(4)) \
                and int(m.group(4)) - int(m.group(2)) < MAX_RANGE:
            out.extend(f"{m.group(1)}{k}" for k in range(int(m.group(2)), int(m.group(4)) + 1))
        elif item:
            out.append(item)
    return out


def compact(ids: Sequence[str]) -> str:
    """A selection that :func:`select` reads back as exactly ``ids`` (ranges where the ids allow, else a list)."""
    spec = ",".join(_runs(ids))
    try:
        if select(spec, ids) == list(ids):
            return spec
    except SelectionError:
        pass
    return ",".join(ids)
