"""Frames as tasks on Dask: the same bytes as the in-process build, failures named, progress.

Ground truth here is the in-process build itself (``--jobs 1``, the test run's
``small_build``): a build on a LocalCluster of two worker processes, and one on
a real ``dask scheduler`` with two ``dask worker`` processes started on
loopback by the test, must write the same bytes in every file but
``timings.json`` (the one output allowed to differ between runs).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path

import numpy as np
import pytest

from servct_reg.ct.io import read_ct, write_volume
from servct_reg.errors import InputError
from servct_reg.pipeline import ExecutionOptions, FrameFailed, build_dataset, pinned_threads
from servct_reg.pipeline.parallel import BLAS_THREADS
from servct_reg.progress import START_EVENT, BuildProgress

DASK = Path(sys.executable).with_name("dask")


def dataset_digests(root) -> dict:
    """sha256 of every file of a dataset folder but timings.json, by relative path."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "timings.json"}


def assert_same_dataset(a, b):
    da, db = dataset_digests(a), dataset_digests(b)
    assert da.keys() == db.keys()
    differ = [k for k in da if da[k] != db[k]]
    assert not differ, f"{len(differ)} files differ, e.g. {differ[:5]}"


def test_a_local_cluster_of_two_workers_writes_the_same_bytes(small_build, tmp_path, caplog):
    out = tmp_path / "dataset"
    with caplog.at_level(logging.INFO, logger="servct_reg.progress"):
        built = build_dataset(small_build.case_paths, out, small_build.options,
                              execution=ExecutionOptions(jobs=2, progress="log"))
    assert_same_dataset(small_build.out, out)
    assert len(dataset_digests(out)) > 20  # a real dataset, not two empty folders
    assert json.loads((out / "timings.json").read_text())["execution"]["jobs"] == 2
    assert [r.id for c in built.cases for r in c.frames] == [r.id for c in small_build.result.cases for r in c.frames]
    # Progress events crossed from the workers to this process, each frame's starts among them.
    lines = [r.getMessage() for r in caplog.records if r.name == "servct_reg.progress"]
    for case in small_build.result.cases:
        for frame in case.frames:
            label = f"{case.name} frame {frame.id:03d}"
            starts = sum(line.startswith(f"{label}: {START_EVENT}") for line in lines)
            assert starts == small_build.options.align.n_starts
            assert any(line.startswith(f"{label}: done") for line in lines)


def _wait_for(path: Path, seconds: float, procs) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args[:3]} exited with {p.returncode}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} not written in {seconds} s")
        time.sleep(0.2)


@pytest.fixture
def dask_scheduler(tmp_path):
    """A real Dask scheduler and two single-thread workers, separate processes on loopback."""
    if not DASK.exists():
        pytest.skip(f"{DASK} not installed")
    info = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(info)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        _wait_for(info, 60, procs)
        address = json.loads(info.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--no-dashboard",
                                           "--host", "127.0.0.1"], env=env, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_real_scheduler_with_two_worker_processes_writes_the_same_bytes(small_build, dask_scheduler, tmp_path):
    out = tmp_path / "dataset"
    build_dataset(small_build.case_paths, out, small_build.options,
                  execution=ExecutionOptions(scheduler=dask_scheduler))
    assert_same_dataset(small_build.out, out)
    assert json.loads((out / "timings.json").read_text())["execution"]["scheduler"] == dask_scheduler


def test_an_unreachable_scheduler_is_one_line_naming_it(small_build, tmp_path):
    address = "tcp://127.0.0.1:9"  # discard port: nothing listens
    with pytest.raises(InputError) as info:
        build_dataset(small_build.case_paths, tmp_path / "out", small_build.options,
                      execution=ExecutionOptions(scheduler=address))
    assert str(info.value).startswith(f"{address}: cannot reach the Dask scheduler"), str(info.value)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def broken_case(phantom_expt2, tmp_path_factory):
    """Experiment 2's small case with its CT replaced by air: the checks before any work
    pass (same size and geometry), the frame fails in its CT stage (no endoscope)."""
    root = tmp_path_factory.mktemp("broken") / "case"
    shutil.copytree(phantom_expt2.result.case_path.parent, root)
    ct_path = root / "frames" / "002" / "ct.nii.gz"
    ct = read_ct(ct_path)
    write_volume(np.full_like(ct.array, -1000), ct, ct_path, force=True)
    return root / "case.toml"


def _label(case_toml) -> str:
    from servct_reg.case import read_case

    case = read_case(case_toml)
    return f"{case.name} frame {case.frames[0].id:03d}"


def test_a_failing_frame_names_itself_and_nothing_is_written(small_build, broken_case, tmp_path):
    messages = []
    for jobs in (1, 2):  # in-process, and raised in a worker process and sent back
        out = tmp_path / f"jobs{jobs}" / "out"
        out.parent.mkdir()
        with pytest.raises(FrameFailed) as info:
            build_dataset([broken_case, small_build.case_paths[0]], out, small_build.options,
                          execution=ExecutionOptions(jobs=jobs))
        messages.append(str(info.value))
        assert messages[-1].startswith(f"{_label(broken_case)}: "), messages[-1]
        assert "\n" not in messages[-1]
        assert not out.exists()
        assert not list(out.parent.iterdir())  # no temporary left beside it either
    # the worker's failure arrives as itself: the same line, not a wrapped repr of it
    assert messages[0] == messages[1], messages


