"""Outputs: checked before any work, never over an input, whole or absent, even when interrupted."""

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servct_reg.errors import InputError
from servct_reg.outputs import atomic_dir, atomic_file, prepare_output


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.fixture
def tree(tmp_path):
    data = tmp_path / "data"
    (data / "sub").mkdir(parents=True)
    (data / "a.png").write_bytes(b"a")
    (data / "sub" / "b.png").write_bytes(b"b")
    return data


# -- prepare_output: the rules -------------------------------------------------------------
@pytest.mark.parametrize("force", [False, True])
def test_output_equal_inside_or_around_an_input_is_refused_even_with_force(tree, force):
    before = _snapshot(tree.parent)
    cases = {
        tree: "would replace the input folder",
        tree / "sub": "would go inside the input folder",
        tree / "new": "would go inside the input folder",
        tree / "a.png": "would go inside the input folder",
        tree.parent: "would replace a folder holding the input folder",
    }
    for out, problem in cases.items():
        with pytest.raises(InputError, match=problem) as info:
            prepare_output(out, inputs=[tree], force=force)
        assert str(info.value).startswith(f"{out}: ") and "\n" not in str(info.value)
    # A file input: the output may not be that file or a folder holding it.
    with pytest.raises(InputError, match="would replace the input file"):
        prepare_output(tree / "a.png", inputs=[tree / "a.png"], force=force)
    with pytest.raises(InputError, match="holding the input file"):
        prepare_output(tree / "sub", inputs=[tree / "sub" / "b.png"], force=True)
    assert _snapshot(tree.parent) == before


def test_overlap_is_found_through_symlinks_and_relative_paths(tree, tmp_path, monkeypatch):
    (tmp_path / "link").symlink_to(tree, target_is_directory=True)
    for out in (tmp_path / "link", tmp_path / "link" / "sub" / "x"):
        with pytest.raises(InputError, match="input folder"):
            prepare_output(out, inputs=[tree], force=True)
    # ... and the other way round: the input given through the link.
    with pytest.raises(InputError, match="would replace the input folder"):
        prepare_output(tree, inputs=[tmp_path / "link"], force=True)
    monkeypatch.chdir(tree)
    with pytest.raises(InputError, match="would replace the input folder"):
        prepare_output(".", inputs=[str(tree)], force=True)
    with pytest.raises(InputError, match="would replace the input folder"):
        prepare_output("../data", inputs=["."], force=True)


def test_neighbours_and_prefixes_are_not_overlaps(tree, tmp_path):
    # "data2" starts with "data" but is neither inside nor around it.
    assert prepare_output(tmp_path / "data2", inputs=[tree]) == tmp_path.resolve() / "data2"
    assert prepare_output(tmp_path / "other", inputs=[tree, None, tree / "a.png"]) == tmp_path.resolve() / "other"


def test_existing_output_needs_force(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="already exists"):
        prepare_output(tmp_path / "out")
    assert prepare_output(tmp_path / "out", force=True) == (tmp_path / "out").resolve()


