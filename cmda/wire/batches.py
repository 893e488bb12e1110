"""Per-host batched messages (issue #22, docs/protocol.md §"Host batches"): their size bounds and the
structural checks a receiver makes before it splits a batch into per-agent messages.

A batch is checked as a whole here (every column has one entry per agent, ids well formed and distinct,
integer columns integral, 0/1 columns 0 or 1, every number finite); each row it gives is then checked
exactly as the same message sent alone (:func:`cmda.wire.validate.check_observation`,
:func:`cmda.wire.validate.check_command`, the incarnation gate): a batch carries no agent past a check it
would meet alone. Which agents a host may speak for is the receiver's business (the coordinator: the
host certificates of the run; :mod:`coordinator.hostwire`).
"""

from __future__ import annotations

import numpy as np

from cmda.wire import keys
from cmda.wire.messages import CommandBatch, ObservationBatch
from cmda.wire.validate import _HEADER_BYTES, BadValue, NonFinite, Shapes, WrongShape, _array_bytes

MAX_BATCH = 1024  # agents in one batch (a host of more sends several)


def observation_batch_bytes(k: int, shapes: Shapes) -> int:
    """The largest encoded :class:`ObservationBatch` of ``k`` agents of these shapes."""
    d, m = shapes.d, shapes.m
    return (_HEADER_BYTES + 2 + 65 * k + 3 * _array_bytes(k) + _array_bytes(k, d) + 2 * _array_bytes(k, m)
            + 4 * _array_bytes(k))


def command_batch_bytes(k: int, shapes: Shapes) -> int:
    """The largest encoded :class:`CommandBatch` of ``k`` agents of these shapes."""
    d, m, N = shapes.d, shapes.m, shapes.horizon
    return (_HEADER_BYTES + (2 + 16) + 2 + 65 * k + 2 * _array_bytes(k) + _array_bytes(k, N, m)
            + _array_bytes(k, N + 1, d) + _array_bytes(k, d) + _array_bytes(k, m) + 3 * _array_bytes(k))


def _ids(text: str) -> list[str]:
    ids = text.split(",") if text else []
    if not ids or len(ids) > MAX_BATCH:
        raise BadValue(f"agents: expected 1..{MAX_BATCH} ids, got {len(ids)}")
    bad = next((a for a in ids if not keys.is_id(a)), None)
    if bad is not None:
        raise BadValue(f"agents: expected ids of 1-64 characters of [A-Za-z0-9_-], got {bad[:80]!r}")
    if len(set(ids)) != len(ids):
        raise BadValue("agents: expected distinct ids")
    return ids


def _columns(k: int, *cols: tuple[str, np.ndarray, int]) -> None:
    for name, a, ndim in cols:
        if a.ndim != ndim or a.shape[0] != k:
            raise WrongShape(f"{name}: expected {ndim} dimensions with {k} rows, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise NonFinite(f"{name}: expected finite numbers")


def _integral(*cols: tuple[str, np.ndarray]) -> None:
    for name, a in cols:
        if np.any(a != np.round(a)) or np.any(np.abs(a) > 2.0 ** 53):
            raise BadValue(f"{name}: expected integers")


def _flags(*cols: tuple[str, np.ndarray]) -> None:
    for name, a in cols:
        if np.any((a != 0) & (a != 1)):
            raise BadValue(f"{name}: expected 0 or 1")


def check_observation_batch(b: ObservationBatch) -> list[str]:
    """The agent ids of a structurally sound observation batch (raises a :class:`cmda.wire.validate.Rejected`)."""
    ids = _ids(b.agents)
    k = len(ids)
    _columns(k, ("seqs", b.seqs, 1), ("steps", b.steps, 1), ("send_times", b.send_times, 1), ("x", b.x, 2),
             ("u_a", b.u_a, 2), ("applied_plan_id", b.applied_plan_id, 1), ("applied_index", b.applied_index, 1),
             ("applied_u_m", b.applied_u_m, 2), ("applied_source", b.applied_source, 1), ("final", b.final, 1))
    _integral(("seqs", b.seqs), ("steps", b.steps), ("applied_plan_id", b.applied_plan_id),
              ("applied_index", b.applied_index), ("applied_source", b.applied_source))
    _flags(("final", b.final))
    if np.any(b.seqs < 1) or np.any(b.steps < 0):
        raise BadValue("seqs and steps: expected seq >= 1 and step >= 0")
    return ids


def check_command_batch(b: CommandBatch) -> list[str]:
    """The agent ids of a structurally sound command batch (raises a :class:`cmda.wire.validate.Rejected`)."""
    ids = _ids(b.agents)
    k = len(ids)
    _columns(k, ("plan_ids", b.plan_ids, 1), ("start_steps", b.start_steps, 1), ("u_plan", b.u_plan, 3),
             ("x_plan", b.x_plan, 3), ("x_ref", b.x_ref, 2), ("u_ref", b.u_ref, 2), ("ok", b.ok, 1),
             ("solve_ms", b.solve_ms, 1), ("predicted", b.predicted, 1))
    _integral(("plan_ids", b.plan_ids), ("start_steps", b.start_steps))
    _flags(("ok", b.ok), ("predicted", b.predicted))
    return ids
