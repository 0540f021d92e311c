"""One way to map a function over independent work units (fields, exposures, cells).

Back-ends:

- ``"local"`` (default): a pool of local processes (``jobs`` of them; ``jobs=1`` runs in this
  process, which keeps tracebacks and profiling simple).
- ``"dask"``: Dask distributed. ``scheduler`` is the address of a running scheduler
  (``tcp://host:port``) or ``"local-dask"`` for a LocalCluster of ``jobs`` worker processes.

Results do not depend on the back-end or the worker count: every unit carries its own seed (the
caller derives it from the run seed and the unit's index), and nothing random is drawn here.
Results are yielded as units finish (``ordered=False``, the default, for progress bars and
incremental writing) or in input order.

Every verb that maps over units (``bsm-ml simulate``, ``metadetect``, ``experiment``) takes the
same ``--jobs/--backend/--scheduler`` options (``bsm_ml.cli.options``). With Dask, the workers
read inputs and write their results themselves, so every worker must see the input and output
directories at the same paths (a shared file system).
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import logging
import multiprocessing
import os
import signal
import threading
import time
from typing import Callable, Iterable, Iterator

from threadpoolctl import threadpool_limits

__all__ = ["map_units", "BACKENDS", "single_threaded", "dask_setup"]


def single_threaded(func: Callable) -> Callable:
    """Decorator: run ``func`` with the BLAS and OpenMP thread pools limited to one thread.

    A multi-threaded BLAS product or OpenMP loop splits its sums by thread, so the last digit of
    a result depends on how many threads the library chose, which varies with the machine and
    its load. The work units are parallel over processes instead, so each unit computes with one
    thread and gives the same bits whatever the back-end, the worker count or the machine.
    """
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1):
            return func(*args, **kwargs)
    return wrapper

BACKENDS = ("local", "dask")


#: The signals held while local workers are forked (see ``map_units``).
_HELD_DURING_SPAWN = frozenset({signal.SIGINT, signal.SIGTERM})

#: Seconds between a worker's checks that the process that started it is still alive.
PARENT_CHECK_SECONDS = 0.2


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            # The parent died (killed, or its machine session ended): its results can no
            # longer be written by it, so the queued work is pointless; leave at once.
            os._exit(1)
        time.sleep(PARENT_CHECK_SECONDS)


def _init_worker(parent_pid: int) -> None:
    """Start-up of a local worker process: exit when the parent dies, and leave Ctrl-C to the
    parent (which stops the workers itself), so the terminal shows no worker tracebacks."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A forked worker inherits the parent's Python handlers; SIGTERM (from ``_stop_workers``)
    # must end the worker, not raise inside the unit it is running.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # Forked with both held (``map_units``): a Ctrl-C pending since is dropped, a SIGTERM ends it.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _HELD_DURING_SPAWN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:  # died before the watch started
        os._exit(1)


def _stop_workers() -> None:
    """Terminate this process's worker processes (running units are abandoned; what they
    finished is already written atomically)."""
    for child in multiprocessing.active_children():
        child.terminate()


