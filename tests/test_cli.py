"""The command line: outputs never over inputs, the place checked before any work, one-line
errors (exit 2), a light start, and the public API of ``import servct_reg``."""

import ast
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import servct_reg
from dataset_helpers import small_dataset
from servct_reg import cli, pngio
from servct_reg.dataset import index_dataset, write_dataset

HEAVY = ("open3d", "cv2", "SimpleITK")


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _one_error_line(capsys, *phrases) -> str:
    err = capsys.readouterr().err
    assert err.startswith("servct-reg: error: ") and err.count("\n") == 1, err
    for phrase in phrases:
        assert phrase in err, err
    return err


@pytest.fixture
def ds_est(tmp_path):
    """A dataset and estimates (the stored CT disparities, exact)."""
    ds, est = tmp_path / "DS", tmp_path / "EST"
    write_dataset(ds, small_dataset(seed=5))
    for exp, frames in index_dataset(ds):
        for f in frames:
            pngio.write_uint16(est / exp / f"{f.name}.png", pngio.read_uint16(f.map_path("CT", "Disparity")))
    return ds, est


# -- outputs never over, inside or around an input, --force or not --------------------------------
def test_baseline_never_writes_over_inside_or_around_its_dataset(ds_est, tmp_path, capsys):
    ds, _ = ds_est
    before = _snapshot(tmp_path)
    (tmp_path / "link").symlink_to(ds, target_is_directory=True)
    for out, phrase in ((ds, "would replace the input folder"), (ds / "Experiment_1", "would go inside the input"),
                        (ds / "new", "would go inside the input"), (tmp_path, "would replace a folder holding"),
                        (tmp_path / "link", "would replace the input folder")):
        assert cli.main(["baseline", str(ds), "--method", "sgbm", "--out", str(out), "--force"]) == 2
        _one_error_line(capsys, f"{out}: output {phrase}")
    (tmp_path / "link").unlink()
    assert _snapshot(tmp_path) == before


def test_evaluate_never_writes_over_its_estimates_or_dataset(ds_est, tmp_path, capsys):
    ds, est = ds_est
    before = _snapshot(tmp_path)
    for out in (est, ds, est / "Experiment_1", ds / "table"):
        assert cli.main(["evaluate", str(ds), str(est), "--out", str(out), "--force"]) == 2
        _one_error_line(capsys, f"{out}: output would", "input folder")
        assert capsys.readouterr().out == ""  # refused before scoring, nothing printed
    assert _snapshot(tmp_path) == before
    assert cli.main(["evaluate", str(ds), str(est), "--out", str(tmp_path / "scores")]) == 0
    assert (tmp_path / "scores" / "table.md").is_file()


def test_library_writers_never_write_over_their_inputs(ds_est, tmp_path):
    # The same rule holds for library users, not only for the commands.
    from servct_reg import InputError
    from servct_reg.baselines import write_baseline
    from servct_reg.evaluate import evaluate_dataset
    from servct_reg.pipeline import write_ct_stage

    ds, est = ds_est
    before = _snapshot(tmp_path)
    with pytest.raises(InputError, match="input folder"):
        write_baseline(ds, ds, "sgbm", force=True)
    evaluation = evaluate_dataset(ds, est)
    for out in (est, est / "Experiment_1", ds):
        with pytest.raises(InputError, match="input folder"):
            evaluation.write(out, force=True)
    # write_dataset and write_ct_stage take the inputs too (build_dataset and segment pass theirs).
    for out in (est, tmp_path):  # the input itself, and a folder holding it
        with pytest.raises(InputError, match=r"would replace (the input folder|a folder holding)"):
            write_dataset(out, small_dataset(seed=6), force=True, inputs=[est])
    ct = tmp_path / "CT"  # a DICOM folder, say; the guard runs before the stage is touched
    ct.mkdir()
    with pytest.raises(InputError, match="would go inside the input folder"):
        write_ct_stage(object(), ct / "seg", force=True, inputs=[ct])
    ct.rmdir()
    assert _snapshot(tmp_path) == before


def _raw_pairs(folder: Path):
    folder.mkdir()
    for name in ("left_01.png", "right_01.png"):
        pngio.write_bgr8(folder / name, np.zeros((8, 8, 3), np.uint8))


def test_rectify_never_writes_over_its_calibration_or_inside_its_images(tmp_path, capsys):
    images, calib = tmp_path / "raw", tmp_path / "calib.json"
    _raw_pairs(images)
    calib.write_text("{}")  # never read: the output is refused first
    before = _snapshot(tmp_path)
    for out, phrase in ((calib, "would replace the input file"), (images / "rect", "would go inside the input"),
                        (images, "would replace the input folder"), (tmp_path, "would replace a folder holding")):
        assert cli.main(["rectify", str(calib), str(images), "--out", str(out), "--force"]) == 2
        _one_error_line(capsys, f"{out}: output {phrase}")
    assert _snapshot(tmp_path) == before


