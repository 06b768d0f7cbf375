"""Run independent tasks in this process, on a local process pool, or on a Dask cluster.

:func:`run_tasks` calls a picklable top-level function on each task and hands every result
to a callback as soon as it is there (in completion order, with the task's index), so the
caller can store and count finished work while the rest runs. Where the tasks run:

- ``workers == 1`` and no scheduler: one after the other in this process (no pool, no
  dependency);
- ``workers > 1``: a :class:`concurrent.futures.ProcessPoolExecutor` of that many processes
  (fork where the platform has it). The workers ignore SIGINT, so Ctrl-C reaches only this
  process, which stops the pool and kills its workers; the callback has already seen every
  finished task. A worker that dies (killed, out of memory) breaks the pool: the tasks
  that had not finished are submitted again to a fresh pool, at most :data:`MAX_RESTARTS`
  times per run;
- ``scheduler``: a Dask ``distributed`` cluster at that address (``tcp://HOST:PORT``), or
  ``'local'``: a ``LocalCluster`` of ``workers`` single-threaded processes started for the
  run on 127.0.0.1 (no dashboard). The scheduler re-runs the tasks of a lost worker itself;
  a task that ends in ``KilledWorker`` anyway is submitted again like a broken pool's.
  Dask is optional (``pip install 'arc-servo[cluster]'``); only this branch imports it.

The result of a task must not depend on where it ran; the callers make sure of that (the
Monte Carlo shards draw their plants from per-plant random streams).
"""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from ..errors import ModelError

__all__ = ['DASK_ENV', 'LOCAL_SCHEDULER', 'MAX_RESTARTS', 'RunStats', 'check_scheduler', 'default_workers',
           'resolve_scheduler', 'run_tasks']

DASK_ENV = 'DASK_SCHEDULER_ADDRESS'
"""Environment variable with the scheduler address when ``--scheduler`` is not given (Dask's convention)."""

LOCAL_SCHEDULER = 'local'
"""``scheduler`` value that starts a Dask ``LocalCluster`` on 127.0.0.1 for the run."""

MAX_RESTARTS = 3
"""Times a run re-submits the unfinished tasks after a worker died, before it gives up."""


@dataclass
class RunStats:
    """How a :func:`run_tasks` call ran.

    Attributes:
        backend: ``'serial'``, ``'processes'`` or ``'dask'``.
        workers: Worker processes (for Dask: as the scheduler reported them at the start).
        address: The Dask scheduler address, else None.
        restarts: Times unfinished tasks were submitted again after a worker died.
        rerun: Tasks submitted again in total.
    """

    backend: str
    workers: int
    address: str | None = None
    restarts: int = 0
    rerun: int = 0


def default_workers() -> int:
    """The CPUs this process may run on (``sched_getaffinity``, else ``os.cpu_count()``), at least 1."""
    if hasattr(os, 'sched_getaffinity'):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def resolve_scheduler(scheduler: str | None) -> str | None:
    """The Dask scheduler to use: ``scheduler``, else :data:`DASK_ENV` from the environment, else None.

    Args:
        scheduler: ``tcp://HOST:PORT``, ``'local'`` or None.

    Returns:
        The address (or ``'local'``), or None for a local process pool.

    Raises:
        ModelError: An address that is not ``local`` and has no ``scheme://``.
    """
    addr = scheduler if scheduler else (os.environ.get(DASK_ENV) or None)
    if addr is None or addr == LOCAL_SCHEDULER:
        return addr
    if '://' not in addr:
        raise ModelError(f'scheduler address {addr!r}: expected tcp://HOST:PORT (or {LOCAL_SCHEDULER!r})')
    return addr


