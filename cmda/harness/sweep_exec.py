"""Where the runs of ``cmda sweep`` run: local worker processes (the default) or a Dask cluster.

* ``local``: ``jobs`` ``spawn`` worker processes (:mod:`multiprocessing`), or this process with one job;
* ``dask``: the tasks go to a Dask cluster (``dask.distributed``, the optional extra ``cmda[dask]``):
  the one at ``scheduler`` (``tcp://host:8786``; its workers need cmda installed, the same version),
  or, without one, a :class:`distributed.LocalCluster` of ``jobs`` worker processes (one thread each,
  listening on loopback only, no web dashboard) started here and closed at the end. Connecting is
  bounded (:data:`CONNECT_TIMEOUT_S`); a scheduler that cannot be reached is one line
  (:class:`ExecutorError`), not a traceback or a hang.

Why Dask rather than more code of our own: a sweep on several machines needs task distribution,
worker liveness, retries of lost workers, back-pressure and a scheduler people already run (on a
laptop, SSH hosts, Kubernetes, a batch system: ``dask-jobqueue``); Dask gives all of it for a map of
independent picklable tasks, which is what the grid is. Each task is a YAML dict and the result a
small dict of numbers, so nothing about a run depends on where it ran: the table is the same
(tested). Both executors run :func:`cmda.harness.sweep_run.run_task`; each worker process computes
the agents' designs once (:data:`cmda.harness.sweep_run.DESIGNS`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import sys
import warnings
from typing import Any, Callable, Iterator

from cmda.harness.sweep import SweepFailed, Task, describe
from cmda.harness.sweep_run import run_task

EXECUTORS = ("local", "dask")
CONNECT_TIMEOUT_S = 10.0  # connecting to a Dask scheduler (a LocalCluster's start is not bounded by it)
# one BLAS thread per worker process: the workers are the parallelism (a 2 x 2 DARE took 23 ms with OpenBLAS's
# threads on this loaded 2-core machine, 1.5 ms with one; a run 17 % less CPU); what Dask's nanny sets too.
# Unless set: the launcher starts the nodes of `cmda run` the same way
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class ExecutorError(RuntimeError):
    """The executor cannot run the sweep (Dask missing, a scheduler that cannot be reached): one line."""


def run_tasks(tasks: list[Task], jobs: int, *, executor: str = "local", scheduler: str | None = None,
              quiet: bool = True, reuse_designs: bool = True, telemetry: bool = False, one_blas_thread: bool = True,
              connect_timeout: float | None = None) -> dict[str, dict[str, Any]]:
    """Run every task; ``{task.key: result}``. ``jobs``: local worker processes (``1``: in this process),
    or the workers of the LocalCluster started for ``executor="dask"`` without a ``scheduler``.
    ``reuse_designs``/``telemetry``: :func:`cmda.harness.sweep_run.run_metrics`; ``one_blas_thread``: local
    workers start with :data:`ONE_THREAD` (the defaults are the sweep's; the others reproduce the sweep as
    it was, for the benchmark's baseline).

    Raises :class:`SweepFailed` on the first failed run, :class:`ExecutorError` when the executor cannot run.
    """
    if executor not in EXECUTORS:
        raise ExecutorError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if scheduler is not None and executor != "dask":
        raise ExecutorError(f"--scheduler: expected with --executor dask, got --executor {executor}")
    work = functools.partial(run_task, reuse_designs=reuse_designs, telemetry=telemetry)
    by_key = {t.key: t for t in tasks}
    results: dict[str, dict[str, Any]] = {}
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="sweep", unit="run", file=sys.stderr, dynamic_ncols=True)

    def take(item: tuple[str, dict[str, Any] | None, str | None]) -> None:
        key, res, err = item
        if err is not None:
            t = by_key[key]
            raise SweepFailed(f"run failed ({describe(t.data, t.adapt)}): {err}")
        results[key] = res  # type: ignore[assignment]
        if bar is not None:
            bar.update(1)

    try:
        if executor == "dask":
            timeout = CONNECT_TIMEOUT_S if connect_timeout is None else float(connect_timeout)
            with dask_client(scheduler, jobs, timeout) as client:
                _run_dask(client, work, tasks, take)
        elif jobs <= 1 or len(tasks) <= 1:
            for t in tasks:
                take(work(t))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with _environ(ONE_THREAD if one_blas_thread else {}):  # the workers start here
                pool = ctx.Pool(processes=min(jobs, len(tasks)))
            with pool:
                for item in pool.imap_unordered(work, tasks, chunksize=1):
                    take(item)
    finally:
        if bar is not None:
            bar.close()
    return results


@contextlib.contextmanager
def _environ(values: dict[str, str]) -> Iterator[None]:
    """``values`` in ``os.environ`` while the pool's workers are spawned (they inherit it), then as it was; a
    variable the user set is left as it is (as the launcher does for the nodes)."""
    import os

    old = {k: os.environ.get(k) for k in values if k not in os.environ}
    os.environ.update({k: values[k] for k in old})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_dask(client: Any, work: Callable[[Task], Any], tasks: list[Task], take: Callable[[Any], None]) -> None:
    from distributed import as_completed

    futures = client.map(work, tasks, pure=False)
    try:
        for fut in as_completed(futures, loop=client.loop):
            take(fut.result())
    finally:  # a failed run (or Ctrl-C) leaves nothing running on the cluster
        client.cancel([f for f in futures if not f.done()])


@contextlib.contextmanager
def dask_client(scheduler: str | None, jobs: int, timeout: float) -> Iterator[Any]:
    """A client of the scheduler at ``scheduler`` (connecting within ``timeout`` s), or of a LocalCluster of
    ``jobs`` worker processes (one thread each, no web dashboard); both closed at the end."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ExecutorError("--executor dask: needs dask.distributed (pip install 'cmda[dask]')") from None
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # its connection retries and shutdown notes are not the user's business
    cluster = None
    try:
        if scheduler is None:
            with warnings.catch_warnings():  # its HTTP port (8787, on loopback) taken: it takes another, as we want
                warnings.filterwarnings("ignore", message="Port .* is already in use")
                cluster = LocalCluster(n_workers=max(1, int(jobs)), threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None, silence_logs=logging.CRITICAL)
            address: Any = cluster
        else:
            address = scheduler
            _probe(scheduler, timeout)  # a Client that fails to connect lingers and blocks for seconds at exit
        try:
            client = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise ExecutorError(_cannot(scheduler, timeout, exc)) from None
        try:
            yield client
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
        quiet.setLevel(level)


def _cannot(scheduler: str | None, timeout: float, exc: BaseException) -> str:
    where = f"--scheduler {scheduler}" if scheduler is not None else "--executor dask (LocalCluster)"
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"{where}: cannot connect to a Dask scheduler (waited at most {timeout:g} s): {first}"


def _probe(scheduler: str, timeout: float) -> None:
    """Open and close one connection to ``scheduler`` within ``timeout`` s, on a loop of its own."""
    import asyncio

    from distributed.comm import connect

    async def once() -> None:
        comm = await connect(scheduler, timeout=timeout)
        await comm.close()

    try:
        asyncio.run(asyncio.wait_for(once(), timeout + 1.0))
    except Exception as exc:  # noqa: BLE001 - whatever answered (or did not) is not a scheduler: one line
        raise ExecutorError(_cannot(scheduler, timeout, exc)) from None