def test_keep_going_writes_the_other_frames_and_reports_the_failure(small_build, broken_case, tmp_path):
    out = tmp_path / "out"
    built = build_dataset([small_build.case_paths[0], broken_case], out, small_build.options,
                          execution=ExecutionOptions(keep_going=True))
    assert [f.label for f in built.failures] == [_label(broken_case)]
    report = json.loads((out / "build_report.json").read_text())
    assert [f["frame"] for f in report["failed_frames"]] == [_label(broken_case)]
    # The good frame's files are those of the test run's build (same case, same options).
    good = small_build.result.cases[0]
    ours = dataset_digests(out)
    theirs = dataset_digests(small_build.out)
    frame_files = [k for k in theirs if k.startswith(f"{good.name}/")]
    assert frame_files and all(ours[k] == theirs[k] for k in frame_files)
    assert not any(k.startswith(f"{built.failures[0].label.split()[0]}/") for k in ours)


def test_the_command_line_keeps_going_with_status_1_and_names_the_failure(small_build, broken_case, tmp_path,
                                                                          capsys):
    from servct_reg.cli import main

    out = tmp_path / "out"
    status = main(["build", str(broken_case), "--out", str(out), "--starts", "1", "--keep-going", "--no-cache"])
    err = capsys.readouterr().err
    # All frames failed: nothing to keep, so it is an error like any frame failure.
    assert status == 2 and not out.exists()
    assert f"servct-reg: error: {_label(broken_case)}: " in err


@pytest.mark.parametrize("argv, problem", [(["--jobs", "0"], "jobs: must be >= 1"),
                                           (["--scheduler", "localhost:8786"], "scheduler: must be an address"),
                                           (["--threads-per-task", "0"], "threads_per_task: must be >= 1")])
def test_bad_execution_arguments_are_refused_before_any_work(small_build, tmp_path, capsys, argv, problem):
    from servct_reg.cli import main

    out = tmp_path / "out"
    status = main(["build", str(small_build.case_paths[0]), "--out", str(out), *argv])
    err = capsys.readouterr().err.strip()
    assert status == 2 and problem in err and "\n" not in err
    assert not out.exists()


def test_blas_gives_other_bytes_with_other_thread_counts_so_tasks_pin_it():
    """Why BLAS_THREADS is one constant: OpenBLAS's sums depend on its thread count."""
    from threadpoolctl import threadpool_info, threadpool_limits

    if max((p["num_threads"] for p in threadpool_info()), default=1) < 2:
        pytest.skip("BLAS runs one thread here")
    a = np.random.default_rng(0).standard_normal((500, 500))
    with threadpool_limits(1):
        one = np.linalg.eigh(a + a.T)[0]
    with threadpool_limits(2):
        two = np.linalg.eigh(a + a.T)[0]
    assert not np.array_equal(one, two)


def test_pinned_threads_sets_and_restores_every_library():
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_info

    before = (cv2.getNumThreads(), o3d.utility.get_max_threads(), [p["num_threads"] for p in threadpool_info()])
    with pinned_threads(2):
        assert cv2.getNumThreads() == 2
        assert o3d.utility.get_max_threads() == 2
        assert all(p["num_threads"] == BLAS_THREADS for p in threadpool_info())
    assert (cv2.getNumThreads(), o3d.utility.get_max_threads(), [p["num_threads"] for p in threadpool_info()]) == before


def test_progress_bars_count_frames_stages_and_starts():
    stream = StringIO()
    progress = BuildProgress(2, 3, mode="bars", stream=stream)
    for label in ("A frame 001", "A frame 002"):
        progress.event(label, "segmentation")
        for k in range(3):
            progress.event(label, START_EVENT, start=k + 1, cost=0.5)
        progress.frame_done(label)
    bars = {name.strip(): (bar.n, bar.total) for name, bar in
            ((b.desc, b) for b in progress._bars.values())}
    assert bars == {"frames": (2, 2), f"{START_EVENT}s": (6, 6), "segmentation": (2, 2)}
    progress.close()
    assert "frames" in stream.getvalue()


def test_progress_counts_the_starts_of_a_frame_read_back_from_the_cache():
    progress = BuildProgress(2, 3, mode="bars", stream=StringIO())
    for k in range(3):
        progress.event("A frame 001", START_EVENT, start=k + 1, cost=0.5)
    progress.frame_done("A frame 001")
    progress.frame_done("A frame 002")  # its alignment came from the cache: no start events
    starts = next(b for b in progress._bars.values() if b.desc.strip() == f"{START_EVENT}s")
    assert (starts.n, starts.total) == (6, 6)
    progress.close()


def test_progress_without_a_terminal_is_log_lines(caplog):
    stream = StringIO()  # not a terminal
    progress = BuildProgress(1, 1, mode="auto", stream=stream)
    assert progress.mode == "log"
    with caplog.at_level(logging.INFO, logger="servct_reg.progress"):
        progress.event("A frame 001", START_EVENT, start=1, cost=0.25)
        progress.frame_done("A frame 001")
    progress.close()
    assert stream.getvalue() == ""
    assert [r.getMessage() for r in caplog.records] == [f"A frame 001: {START_EVENT} (start 1, cost 0.25)",
                                                        "A frame 001: done (1/1 frames)"]