def check_scheduler(scheduler: str | None) -> None:
    """Raise unless the tasks can go to ``scheduler`` here: Dask is installed (nothing to check for None).

    Args:
        scheduler: None, ``'local'`` or a scheduler address.

    Raises:
        ModelError: Dask is not installed.
    """
    if scheduler is None:
        return
    try:
        import distributed  # noqa: F401, PLC0415 - optional: the cluster extra
    except ImportError:
        raise ModelError(f"--scheduler {scheduler}: a Dask cluster needs dask and distributed: "
                         "pip install 'arc-servo[cluster]'") from None


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], on_done: Callable[[int, Any], None], *,
              workers: int = 1, scheduler: str | None = None, max_restarts: int = MAX_RESTARTS) -> RunStats:
    """Call ``fn(task)`` for every task, where the module docstring says, and report each result.

    Args:
        fn: A module-level function (pickled by reference; a Dask worker must be able to import it).
        tasks: Picklable arguments, one call each.
        on_done: ``on_done(index, result)``, in this process, as each task finishes.
        workers: Local worker processes (1: this process), or the size of a ``'local'`` cluster.
        scheduler: None (local), ``'local'`` or a Dask scheduler address (:func:`resolve_scheduler`).
        max_restarts: Re-submissions after dead workers before giving up.

    Returns:
        How the run went.

    Raises:
        ModelError: workers < 1, Dask missing for a scheduler, the scheduler unreachable, or
            workers died more than ``max_restarts`` times.
        KeyboardInterrupt: Ctrl-C; the workers are stopped, finished tasks were reported.
        Exception: Whatever ``fn`` raised for a task (the run stops).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ModelError(f'the number of workers must be an integer >= 1, got {workers!r}')
    if scheduler is not None:
        check_scheduler(scheduler)
        return _run_dask(fn, tasks, on_done, workers, scheduler, max_restarts)
    if workers == 1 or len(tasks) <= 1:
        for i, task in enumerate(tasks):
            on_done(i, fn(task))
        return RunStats('serial', 1)
    return _run_pool(fn, tasks, on_done, min(workers, len(tasks)), max_restarts)


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the pool)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _mp_context() -> Any:
    import multiprocessing  # noqa: PLC0415 - lazy: only the pool needs it

    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context('fork' if 'fork' in methods else methods[0])


def _kill_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel what has not started, kill the workers (they ignore SIGINT)."""
    procs = list((getattr(pool, '_processes', None) or {}).values())    # the pool's own; no public accessor
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join(timeout=5)


def _run_pool(fn: Callable[[Any], Any], tasks: Sequence[Any], on_done: Callable[[int, Any], None],
              workers: int, max_restarts: int) -> RunStats:
    stats = RunStats('processes', workers)
    pending = set(range(len(tasks)))
    while pending:
        pool = ProcessPoolExecutor(workers, mp_context=_mp_context(), initializer=_ignore_sigint)
        futures: dict[Future[Any], int] = {}
        broken = False
        try:
            futures = {pool.submit(fn, tasks[i]): i for i in sorted(pending)}
            waiting = set(futures)
            while waiting and not broken:
                done, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=lambda f: futures[f]):
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool):
                        broken = True
                        continue
                    if exc is not None:
                        raise exc
                    on_done(futures[fut], fut.result())
                    pending.discard(futures[fut])
        except BaseException:
            _kill_pool(pool)
            raise
        if not broken:
            pool.shutdown(wait=True)
            break
        _kill_pool(pool)
        if stats.restarts >= max_restarts:
            raise ModelError(f'worker processes died {stats.restarts + 1} times; {len(pending)} of '
                             f'{len(tasks)} tasks unfinished (out of memory?)')
        stats.restarts += 1
        stats.rerun += len(pending)
    return stats


def _run_dask(fn: Callable[[Any], Any], tasks: Sequence[Any], on_done: Callable[[int, Any], None],
              workers: int, scheduler: str, max_restarts: int) -> RunStats:
    from distributed import Client, LocalCluster, as_completed  # noqa: PLC0415 - optional: the cluster extra
    from distributed.scheduler import KilledWorker  # noqa: PLC0415 - optional: the cluster extra

    cluster = None
    try:
        if scheduler == LOCAL_SCHEDULER:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host='127.0.0.1',
                                   dashboard_address=None, worker_dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=30)
            except OSError as exc:
                raise ModelError(f'cannot reach the Dask scheduler at {scheduler}: {exc}') from None
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise
    stats = RunStats('dask', len(client.scheduler_info().get('workers', {})), str(client.scheduler.address))
    token = f'{os.getpid()}-{time.monotonic_ns()}'
    try:
        def submit(i: int, attempt: int) -> Any:
            return client.submit(fn, tasks[i], key=f'arc-servo-{token}-{i}-{attempt}', pure=False)

        futs = {submit(i, 0): i for i in range(len(tasks))}
        attempts = dict.fromkeys(range(len(tasks)), 0)
        seq = as_completed(list(futs))
        for fut in seq:
            i = futs.pop(fut)
            try:
                res = fut.result()
            except KilledWorker:
                if attempts[i] >= max_restarts:
                    raise ModelError(f'task {i} lost its Dask worker {attempts[i] + 1} times') from None
                attempts[i] += 1
                stats.restarts += 1
                stats.rerun += 1
                new = submit(i, attempts[i])
                futs[new] = i
                seq.add(new)
                continue
            on_done(i, res)
            fut.release()
    except BaseException:
        client.cancel(list(futs))
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return stats
