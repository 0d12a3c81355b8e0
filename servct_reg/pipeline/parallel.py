"""Frames as tasks: in-process, on a local Dask cluster, or on an existing Dask scheduler.

Every frame of a build is independent once its case's calibration is known
(paper 2.3-2.8 run per frame), so the frames are the build's tasks
(docs/scale.md). :func:`run_frames` runs them one after another in this
process (``jobs=1``, the default), on a ``dask.distributed.LocalCluster`` of
``jobs`` worker processes, or on the workers of a running scheduler
(``scheduler="tcp://HOST:PORT"``): several machines, no code changes. Each task
runs with a pinned thread count (BLAS, OpenCV, Open3D) so that what a frame
gives does not depend on where it ran; the results travel back to the client,
which alone writes the dataset.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from dataclasses import dataclass, replace

from .. import optioncheck
from ..errors import InputError

log = logging.getLogger(__name__)

#: The Dask event topic the workers' progress events go to.
PROGRESS_TOPIC = "servct-reg-progress"


@dataclass(frozen=True)
class ExecutionOptions:
    """Where and how the frames of a build run (none of it changes a byte of the dataset).

    Attributes
    ----------
    jobs : int
        1 (default): in this process, frame after frame. N > 1: a local Dask
        cluster of N worker processes.
    scheduler : str or None
        Address of a running Dask scheduler (``tcp://HOST:PORT``): its workers
        run the frames (``jobs`` is then ignored). They must see the case files
        at the same paths and run the same servct-reg source (checked).
    keep_going : bool
        With failing frames, still write the dataset of the others (and report
        the failures); by default nothing is written when a frame fails.
    threads_per_task : int or None
        Threads each frame may use (BLAS, OpenCV, Open3D). None: the cores
        divided among the local jobs (at least 1); on a remote scheduler, the
        worker's own cores divided by its thread slots.
    progress : {"off", "auto", "bars", "log"}
        :class:`~servct_reg.progress.BuildProgress`'s mode ("off", the library's
        default: the log's usual lines only; the command line uses "auto").
    """

    jobs: int = 1
    scheduler: str | None = None
    keep_going: bool = False
    threads_per_task: int | None = None
    progress: str = "off"

    def __post_init__(self):
        from ..progress import MODES

        optioncheck.integer("jobs", self.jobs, minimum=1)
        optioncheck.choice("progress", self.progress, MODES)
        if self.threads_per_task is not None:
            optioncheck.integer("threads_per_task", self.threads_per_task, minimum=1)
        if self.scheduler is not None and not (isinstance(self.scheduler, str) and "://" in self.scheduler):
            raise InputError("scheduler", f"must be an address like tcp://HOST:PORT, got {self.scheduler!r}")

    def local_threads(self) -> int:
        """Threads per task for the local runs (in-process or LocalCluster)."""
        if self.threads_per_task is not None:
            return self.threads_per_task
        return max(1, (os.cpu_count() or 1) // self.jobs)


@dataclass(frozen=True, eq=False)
class FrameTask:
    """One frame to build: its inputs and what it shares with its case."""

    case: str
    inputs: object  # FrameInputs
    calibration: object  # StereoCalibration
    options: object  # BuildOptions of the case
    scan: object = None  # ScanMesh or None
    scan_landmarks: object = None

    @property
    def label(self) -> str:
        return f"{self.case} frame {self.inputs.id:03d}"


class FrameFailed(InputError):
    """A frame's task failed: the one-line message names the frame, then the problem
    (itself naming the file where it is one of the frame's inputs)."""

    def __init__(self, label: str, problem: str):
        super().__init__(label, problem)
        self.label = label


#: BLAS/OpenMP threads of every task, whatever ``threads_per_task``: OpenBLAS's dot products,
#: matrix products, eigh and SVD round differently with 1 and 2 threads (measured), so the
#: count must be one constant for a frame to give the same bytes wherever it ran. The
#: pipeline's BLAS work is small beside its ray casting, which takes ``threads_per_task``.
BLAS_THREADS = 1


@contextlib.contextmanager
def pinned_threads(n: int):
    """Pin a task's threads: OpenCV and Open3D to ``n``, BLAS/OpenMP to :data:`BLAS_THREADS`.

    Ray casting (Open3D) and OpenCV's filters give the same result with any
    thread count (each ray, each row on its own); BLAS does not. The previous
    limits come back afterwards (the in-process run shares its interpreter
    with the caller).
    """
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    cv_before, o3d_before = cv2.getNumThreads(), o3d.utility.get_max_threads()
    cv2.setNumThreads(int(n))
    o3d.utility.set_max_threads(int(n))
    try:
        with threadpool_limits(limits=BLAS_THREADS):
            yield
    finally:
        cv2.setNumThreads(cv_before)
        o3d.utility.set_max_threads(o3d_before)


def _problem(exc: BaseException) -> str:
    if isinstance(exc, InputError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def run_frame(task: FrameTask, threads: int, cache=None, progress=None):
    """Build one frame with a pinned thread count (what every task runs).

    Parameters
    ----------
    task : FrameTask
    threads : int
    cache : StageCache, optional
    progress : callable, optional
        ``progress(stage, **info)``, called as the frame's stages end.

    Returns
    -------
    FrameResult

    Raises
    ------
    FrameFailed
        Whatever went wrong, with the frame's name first.
    """
    from .frame import build_frame

    try:
        with pinned_threads(threads):
            return build_frame(task.inputs, task.calibration, task.options, scan=task.scan,
                               scan_landmarks=task.scan_landmarks, **_hooks(cache, progress))
    except FrameFailed:
        raise
    except Exception as exc:  # any failure of a frame is reported as that frame's
        raise FrameFailed(task.label, _problem(exc)) from exc


def _hooks(cache, progress) -> dict:
    hooks = {}
    if cache is not None:
        hooks["cache"] = cache
    if progress is not None:
        hooks["progress"] = progress
    return hooks


def _worker_progress(label: str):
    """A progress callback that sends the frame's events to the client through the scheduler."""
    from distributed import get_worker

    worker = get_worker()

    def send(stage, **info):
        worker.log_event(PROGRESS_TOPIC, {"frame": label, "stage": stage, **_plain(info)})

    return send


def _plain(info: dict) -> dict:
    # Events travel as msgpack: numbers and strings only.
    return {k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in info.items()}


def _run_on_worker(task: FrameTask, scan, threads, cache, with_progress: bool):
    """What a Dask worker runs for one frame (``scan``: the case's scan, sent once per case;
    ``threads``: a count, or for a remote scheduler the thread slots of every host)."""
    if scan is not None:
        task = replace(task, scan=scan)
    if isinstance(threads, dict):  # a remote worker: its machine's cores among all its workers' slots
        from distributed import get_worker

        worker = get_worker()
        slots = threads.get(_host(worker.address), worker.state.nthreads)
        threads = max(1, (os.cpu_count() or 1) // max(1, slots))
    progress = _worker_progress(task.label) if with_progress else None
    return run_frame(task, threads, cache, progress)


def _host(address: str) -> str:
    from urllib.parse import urlparse

    return urlparse(address).hostname or address


def _slots_by_host(client) -> dict:
    """Thread slots of all the scheduler's workers, per machine (workers of one machine share its cores)."""
    slots = {}
    for address, info in client.scheduler_info()["workers"].items():
        slots[_host(address)] = slots.get(_host(address), 0) + int(info.get("nthreads", 1))
    return slots


def _worker_software() -> tuple:
    from ..cache import environment, source_digest

    return source_digest(), environment()


def _check_workers(client, address: str) -> None:
    """Refuse a scheduler without workers, or whose workers run other servct-reg source
    or other versions of Python or of the libraries the results depend on (the same
    bytes wherever a frame ran need the same software)."""
    from ..errors import listed

    found = client.run(_worker_software)
    if not found:
        raise InputError(address, "the Dask scheduler has no workers")
    digest, env = _worker_software()
    other = sorted(w for w, (d, _) in found.items() if d != digest)
    if other:
        raise InputError(address, f"worker(s) {listed(other)} run other servct-reg source than this client "
                                  "(install the same version everywhere)")
    for worker, (_, theirs) in sorted(found.items()):
        differ = sorted(k for k in env if theirs.get(k) != env[k])
        if differ:
            raise InputError(address, f"worker {worker} has other {listed(differ)} than this client "
                                      f"({', '.join(f'{k} {theirs.get(k)} against {env[k]}' for k in differ[:3])}): "
                                      "install the same versions everywhere")


@contextlib.contextmanager
def _quiet_dask():
    """Dask's own INFO lines (workers starting, connections closing) are not the build's: hide them."""
    logger = logging.getLogger("distributed")
    before = logger.level
    logger.setLevel(max(logging.WARNING, before))
    try:
        yield
    finally:
        logger.setLevel(before)


@contextlib.contextmanager
def _client(execution: ExecutionOptions):
    with _quiet_dask():
        with _connected(execution) as client:
            yield client


@contextlib.contextmanager
def _connected(execution: ExecutionOptions):
    from distributed import Client, LocalCluster

    if execution.scheduler is not None:
        try:
            client = Client(execution.scheduler, timeout="10s")
        except OSError as exc:
            raise InputError(execution.scheduler, f"cannot reach the Dask scheduler ({exc})") from None
        try:
            _check_workers(client, execution.scheduler)
            yield client
        finally:
            client.close()
        return
    # Loopback only, no dashboard: a build opens no port to the network.
    cluster = LocalCluster(n_workers=execution.jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.WARNING)
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


def run_frames(tasks, execution: ExecutionOptions | None = None, cache=None, progress=None):
    """Run the frames' tasks and collect their results (docs/scale.md).

    Parameters
    ----------
    tasks : sequence of FrameTask
    execution : ExecutionOptions, optional
        Default: in-process, one frame after another.
    cache : StageCache, optional
        The stage cache the tasks read and fill (shared by the workers: a folder
        they all see).
    progress : BuildProgress, optional
        Told of each frame's stages (``progress.event(label, stage, **info)``)
        and of each frame's end (``progress.frame_done(label)``).

    Returns
    -------
    results : dict
        ``{task.label: FrameResult}`` of the frames that succeeded.
    failures : list of FrameFailed
        In task order. Without ``keep_going`` the first failure is raised
        instead and the remaining frames are cancelled.

    Raises
    ------
    FrameFailed
        A frame failed (without ``keep_going``).
    """
    execution = execution or ExecutionOptions()
    tasks = list(tasks)
    if execution.scheduler is None and execution.jobs == 1:
        return _run_here(tasks, execution, cache, progress)
    return _run_on_dask(tasks, execution, cache, progress)


def _run_here(tasks, execution, cache, progress):
    results, failures = {}, []
    threads = execution.local_threads()
    for task in tasks:
        log.info("%s: %s", task.label, task.inputs.ct.name)
        events = None if progress is None else (lambda stage, _l=task.label, **info: progress.event(_l, stage, **info))
        try:
            results[task.label] = run_frame(task, threads, cache, events)
        except FrameFailed as exc:
            if not execution.keep_going:
                raise
            log.error("%s", exc)
            failures.append(exc)
        if progress is not None:
            progress.frame_done(task.label)
    return results, failures


def _run_on_dask(tasks, execution, cache, progress):
    from distributed import as_completed

    results, failed = {}, {}
    with _client(execution) as client:
        threads = execution.local_threads() if execution.scheduler is None else _slots_by_host(client)
        if progress is not None:
            client.subscribe_topic(PROGRESS_TOPIC, lambda event: progress.event(**_event(event[1])))
        futures, scans = {}, {}
        build = uuid.uuid4().hex[:12]  # keys of their own: another build on a shared scheduler has other tasks
        for task in tasks:
            log.info("%s: %s (submitted)", task.label, task.inputs.ct.name)
            scan = None
            if task.scan is not None:  # a scan is ~100 MB: to the cluster once per case, not in every task
                if id(task.scan) not in scans:
                    scans[id(task.scan)] = client.scatter(task.scan, hash=False)
                scan = scans[id(task.scan)]
            future = client.submit(_run_on_worker, replace(task, scan=None), scan, threads, cache,
                                   progress is not None, key=f"servct-reg-{build}-{task.label}", pure=False,
                                   retries=0)
            futures[future] = task
        try:
            for future in as_completed(list(futures)):
                task = futures[future]
                try:
                    results[task.label] = future.result()
                except FrameFailed as exc:
                    if not execution.keep_going:
                        raise
                    log.error("%s", exc)
                    failed[task.label] = exc
                except Exception as exc:  # the worker died, the task was lost, ...
                    exc = FrameFailed(task.label, _problem(exc))
                    if not execution.keep_going:
                        raise exc from None
                    log.error("%s", exc)
                    failed[task.label] = exc
                if progress is not None:
                    progress.frame_done(task.label)
        finally:
            for future in futures:
                future.cancel()
            if progress is not None:
                client.unsubscribe_topic(PROGRESS_TOPIC)
    return results, [failed[t.label] for t in tasks if t.label in failed]


def _event(msg: dict) -> dict:
    msg = dict(msg)
    return {"label": msg.pop("frame"), "stage": msg.pop("stage"), **msg}