@pytest.mark.parametrize("force", [False, True])
def test_a_symlinked_output_is_refused_whatever_force(tmp_path, force):
    """Neither the link nor what it points to is replaced: both would surprise."""
    target = tmp_path / "target"
    target.mkdir()
    (target / "keep.txt").write_text("keep")
    (tmp_path / "out").symlink_to(target, target_is_directory=True)
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "file.json").symlink_to(target / "keep.txt")
    for out in (tmp_path / "out", tmp_path / "dangling"):
        with pytest.raises(InputError, match=rf"^{out}: output is a symbolic link \(to {tmp_path}/"):
            prepare_output(out, force=force)
        with pytest.raises(InputError, match="is a symbolic link"):
            with atomic_dir(out, force=force):
                pytest.fail("the body must not run")
    with pytest.raises(InputError, match="is a symbolic link"):
        with atomic_file(tmp_path / "file.json", force=force):
            pytest.fail("the body must not run")
    assert (tmp_path / "out").is_symlink() and (tmp_path / "file.json").is_symlink()
    assert _snapshot(target) == {"keep.txt": b"keep"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling", "file.json", "out", "target"]
    # A link among the parents is fine: only the last component is replaced.
    (tmp_path / "via").symlink_to(target, target_is_directory=True)
    with atomic_dir(tmp_path / "via" / "new", force=force) as tmp:
        (tmp / "x.txt").write_text("x")
    assert (target / "new" / "x.txt").read_text() == "x"


def test_missing_parent_is_refused(tmp_path):
    with pytest.raises(InputError, match=r"output folder .*missing does not exist"):
        prepare_output(tmp_path / "missing" / "out")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        prepare_output(tmp_path / "file" / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_unwritable_parent_is_refused_monkeypatched(tmp_path, monkeypatch):
    parent = tmp_path / "ro"
    parent.mkdir()
    real_access = os.access
    asked = []

    def access(path, mode, *args, **kwargs):
        asked.append((Path(path), mode))
        return False if Path(path) == parent and mode & os.W_OK else real_access(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)
    with pytest.raises(InputError, match=r"ro is not writable"):
        prepare_output(parent / "out")
    with pytest.raises(InputError, match=r"ro is not writable"):  # the context managers check it too
        with atomic_dir(parent / "out"):
            pytest.fail("the body must not run")
    with pytest.raises(InputError, match=r"ro is not writable"):
        with atomic_file(parent / "out.txt"):
            pytest.fail("the body must not run")
    # A missing sub-folder of an unwritable folder: the nearest existing ancestor is checked.
    with pytest.raises(InputError, match=r"ro is not writable"):
        with atomic_dir(parent / "deeper" / "out"):
            pytest.fail("the body must not run")
    assert (parent, os.W_OK | os.X_OK) in asked
    assert list(parent.iterdir()) == []
    assert prepare_output(tmp_path / "ok") == tmp_path.resolve() / "ok"


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_unwritable_parent_is_refused_for_real(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        with pytest.raises(InputError, match="is not writable"):
            prepare_output(parent / "out")
    finally:
        parent.chmod(0o755)


# -- temporaries: named by pid; stale ones removed ---------------------------------------------
def test_temporaries_carry_the_pid_and_vanish(tmp_path):
    seen = []
    with atomic_dir(tmp_path / "out") as tmp:
        seen.append(tmp.name)
        (tmp / "x").write_text("1")
        with atomic_file(tmp / "y.nii.gz") as f:
            seen.append(f.name)
            f.write_bytes(b"y")
    assert seen[0].startswith(f".out.{os.getpid()}.") and seen[0].endswith(".tmp")
    assert seen[1].startswith(f".y.nii.gz.{os.getpid()}.") and seen[1].endswith(".tmp.nii.gz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["x", "y.nii.gz"]


def test_stale_temporaries_of_the_same_output_are_removed_with_a_warning(tmp_path, caplog):
    dead, alive = _dead_pid(), os.getpid()
    stale_dir = tmp_path / f".out.{dead}.abc_1234.tmp"
    (stale_dir / "Experiment_1").mkdir(parents=True)
    (stale_dir / "Experiment_1" / "001.png").write_bytes(b"half")
    stale_file = tmp_path / f".out.{dead}.zz9.tmp.png"
    stale_file.write_bytes(b"half")
    live = tmp_path / f".out.{alive}.live0001.tmp"  # a run still going: not touched
    live.mkdir()
    other = tmp_path / f".outer.{dead}.abc_1234.tmp"  # another output's: not touched
    other.mkdir()
    keep = tmp_path / ".out.notes"  # not a temporary name
    keep.write_text("x")
    with caplog.at_level(logging.WARNING, logger="servct_reg.outputs"):
        prepare_output(tmp_path / "out")
    assert not stale_dir.exists() and not stale_file.exists()
    assert live.exists() and other.exists() and keep.exists()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and all("interrupted run" in w and f"process {dead} is gone" in w for w in warnings)


def test_previous_output_left_aside_by_a_killed_replacement_is_restored(tmp_path, caplog):
    dead = _dead_pid()
    aside = tmp_path / f".out.{dead}.k1ll3d00.old" / "out"
    aside.mkdir(parents=True)
    (aside / "frame.png").write_bytes(b"previous")
    with caplog.at_level(logging.WARNING, logger="servct_reg.outputs"):
        with pytest.raises(InputError, match="already exists"):
            with atomic_dir(tmp_path / "out"):
                pytest.fail("the body must not run")
    assert (tmp_path / "out" / "frame.png").read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert any("restored the previous output" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit, RuntimeError])
def test_exception_in_the_body_leaves_no_temporary_and_keeps_the_previous_output(tmp_path, exc):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "old.txt").write_text("old")
    with pytest.raises(exc):
        with atomic_dir(out, force=True) as tmp:
            (tmp / "new.txt").write_text("new")
            raise exc()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert _snapshot(out) == {"old.txt": b"old"}


def test_atomic_dir_refuses_inputs(tree):
    with pytest.raises(InputError, match="would replace the input folder"):
        with atomic_dir(tree, force=True, inputs=[tree]):
            pytest.fail("the body must not run")
    assert _snapshot(tree) == {"a.png": b"a", "sub/b.png": b"b"}


# -- interruption of a real run ------------------------------------------------------------------
def _interrupt_phantom(tmp_path, signum):
    """Start ``servct-reg phantom``, wait until its temporary holds files, send ``signum``."""
    out = tmp_path / "P"
    proc = subprocess.Popen([sys.executable, "-m", "servct_reg.cli", "phantom", str(out), "--preset", "small"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    deadline = time.monotonic() + 120
    try:
        while True:
            temps = [p for p in tmp_path.iterdir() if p.name.startswith(".P.") and p.name.endswith(".tmp")]
            if temps and any(p.is_file() for p in temps[0].rglob("*")):
                break  # writing has started
            assert proc.poll() is None, "the run ended before it was interrupted"
            assert time.monotonic() < deadline, "no temporary appeared"
            time.sleep(0.02)
        assert temps[0].name.startswith(f".P.{proc.pid}.")
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return out, proc.returncode, stderr


def _not_log_lines(stderr: str) -> list:
    return [line for line in stderr.splitlines() if not line.startswith(("INFO ", "DEBUG ", "WARNING "))]


def test_sigterm_while_writing_removes_the_temporary_and_exits_143(tmp_path):
    out, code, stderr = _interrupt_phantom(tmp_path, signal.SIGTERM)
    assert code == 143
    assert _not_log_lines(stderr) == ["servct-reg: terminated (SIGTERM)"]
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_ctrl_c_while_writing_prints_one_line_and_exits_130(tmp_path):
    out, code, stderr = _interrupt_phantom(tmp_path, signal.SIGINT)
    assert code == 130
    assert _not_log_lines(stderr) == ["servct-reg: interrupted"]  # no traceback
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_stale_temporary_of_a_killed_run_is_removed_by_the_next_run(tmp_path, caplog):
    """SIGKILL cannot be caught: its temporary stays, and the next run removes it, saying so."""
    out = tmp_path / "P"
    proc = subprocess.Popen([sys.executable, "-m", "servct_reg.cli", "phantom", str(out), "--preset", "small"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    deadline = time.monotonic() + 120
    try:
        while not any(p.name.startswith(f".P.{proc.pid}.") for p in tmp_path.iterdir()):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait()
    (stale,) = tmp_path.iterdir()
    assert stale.name.endswith(".tmp")
    # The next run's up-front check removes it, with one warning naming it.
    with caplog.at_level(logging.WARNING, logger="servct_reg.outputs"):
        assert prepare_output(out) == out.resolve()
    (warning,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert stale.name in warning and f"process {proc.pid} is gone" in warning
    assert list(tmp_path.iterdir()) == []


# -- failed writes: named, refused, nothing left behind ----------------------------------------
def test_oserror_naming_no_file_is_reraised_naming_the_output(tmp_path):
    """write() failures (disk full, file size limit) carry no filename; the error must name the output."""
    for manager, out in ((atomic_file, tmp_path / "scores.json"), (atomic_dir, tmp_path / "S")):
        with pytest.raises(InputError) as info:
            with manager(out):
                raise OSError(27, "File too large")  # as write() raises it: errno and strerror, no filename
        assert str(info.value) == f"{out}: cannot write: File too large"
        assert isinstance(info.value.__cause__, OSError)
    with pytest.raises(OSError) as info:  # one that names its file is left as it is
        with atomic_file(tmp_path / "x.txt"):
            raise PermissionError(13, "Permission denied", str(tmp_path / "elsewhere"))
    assert not isinstance(info.value, InputError) and info.value.filename == str(tmp_path / "elsewhere")
    assert list(tmp_path.iterdir()) == []


_WRITERS = {
    # Each builds its content in memory first (well under the limit), then writes a file far above it.
    "write_volume": """
import numpy as np
from servct_reg.ct.io import CTVolume, write_volume
ct = CTVolume(np.zeros((60, 60, 60), np.int16), (0, 0, 0), (1, 1, 1), np.eye(3))
rng = np.random.default_rng(0)
write_volume(rng.integers(-1000, 2000, ct.shape).astype(np.int16), ct, OUT)
""",
    "write_nifti": """
import numpy as np, SimpleITK as sitk
from servct_reg.phantom.ct import write_nifti
rng = np.random.default_rng(0)
write_nifti(sitk.GetImageFromArray(rng.integers(-1000, 2000, (60, 60, 60)).astype(np.int16)), OUT)
""",
    "RectifiedStereo.write_json": """
import numpy as np
from servct_reg.stereo import RectifiedStereo
P1 = np.array([[1000.0, 0, 320, 0], [0, 1000, 240, 0], [0, 0, 1, 0]])
P2 = P1.copy(); P2[0, 3] = -5000.0
rig = RectifiedStereo.from_matrices(P1, P2, (640, 480))
rig.write_json(OUT)
""",
}


def run_with_file_size_limit(code: str, out: Path, limit_bytes: int):
    """Run ``code`` (OUT bound to ``out``) in a child whose files may not exceed ``limit_bytes``.

    SIGXFSZ is ignored in the child, so an oversize write() fails with EFBIG
    instead of killing the process; the child reports an InputError as the CLI does.
    """
    import resource

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, resource.RLIM_INFINITY))

    script = (f"import sys\nfrom servct_reg.errors import InputError\nOUT = {str(out)!r}\ntry:\n"
              + "".join(f"    {line}\n" for line in code.strip().splitlines())
              + "except InputError as exc:\n    print(f'servct-reg: error: {exc}', file=sys.stderr)\n"
              "    sys.exit(2)\n")
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, preexec_fn=limit,
                          timeout=120)


@pytest.mark.parametrize("writer", sorted(_WRITERS))
def test_write_cut_by_the_file_size_limit_is_an_error_and_leaves_nothing(tmp_path, writer):
    """SimpleITK's NIfTI writer and OpenCV's FileStorage report a failed write() only on the console, if at all."""
    if writer == "RectifiedStereo.write_json":
        # The JSON is about 1 kB: the limit must be below it.
        out, limit_bytes = tmp_path / "001.json", 256
    else:
        out, limit_bytes = tmp_path / "ct.nii.gz", 8192
    done = run_with_file_size_limit(_WRITERS[writer], out, limit_bytes)
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("servct-reg:")]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and lines[0].startswith(f"servct-reg: error: {out}: cannot write"), done.stderr
    assert list(tmp_path.iterdir()) == []
    # Without the limit the same code writes a complete file.
    done = subprocess.run([sys.executable, "-c", f"OUT = {str(out)!r}\n" + _WRITERS[writer]],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.stat().st_size > limit_bytes


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_a_place_where_nothing_can_be_created_is_refused_before_work(tmp_path):
    # os.access grants root everything; /proc refuses new entries whoever asks.
    with pytest.raises(InputError, match="^/proc/dataset: output folder /proc is not writable"):
        prepare_output("/proc/dataset")


def test_the_current_folder_or_one_around_it_is_refused_as_output(tmp_path, monkeypatch):
    inside = tmp_path / "work" / "here"
    inside.mkdir(parents=True)
    monkeypatch.chdir(inside)
    for out in (".", str(inside), str(tmp_path / "work")):
        with pytest.raises(InputError, match="current folder"):
            prepare_output(out, force=True)
        with pytest.raises(InputError, match="current folder"):
            with atomic_dir(out, force=True):
                pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]  # no temporary or aside folder left


def test_a_failed_write_inside_a_folder_names_the_output_file_not_the_temporary(tmp_path):
    import errno

    out = tmp_path / "ds"
    with pytest.raises(InputError) as info:
        with atomic_dir(out) as tmp:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp / "Experiment_1" / "001.png"))
    assert str(info.value) == f"{out / 'Experiment_1' / '001.png'}: cannot write: No space left on device"
    assert list(tmp_path.iterdir()) == []
