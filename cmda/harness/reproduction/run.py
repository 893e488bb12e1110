"""Run a reproduction: the cases, the design facts and the study, in one pool of worker processes.

:func:`reproduce` returns the reproduction.json-shaped dict (``cases`` with their figure series,
``designs``, ``study``, ``study_rows``); :func:`claims_of` adds the claims. Work items are small
picklable tuples; the study's runs are :class:`cmda.harness.sweep.Task` objects, run by
:func:`cmda.harness.sweep_run.run_task` (which never raises: errors travel back as text; each worker
process designs each agent once).
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable

from cmda.harness import sweep, sweep_run
from cmda.harness.reproduction import cases as C
from cmda.harness.reproduction import design as D
from cmda.harness.reproduction import study as S
from cmda.harness.reproduction.coupling import COUPLED


class ReproductionFailed(RuntimeError):
    """A case, a design computation or a study run failed: no result is written."""


def _work(item: tuple) -> tuple[tuple, Any, str | None]:
    kind = item[0]
    try:
        if kind == "case":
            return item, C.run_case(C.case(item[1])), None
        if kind == "design":
            return item, D.run_design(item[1], bounds=item[2]), None
        if kind == "coupling":
            from cmda.harness.reproduction.coupling import run_coupling

            return item, run_coupling(item[1]), None
        if kind == "sweep":
            key, res, err = sweep_run.run_task(item[1])
            return ("sweep", key), res, err
        raise ValueError(f"unknown work item {kind!r}")
    except Exception as exc:  # noqa: BLE001 - reported by the parent
        return item if kind != "sweep" else ("sweep", item[1].key), None, f"{type(exc).__name__}: {exc}"


def _describe(item: tuple) -> str:
    if item[0] == "sweep":
        return "a study run"
    return f"{item[0]} {item[1]}"


def reproduce(names: list[str], *, grid: S.Grid | None, bounds: bool, jobs: int,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the named cases, every design and (``grid`` not None) the study; ``bounds``: the model-bound rows
    of ``cmda check`` for the CSTR files (a minute of CPU each)."""
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    cstr_first = sorted(names, key=lambda n: not n.startswith("cstr"))  # the long ones first
    items: list[tuple] = [("design", n, True) for n in D.DESIGNS if bounds and n.startswith("cstr")]
    items += [("case", n) for n in cstr_first]
    items += [("design", n, False) for n in D.DESIGNS if not (bounds and n.startswith("cstr"))]
    items += [("coupling", n) for n in COUPLED]  # issue #27
    main = exact = None
    if grid is not None:
        main, exact = S.grids(grid)
        tasks = {t.key: t for t in list(main.tasks.values()) + list(exact.tasks.values())}
        items += [("sweep", t) for t in tasks.values()]
    log(f"cmda reproduce: {len(names)} cases, {len(D.DESIGNS)} designs, {len(COUPLED)} coupled fleet(s)"
        + (f", {len(items) - len(names) - len(D.DESIGNS) - len(COUPLED)} study runs" if grid is not None else "")
        + f" on {jobs} worker(s)")
    results: dict[tuple, Any] = {}
    done = 0

    def take(out: tuple[tuple, Any, str | None]) -> None:
        nonlocal done
        item, res, err = out
        if err is not None:
            raise ReproductionFailed(f"{_describe(item)} failed: {err}")
        results[item if item[0] != "design" else ("design", item[1])] = res
        done += 1
        if item[0] != "sweep" or done % 100 == 0:
            log(f"cmda reproduce: {done}/{len(items)} done ({_describe(item)}), {time.perf_counter() - t0:.0f} s")

    if jobs <= 1:
        for it in items:
            take(_work(it))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(processes=jobs) as pool:
            for out in pool.imap_unordered(_work, items, chunksize=1):
                take(out)
    doc: dict[str, Any] = {"cases": {n: results[("case", n)] for n in names},
                           "designs": {n: results[("design", n)] for n in D.DESIGNS},
                           "couplings": {n: results[("coupling", n)] for n in COUPLED}}
    if grid is not None and main is not None and exact is not None:
        res = {k[1]: v for k, v in results.items() if k[0] == "sweep"}
        from cmda.scenario.load import parse_experiment

        ids = [a.id for a in parse_experiment(S.scenario_data(), "wingrock_lossy.yaml").agents]
        main_rows = sweep.make_rows(main, res, ids)
        exact_rows = sweep.make_rows(exact, res, ids)
        doc["study"] = S.summarize(grid, main_rows, exact_rows, wall_s=time.perf_counter() - t0)
        doc["study_rows"] = main_rows + [dict(r, sweep="exact") for r in exact_rows]
    doc["seconds"] = round(time.perf_counter() - t0, 1)
    return doc
