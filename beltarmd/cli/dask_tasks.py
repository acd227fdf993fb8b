"""Offline jobs as Dask tasks: the ``--workers N`` / ``--scheduler ADDR`` options and the one place that runs
a list of ``dask.delayed`` tasks for the commands that build many independent items (``beltarm sweep``,
``beltarm belt-gains``).

- ``--workers N`` (default: the machine's cores, never more than there are tasks): a
  ``dask.distributed.LocalCluster`` of N single-threaded worker processes on 127.0.0.1 (no dashboard),
  started for the run and shut down after it. One worker is the synchronous scheduler in this process
  instead: the same tasks, the same results (every task is deterministic), without a cluster's start-up
  (about 1 s) or each result's pickling, so ``--workers 1`` is the serial run the others are judged against.
- ``--scheduler tcp://HOST:PORT``: a Client of the ``dask scheduler`` there (``dask worker ADDR`` processes
  do the work); the tasks' module paths and the config file must exist on the workers' machines too. An
  address that does not answer within dask's connect timeout (``distributed.comm.timeouts.connect``, 30 s;
  e.g. ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s``) is a user error naming it.

A progress bar goes to stderr (``progress=False``: none). Results come back in the tasks' order.
:func:`compute` runs a graph of ``dask.delayed`` tasks; :func:`map_calls` independent calls of one function,
which in this process need no dask at all.
"""
from __future__ import annotations

import contextlib
import os
import sys

from ..errors import BeltarmError

NO_WORKERS_WAIT_S = 30.0        # a scheduler with no worker: how long to wait for one before giving up


def add_options(p) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local Dask worker processes (default: the machine's cores; 1: in this process)")
    where.add_argument("--scheduler", metavar="ADDR",
                       help="a dask.distributed scheduler, tcp://HOST:PORT (`dask scheduler`, `dask worker ADDR`)")


def local_workers(workers: int | None, n_tasks: int) -> int:
    """The local worker processes ``--workers`` asks for (None: the cores), at most one per task."""
    if workers is not None and workers < 1:
        raise BeltarmError("--workers must be at least 1")
    return max(1, min(workers or os.cpu_count() or 1, n_tasks))


def runs_here(workers: int | None, scheduler: str | None, n_tasks: int) -> bool:
    """Whether the tasks run in this process (the synchronous scheduler: one local worker)."""
    return scheduler is None and local_workers(workers, n_tasks) == 1


def map_calls(fn, calls: list[tuple], workers: int | None = None, scheduler: str | None = None,
              progress: bool = True) -> list:
    """``[fn(*args) for args in calls]``, each call a task (in this process: plain calls, no progress bar)."""
    if runs_here(workers, scheduler, len(calls)):
        return [fn(*args) for args in calls]
    from dask import delayed
    return compute([delayed(fn, pure=True)(*args) for args in calls], workers, scheduler, progress)[0]


def compute(tasks: list, workers: int | None = None, scheduler: str | None = None,
            progress: bool = True) -> tuple[list, int]:
    """(the tasks' results in order, the number of workers that ran them)."""
    if runs_here(workers, scheduler, len(tasks)):
        import dask
        bar = contextlib.nullcontext()
        if progress:
            from dask.diagnostics import ProgressBar
            bar = ProgressBar(dt=1.0, out=sys.stderr)
        with bar:
            return list(dask.compute(*tasks, scheduler="synchronous")), 1
    try:
        from distributed import Client
    except ImportError:
        raise BeltarmError("dask.distributed is not installed (pip install distributed, or the package's "
                           "[sweep] extra); --workers 1 runs without it") from None
    if scheduler is not None:
        try:
            client = Client(scheduler)
        except (OSError, ValueError, TypeError) as exc:
            raise BeltarmError(f"--scheduler {scheduler}: no dask scheduler there ({exc})") from None
        with client:
            return _run(client, tasks, progress, scheduler)
    with local_cluster(local_workers(workers, len(tasks))) as cluster, Client(cluster) as client:
        return _run(client, tasks, progress, cluster.scheduler_address)


def local_cluster(n: int):
    """A LocalCluster of ``n`` single-threaded worker processes, everything on 127.0.0.1: no dashboard, and
    the scheduler's HTTP endpoints (health, metrics) on a free port rather than 8787."""
    from distributed import LocalCluster
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})


def _run(client, tasks: list, progress: bool, address: str) -> tuple[list, int]:
    if not client.scheduler_info().get("workers"):
        try:
            client.wait_for_workers(1, timeout=NO_WORKERS_WAIT_S)
        except (TimeoutError, OSError):
            raise BeltarmError(f"the dask scheduler at {address} has no workers (start some: dask worker "
                               f"{address})") from None
    futures = client.compute(tasks)
    if progress:
        from distributed import progress as progress_bar
        with contextlib.redirect_stdout(sys.stderr):      # its text bar writes to sys.stdout
            progress_bar(futures, interval="1s")     # (its default 100 ms polls the scheduler beside the work)
    return client.gather(futures), len(client.scheduler_info().get("workers", {}))
