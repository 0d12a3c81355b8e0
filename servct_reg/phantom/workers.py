"""The phantom generator's process pool: independent pieces of work on every core.

Most stages of :func:`servct_reg.phantom.generate.generate_phantom` run single-threaded
NumPy code, and their pieces are independent: the marching-cubes blocks of the true
surface, the blocks of the tissue occupancy, the frames (each seeded by its own
id), the chessboard pairs (poses drawn first, each pair with its own noise seed).
A :class:`PhantomPool` maps them over worker processes and returns results in
order, so the output is the same bytes as in one process (``workers=1``, which
runs everything in the calling process through the same functions).

Workers are started with ``spawn`` (a fresh interpreter: Open3D's and OpenBLAS's
threads do not survive ``fork``) and get the shared, small inputs once
(:func:`context`); large arrays (the true surface, the tissue occupancy) travel as
``.npy`` files in a scratch folder, memory-mapped and kept per worker
(:func:`resource`).
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from concurrent.futures import Future, ProcessPoolExecutor


#: The inputs every task of the current run shares (set in each worker by the pool).
_CONTEXT: dict = {}
#: Per-process cache of large inputs, by key (a scratch file's path, or a name in one process).
_RESOURCES: dict = {}


def default_workers() -> int:
    """Worker processes by default: one per core, at most 4 (each holds a full-preset
    frame's arrays, about 1.5 GB); 1 inside a daemonic process (which cannot have children)."""
    if multiprocessing.current_process().daemon:
        return 1
    return max(1, min(4, os.cpu_count() or 1))


def _initialise(context: dict) -> None:
    _CONTEXT.clear()
    _CONTEXT.update(context)
    _RESOURCES.clear()
    try:  # one BLAS thread per worker: the workers already fill the cores
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        pass


def context() -> dict:
    """The run's shared inputs (in a worker, or in the calling process with one worker)."""
    return _CONTEXT


def resource(key: str, load):
    """The large input ``key`` of this process, loaded once by ``load(key)``."""
    if key not in _RESOURCES:
        _RESOURCES[key] = load(key)
    return _RESOURCES[key]


def _here(function, item):
    """A task run in the calling process, with one BLAS thread as in a worker (OpenBLAS
    rounds differently with other counts, and any number of workers gives the same bytes)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return function(item)


class PhantomPool:
    """Map independent tasks over ``workers`` processes, results in order.

    Parameters
    ----------
    workers : int
        1: run every task in this process, in order, when it is submitted.
    context : dict
        Picklable inputs shared by every task (:func:`context`).

    Use as a context manager; leaving it stops the workers (pending tasks are
    cancelled if an exception is leaving).
    """

    def __init__(self, workers: int, context: dict):
        self.workers = max(1, int(workers))
        self._saved = (dict(_CONTEXT), dict(_RESOURCES))
        self._executor = None
        if self.workers == 1:
            _CONTEXT.clear()
            _CONTEXT.update(context)
            _RESOURCES.clear()
        else:
            self._executor = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_initialise, initargs=(context,))

    @property
    def parallel(self) -> bool:
        return self._executor is not None

    def put(self, key: str, value) -> None:
        """Make ``value`` this process's :func:`resource` ``key`` (one-process runs
        hand large inputs over without files)."""
        _RESOURCES[key] = value

    def share(self, name: str, value, scratch) -> str:
        """Hand a picklable ``value`` to every task (pickled once into ``scratch``
        with workers); returns the :func:`resource` key that loads it."""
        key = os.path.join(os.fspath(scratch), f"{name}.pkl")
        if self._executor is None:
            _RESOURCES[key] = value
        else:
            with open(key, "wb") as fh:
                pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
        return key

    def map(self, function, items, chunksize: int = 1, then=None):
        """``function(item)`` for each item, in order (``function`` must pickle).

        ``then()``, if given, is called once every item is queued and before the
        results are awaited (to queue more work behind them).
        """
        items = list(items)
        if self._executor is None:
            results = [_here(function, item) for item in items]
            if then is not None:
                then()
            return results
        results = self._executor.map(function, items, chunksize=max(1, int(chunksize)))  # queues them all
        if then is not None:
            then()
        return list(results)  # a worker's InputError is raised here as itself (it pickles)

    def mapper(self, chunksize: int = 1, then=None):
        """A ``mapper(function, items)`` for the functions that take one (see :meth:`map`)."""
        return lambda function, items: self.map(function, items, chunksize, then)

    def submit(self, function, item) -> Future:
        """Start ``function(item)``; the future's result re-raises its error (in one
        process the task runs now, and its error is raised now)."""
        if self._executor is None:
            future = Future()
            future.set_result(_here(function, item))
            return future
        return self._executor.submit(function, item)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=exc_type is not None)
        else:
            _CONTEXT.clear()
            _CONTEXT.update(self._saved[0])
            _RESOURCES.clear()
            _RESOURCES.update(self._saved[1])
        return False

