"""One state file per host (issue #22): every hosted agent's restart state in one atomic write.

An agent alone rewrites its own state file (``agent-<id>.npz``: :mod:`agent.records`) after every step.
A host of ``n`` agents doing the same spends ``n`` ``np.savez`` and ``n`` atomic replaces per step: about
340 us of CPU per agent-step, more than half of a host's time (benchmarks/swarm.py). A host instead keeps
one file, ``host-<name>.npz``, holding the snapshot of every one of its agents (the same keys as an
agent's: step, x, K, last_u_m, join_step, join_x), written at most once per :data:`PERSIST_PERIODS`
sample times of wall clock (and when an agent finishes), after the steps it holds have been streamed to
each agent's record.

Layout (``np.savez``, no pickles): ``ids`` (n,) str, ``step`` and ``join_step`` (n,) int64, and for each of
``x``, ``K``, ``last_u_m``, ``join_x`` the agents' arrays flattened and concatenated in ``<key>`` with
their lengths in ``<key>_len`` (agents of one host may differ in shape). Each agent checks the shapes
when it restores (:meth:`agent.engine.AgentEngine.restore`).

What a restart costs: a host killed between two writes resumes each agent at the step of the last write,
at most :data:`PERSIST_PERIODS` sample times behind where it was; the record's later rows are replaced by
the new incarnation's (:mod:`cmda.harness.pieces`: the later piece wins), exactly as for an agent that dies
between its step and its state file.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

PERSIST_PERIODS = 1.0  # a host's state file is rewritten at most once per this many sample times (wall clock)
_FLAT = ("x", "K", "last_u_m", "join_x")
_INTS = ("step", "join_step")
FORMAT = 1


def pack(snapshots: Iterable[tuple[str, Mapping[str, Any]]]) -> dict[str, np.ndarray]:
    """The arrays of one host file from ``(agent id, AgentEngine.snapshot())`` pairs."""
    items = list(snapshots)
    out: dict[str, np.ndarray] = {"format": np.array(FORMAT), "ids": np.array([a for a, _ in items], dtype=str)}
    for k in _INTS:
        out[k] = np.array([int(s[k]) for _, s in items], dtype=np.int64)
    for k in _FLAT:
        parts = [np.asarray(s[k], float).ravel() for _, s in items]
        out[k] = np.concatenate(parts) if parts else np.zeros(0)
        out[k + "_len"] = np.array([p.size for p in parts], dtype=np.int64)
    return out


def encode(snapshots: Iterable[tuple[str, Mapping[str, Any]]]) -> bytes:
    b = io.BytesIO()
    np.savez(b, **pack(snapshots))
    return b.getvalue()


def write(path: Path, snapshots: Iterable[tuple[str, Mapping[str, Any]]]) -> None:
    from cmda.records import atomic_write_bytes

    atomic_write_bytes(path, encode(snapshots))


def read(path: Path) -> dict[str, dict[str, Any]]:
    """Agent id -> its snapshot (flat arrays: each agent reshapes and checks its own); ValueError if the file
    is not a host state file of this format."""
    try:
        z = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, ValueError) as exc:
        raise ValueError(f"{path}: not a host state file ({type(exc).__name__}: {exc})") from None
    if not hasattr(z, "files"):  # a single .npy array
        raise ValueError(f"{path}: not a host state file (one array, not an archive)")
    with z:
        try:
            if int(z["format"]) != FORMAT:
                raise ValueError(f"{path}: expected host state format {FORMAT}, got {int(z['format'])}")
            ids = [str(a) for a in z["ids"]]
            n = len(ids)
            ints = {k: z[k] for k in _INTS}
            flat = {k: (z[k], z[k + "_len"]) for k in _FLAT}
        except KeyError as exc:
            raise ValueError(f"{path}: not a host state file (no {exc})") from None
        except (zipfile.BadZipFile, EOFError, ValueError) as exc:
            raise ValueError(f"{path}: not a host state file ({type(exc).__name__}: {exc})") from None
    for k, (data, lens) in flat.items():
        if lens.shape != (n,) or np.any(lens < 0) or int(lens.sum()) != data.size:
            raise ValueError(f"{path}: {k}: expected {n} lengths summing to {data.size}")
    for k, v in ints.items():
        if v.shape != (n,):
            raise ValueError(f"{path}: {k}: expected shape ({n},), got {v.shape}")
    out: dict[str, dict[str, Any]] = {}
    offsets = {k: np.concatenate([[0], np.cumsum(lens)]) for k, (_, lens) in flat.items()}
    for i, aid in enumerate(ids):
        snap: dict[str, Any] = {k: int(v[i]) for k, v in ints.items()}
        for k, (data, _) in flat.items():
            snap[k] = data[offsets[k][i]:offsets[k][i + 1]].copy()
        out[aid] = snap
    return out


def restore(engine: Any, snap: Mapping[str, Any]) -> None:
    """Restore one agent's engine from its entry of :func:`read` (ValueError on a shape mismatch)."""
    x_shape, K_shape = engine.state.x.shape, engine.state.K.shape
    m = np.shape(engine.last_u_m)
    try:
        x, K = snap["x"].reshape(x_shape), snap["K"].reshape(K_shape)
        last_u_m, join_x = snap["last_u_m"].reshape(m), snap["join_x"].reshape(x_shape)
    except ValueError:
        raise ValueError(f"expected x {x_shape}, K {K_shape} and u_m {m}, got {snap['x'].size}, {snap['K'].size} "
                         f"and {snap['last_u_m'].size} numbers") from None
    engine.restore(snap["step"], x, K, last_u_m, snap["join_step"], join_x)