def map_units(func: Callable, units: Iterable, *, jobs: int = 1, backend: str = "local",
              scheduler: str | None = None, ordered: bool = False) -> Iterator[tuple[int, object]]:
    """Apply ``func`` to every unit; yield ``(index, result)`` pairs.

    ``func`` must be a picklable top-level function of one argument. An exception raised by any
    unit propagates to the caller (outstanding units are cancelled); finished results were
    already yielded, so a caller that writes each result as it arrives loses nothing.
    """
    units = list(units)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if backend == "dask" or scheduler is not None:
        yield from _map_dask(func, units, jobs=jobs, scheduler=scheduler or "local-dask",
                             ordered=ordered)
        return
    if jobs == 1 or len(units) <= 1:
        for i, unit in enumerate(units):
            yield i, func(unit)
        return
    pool = cf.ProcessPoolExecutor(max_workers=min(jobs, len(units)), initializer=_init_worker,
                                  initargs=(os.getpid(),))
    try:
        # The workers are forked while the units are submitted. A signal landing during a fork
        # runs its handler inside the fork's at-fork hooks, whose exceptions Python ignores, so
        # a Ctrl-C there was lost and the run went on. Held over the submissions, it is
        # delivered (and raised here) once they are done. Blocking it in this thread is not
        # enough: another thread (OpenBLAS's, started at import) takes the signal and Python
        # still runs the handler here, so the handlers only record it meanwhile.
        held = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_DURING_SPAWN)
        saved = _record_signals()
        try:
            futures = {pool.submit(func, unit): i for i, unit in enumerate(units)}
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
            _release_signals(saved)
        if ordered:
            for fut, i in futures.items():
                yield i, fut.result()
        else:
            for fut in cf.as_completed(futures):
                yield futures[fut], fut.result()
    except BaseException:
        # An error, Ctrl-C or SIGTERM (see ``terminate_on_sigterm``): do not wait for the
        # running units, which can take minutes each.
        pool.shutdown(wait=False, cancel_futures=True)
        _stop_workers()
        raise
    pool.shutdown(wait=True)


def dask_setup(worker) -> None:
    """Dask preload hook, run in each worker process of a ``local-dask`` cluster as it starts
    (``LocalCluster(preload=["bsm_ml.parallel"])``): Ctrl-C is left to the parent, which stops
    the workers itself, so the terminal shows no worker tracebacks. A worker exits when its
    parent dies: Dask's nanny holds a pipe to it whose closing makes the worker leave at once."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_local_cluster(jobs):
    """A LocalCluster of ``jobs`` single-threaded worker processes; returns (cluster, what to
    pass to ``_release_signals``).

    A Ctrl-C or SIGTERM while the cluster starts is recorded, not raised: raised inside Dask's
    start it would leave workers Dask can no longer close cleanly (a traceback at exit).
    ``_release_signals`` raises it once the cluster exists and can be closed.
    """
    from dask.distributed import LocalCluster
    start = functools.partial(LocalCluster, n_workers=jobs, threads_per_worker=1,
                              processes=True, dashboard_address=None,
                              silence_logs=logging.CRITICAL, preload=["bsm_ml.parallel"])
    saved = _record_signals()
    try:
        cluster = start()
    except BaseException:
        _release_signals(saved)
        raise
    return cluster, saved


def _record_signals():
    """Replace the SIGINT and SIGTERM handlers by ones that only record the signal; returns
    what to pass to ``_release_signals`` (None outside the main thread, to which signal
    handlers belong)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    received = []
    handlers = {sig: signal.signal(sig, lambda signum, frame: received.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    return handlers, received


def _release_signals(saved) -> None:
    """Restore the handlers ``_record_signals`` replaced, then deliver to them what was
    recorded (so a Ctrl-C meanwhile is a KeyboardInterrupt here)."""
    if saved is None:
        return
    handlers, received = saved
    for sig, handler in handlers.items():
        signal.signal(sig, handler)
    for sig in dict.fromkeys(received):
        signal.raise_signal(sig)


def _map_dask(func, units, *, jobs, scheduler, ordered):
    from dask.distributed import Client, as_completed

    cluster = client = None
    try:
        if scheduler == "local-dask":
            cluster, saved = _start_local_cluster(jobs)
            _release_signals(saved)      # inside the try: the cluster is closed below
        client = Client(cluster if cluster is not None else scheduler)
        futures = client.map(func, units, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        if ordered:
            for i, fut in enumerate(futures):
                yield i, fut.result()
        else:
            for fut in as_completed(futures):
                yield index[fut.key], fut.result()
    except BaseException:
        if cluster is not None:
            # An error, Ctrl-C or SIGTERM: end the local workers now rather than wait for the
            # units they are running (Dask's own close waits seconds for them).
            for child in multiprocessing.active_children():
                if child.name.startswith("Dask Worker process"):
                    child.terminate()
        raise
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
