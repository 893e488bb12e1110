"""Fleet statistics: distributions over agents of per-agent metrics, tick by tick (pure NumPy, no rerun, no messages).

:class:`FleetAggregator` keeps, per metric, the latest value of every agent (an index per agent id,
arrays that grow as agents appear). :meth:`FleetAggregator.observe` takes one agent's value or a
whole vector of them at once (a per-agent telemetry message, or one message per tick for all agents:
the aggregator does not care which); :meth:`FleetAggregator.tick` closes a step and returns a
:class:`FleetTick`: per metric the number of agents with a finite value, p50, p90 and max over them,
and, every ``hist_every`` ticks, a histogram and the worst agents. A value that is NaN (an agent with
no reference this step, a round trip without a command) is left out of that step's statistics.

Which metric is "worse" is always "larger" (tracking error, ‖K+W‖_F, deadline misses, link loss,
round trip, solve time). :mod:`cmda.dashboard.fleetmap` feeds it from telemetry messages.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

QUANTILES = (50.0, 90.0)   # plus the max: the three series of every fleet metric


@dataclass(frozen=True)
class Histogram:
    """``counts[i]`` agents have a value in ``[edges[i], edges[i+1])`` (the last bin is closed)."""

    edges: np.ndarray    # (bins + 1,)
    counts: np.ndarray   # (bins,) int64


@dataclass(frozen=True)
class FleetTick:
    """The fleet at ``step``: per metric ``stats[metric] = (n, p50, p90, max)`` (NaN when n == 0).

    ``hist`` and ``worst`` are given every ``hist_every`` ticks (else empty): ``worst[metric]`` is
    ``[(agent, value), ...]``, the largest values first.
    """

    step: int
    agents: int                                   # agents known at this tick
    stats: dict[str, tuple[int, float, float, float]]
    sums: dict[str, float]                        # per metric, the sum over agents (0 when n == 0)
    hist: dict[str, Histogram]
    worst: dict[str, list[tuple[str, float]]]


class FleetAggregator:
    """The latest value per agent of each of ``metrics``; :meth:`tick` turns them into a :class:`FleetTick`."""

    def __init__(self, metrics: Sequence[str], *, bins: int = 20, worst_k: int = 8, hist_every: int = 10):
        self.metrics = tuple(metrics)
        self.bins, self.worst_k, self.hist_every = int(bins), int(worst_k), max(1, int(hist_every))
        self._index: dict[str, int] = {}
        self._ids: list[str] = []
        self._values = np.full((len(self.metrics), 16), np.nan)
        self._row = {m: i for i, m in enumerate(self.metrics)}
        self.ticks = 0

    @property
    def agents(self) -> list[str]:
        return list(self._ids)

    def index(self, agents: Iterable[str]) -> np.ndarray:
        """The column of each agent id (new ids get a new column)."""
        out = []
        for a in agents:
            i = self._index.get(a)
            if i is None:
                i = self._index[a] = len(self._ids)
                self._ids.append(a)
                if i >= self._values.shape[1]:
                    grown = np.full((len(self.metrics), 2 * self._values.shape[1]), np.nan)
                    grown[:, :i] = self._values[:, :i]
                    self._values = grown
            out.append(i)
        return np.asarray(out, dtype=np.intp)

    def observe(self, metric: str, agents: str | Sequence[str] | np.ndarray, values: float | np.ndarray) -> None:
        """The latest ``values`` of ``agents`` (one id and a float, or ids and a vector, or column indexes
        from :meth:`index` and a vector)."""
        row = self._row[metric]
        if isinstance(agents, str):
            self.observe_agent(agents, ((metric, values),))  # type: ignore[arg-type]
            return
        idx = agents if isinstance(agents, np.ndarray) and agents.dtype.kind in "iu" else self.index(agents)
        self._values[row, idx] = np.asarray(values, dtype=np.float64)

    def observe_agent(self, agent: str, values: Iterable[tuple[str, float]]) -> None:
        """The latest values of one agent: ``(metric, value)`` pairs (the per-agent message's fast path)."""
        i = self._index.get(agent)
        if i is None:
            i = int(self.index((agent,))[0])  # first: it may grow the arrays
        arr, rows = self._values, self._row
        for metric, v in values:
            arr[rows[metric], i] = v

    def value(self, metric: str, agent: str) -> float:
        i = self._index.get(agent)
        return float("nan") if i is None else float(self._values[self._row[metric], i])

    def tick(self, step: int) -> FleetTick:
        """The statistics of the latest values now, stamped ``step``."""
        n = len(self._ids)
        full = self.ticks % self.hist_every == 0
        self.ticks += 1
        stats: dict[str, tuple[int, float, float, float]] = {}
        sums: dict[str, float] = {}
        hist: dict[str, Histogram] = {}
        worst: dict[str, list[tuple[str, float]]] = {}
        for m, row in self._row.items():
            v = self._values[row, :n]
            ok = np.isfinite(v)
            good = v[ok]
            sums[m] = float(good.sum())
            if good.size:
                p50, p90 = np.percentile(good, QUANTILES)
                stats[m] = (int(good.size), float(p50), float(p90), float(good.max()))
            else:
                stats[m] = (0, float("nan"), float("nan"), float("nan"))
            if full and good.size:
                hist[m] = histogram(good, self.bins)
                k = min(self.worst_k, good.size)
                cols = np.flatnonzero(ok)
                top = cols[np.argpartition(-good, k - 1)[:k]] if k < good.size else cols
                top = top[np.lexsort((top, -v[top]))]  # largest first, ties by agent order (deterministic)
                worst[m] = [(self._ids[i], float(v[i])) for i in top]
        return FleetTick(int(step), n, stats, sums, hist, worst)


def histogram(values: np.ndarray, bins: int) -> Histogram:
    """``bins`` equal bins from 0 (or the minimum, if negative) to the maximum (one bin of width 1 if all equal)."""
    lo = min(0.0, float(values.min()))
    hi = float(values.max())
    if not hi > lo:
        hi = lo + 1.0
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    return Histogram(edges, counts.astype(np.int64))