def test_calibrate_never_writes_inside_its_images(tmp_path, capsys):
    images = tmp_path / "raw"
    _raw_pairs(images)
    before = _snapshot(tmp_path)
    for out in (images / "calib.json", images / "left_01.png"):
        argv = ["calibrate", str(images), "--board", "9x6", "--square", "2", "--out", str(out), "--force"]
        assert cli.main(argv) == 2
        _one_error_line(capsys, f"{out}: output would go inside the input folder")  # not "chessboard not found"
    assert _snapshot(tmp_path) == before


# -- the output's place checked before any work ---------------------------------------------------
def _fail_if_called(*args, **kwargs):
    raise AssertionError("work started before the output's place was checked")


def test_unwritable_output_folder_is_refused_before_any_work(ds_est, tmp_path, capsys, monkeypatch):
    ds, est = ds_est
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: (
        False if Path(p) == locked and mode & os.W_OK else real_access(p, mode, *a, **k)))
    import servct_reg.baselines
    import servct_reg.evaluate
    monkeypatch.setattr(servct_reg.baselines, "write_baseline", _fail_if_called)
    monkeypatch.setattr(servct_reg.evaluate, "evaluate_dataset", _fail_if_called)
    out = locked / "out"
    assert cli.main(["baseline", str(ds), "--method", "sgbm", "--out", str(out)]) == 2
    _one_error_line(capsys, f"{out}: output folder {locked} is not writable")
    assert cli.main(["evaluate", str(ds), str(est), "--out", str(out)]) == 2
    _one_error_line(capsys, f"{out}: output folder {locked} is not writable")
    assert cli.main(["phantom", str(out), "--preset", "small"]) == 2
    _one_error_line(capsys, "is not writable")
    assert list(locked.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into any folder")
def test_unwritable_output_folder_for_real(ds_est, tmp_path, capsys):
    ds, _ = ds_est
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert cli.main(["baseline", str(ds), "--method", "sgbm", "--out", str(locked / "out")]) == 2
        _one_error_line(capsys, "is not writable")
    finally:
        locked.chmod(0o755)


def test_missing_output_folder_is_refused(ds_est, tmp_path, capsys):
    ds, est = ds_est
    out = tmp_path / "no" / "such" / "out"
    assert cli.main(["evaluate", str(ds), str(est), "--out", str(out)]) == 2
    _one_error_line(capsys, f"output folder {out.parent} does not exist")
    assert not (tmp_path / "no").exists()


def test_os_error_at_write_time_is_one_line_and_exit_2(ds_est, tmp_path, capsys, monkeypatch):
    ds, est = ds_est
    out = tmp_path / "scores"

    real_mkdtemp = tempfile.mkdtemp

    def disk_full(*args, prefix=None, dir=None, **kwargs):
        if prefix and prefix.startswith(".servct-reg-probe"):  # the check before any work passes
            return real_mkdtemp(*args, prefix=prefix, dir=dir, **kwargs)
        raise OSError(28, "No space left on device", str(dir))  # the disk fills up while writing

    monkeypatch.setattr(tempfile, "mkdtemp", disk_full)
    assert cli.main(["evaluate", str(ds), str(est), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"servct-reg: error: {tmp_path}: No space left on device\n"
    assert not out.exists()


def test_write_cut_by_the_file_size_limit_names_the_output(ds_est, tmp_path):
    """write() failing with EFBIG carries no filename: the one line still names the output."""
    import resource
    import signal

    ds, est = ds_est
    out = tmp_path / "S3"

    def limit():  # as `ulimit -f 1` (bash counts 1024-byte blocks); SIGXFSZ ignored so write() fails
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.RLIM_INFINITY))

    done = subprocess.run([sys.executable, "-m", "servct_reg.cli", "evaluate", str(ds), str(est), "--out", str(out)],
                          capture_output=True, text=True, encoding="utf-8", timeout=300, preexec_fn=limit)
    assert done.returncode == 2, done.stderr
    lines = [ln for ln in done.stderr.splitlines() if not ln.startswith(("INFO ", "DEBUG ", "WARNING "))]
    assert len(lines) == 1 and lines[0].startswith(f"servct-reg: error: {out}"), done.stderr
    assert lines[0].endswith(": cannot write: File too large"), done.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["DS", "EST"]


@pytest.mark.parametrize("command", ["evaluate", "baseline", "segment"])
def test_a_symlinked_output_is_refused_by_every_command_even_with_force(ds_est, tmp_path, capsys, command):
    """Before, evaluate and baseline replaced the link by a folder and segment wrote over its target."""
    ds, est = ds_est
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "precious.txt").write_text("keep")
    link = tmp_path / "out"
    link.symlink_to(target, target_is_directory=True)
    ct = tmp_path / "ct.nii.gz"
    ct.write_bytes(b"not read: refused before any work")
    argv = {"evaluate": ["evaluate", str(ds), str(est)], "baseline": ["baseline", str(ds), "--method", "sgbm"],
            "segment": ["segment", str(ct)]}[command]
    assert cli.main([*argv, "--out", str(link), "--force"]) == 2
    _one_error_line(capsys, f"{link}: output is a symbolic link (to {target})")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert _snapshot(target) == {"precious.txt": b"keep"}


def test_stale_temporary_beside_the_output_is_removed_by_the_next_run(ds_est, tmp_path, capsys, caplog):
    ds, est = ds_est
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    stale = tmp_path / f".scores.{proc.pid}.x7k2m9qa.tmp"
    (stale / "Experiment_1").mkdir(parents=True)
    assert cli.main(["evaluate", str(ds), str(est), "--out", str(tmp_path / "scores")]) == 0
    assert not stale.exists() and (tmp_path / "scores" / "table.md").is_file()
    assert any(stale.name in r.getMessage() and "interrupted run" in r.getMessage() for r in caplog.records)


# -- a light start ------------------------------------------------------------------------------
def _modules_after(code: str) -> set:
    probe = f"import sys\n{code}\nprint(' '.join(sorted(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    return set(result.stdout.split())


def test_building_the_parser_imports_no_heavy_library():
    loaded = _modules_after("import servct_reg.cli\nservct_reg.cli.build_parser()")
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))
    assert "servct_reg.commands.baseline" in loaded  # every command was discovered


def test_import_servct_reg_is_light_and_the_api_loads_on_use():
    assert not _modules_after("import servct_reg") & set(HEAVY)
    assert "cv2" in _modules_after("import servct_reg\nservct_reg.calibrate_stereo")


def test_help_defaults_equal_the_options_defaults():
    from servct_reg import baselines
    from servct_reg.calibration import CalibrationOptions
    from servct_reg.commands import baseline, calibrate, demo, phantom
    from servct_reg.demo import DemoOptions
    from servct_reg.phantom.generate import PRESETS

    parser = cli.build_parser()
    args = parser.parse_args(["baseline", "ds", "--method", "sgbm", "--out", "o"])
    assert args.num_disparities == baselines.SGBMOptions().num_disparities
    assert baseline.METHODS == baselines.METHODS
    args = parser.parse_args(["calibrate", "imgs", "--board", "9x6", "--square", "2", "--out", "c.json"])
    want = CalibrationOptions(board=(9, 6), square_mm=2.0)
    assert (args.alpha, args.min_views, args.outlier_factor, args.outlier_floor, args.k3) == (
        want.alpha, want.min_views, want.outlier_factor, want.outlier_floor_px, want.k3)
    assert vars(calibrate.DEFAULTS) == {k: getattr(want, k) for k in vars(calibrate.DEFAULTS)}
    args = parser.parse_args(["demo"])
    assert DemoOptions(args.frames, args.preset, args.starts, args.seed) == DemoOptions()
    assert phantom.PRESETS == tuple(sorted(PRESETS))
    assert demo.PRESET in PRESETS


# -- the public API -------------------------------------------------------------------------------
def test_every_public_name_resolves_and_is_listed():
    names = set(servct_reg.__all__) - {"__version__"}
    assert {"read_case", "build_dataset", "BuildOptions", "read_ct", "segment", "extract_surface",
            "surface_from_segmentation", "locate_endoscope", "calibrate_stereo", "StereoCalibration",
            "render_reference", "read_dataset", "write_dataset", "evaluate_dataset", "RectifiedStereo",
            "InputError", "prepare_output"} <= names
    assert len(servct_reg.__all__) == len(set(servct_reg.__all__))
    listed = dir(servct_reg)
    for name in names:
        obj = getattr(servct_reg, name)
        assert obj.__name__ == name and obj.__module__.startswith("servct_reg."), name
        assert name in listed
    from servct_reg.errors import InputError
    assert servct_reg.InputError is InputError
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        servct_reg.nonexistent  # noqa: B018


def test_version_is_a_literal_in_init():
    tree = ast.parse(Path(servct_reg.__file__).read_text(encoding="utf-8"))
    (value,) = [n.value for n in tree.body if isinstance(n, ast.Assign)
                and [t.id for t in n.targets if isinstance(t, ast.Name)] == ["__version__"]]
    assert isinstance(value, ast.Constant) and value.value == servct_reg.__version__
