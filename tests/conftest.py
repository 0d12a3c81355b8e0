"""Fixtures shared by the test modules (several for the whole test run).

The phantom cases are expensive (about 30 s each on the small preset), so the
tests that need a realistic case share these two: Experiment 1's first view
(bowel loops, a membrane, fat with an air pocket; 30 degree scope) and
Experiment 2's first view (the bare, smooth, specular kidney; 0 degree scope).
"""

import pytest

from servct_reg.case import read_case
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.truth import load_truth


@pytest.fixture(scope="session", autouse=True)
def stage_cache_of_the_session(tmp_path_factory):
    """The command line caches stages by default (servct_reg.cache.default_cache_dir): the
    suite's go to a folder of its own, never to the user's cache nor from an earlier run's."""
    import os

    before = os.environ.get("SERVCT_REG_CACHE")
    os.environ["SERVCT_REG_CACHE"] = str(tmp_path_factory.mktemp("stage_cache"))
    yield
    if before is None:
        os.environ.pop("SERVCT_REG_CACHE", None)
    else:
        os.environ["SERVCT_REG_CACHE"] = before


class PhantomCase:
    def __init__(self, result):
        self.result = result
        self.case = read_case(result.case_path)
        self.truth = load_truth(result.truth_dir)


@pytest.fixture(scope="session")
def phantom_expt1(tmp_path_factory):
    out = tmp_path_factory.mktemp("phantom_expt1") / "expt1"
    return PhantomCase(generate_phantom(out, PhantomOptions(experiment=1, frames=1, seed=0, preset="small")))


@pytest.fixture(scope="session")
def phantom_expt2(tmp_path_factory):
    out = tmp_path_factory.mktemp("phantom_expt2") / "expt2"
    return PhantomCase(generate_phantom(out, PhantomOptions(experiment=2, frames=1, seed=0, preset="small")))


class SmallBuild:
    """The dataset built from both small-preset phantom cases (two frames, two starts each).

    Attributes: ``case_paths`` (the two case.toml files), ``options`` (the BuildOptions),
    ``out`` (the dataset folder), ``result`` (the BuildResult).
    """

    def __init__(self, case_paths, options, out, result):
        self.case_paths, self.options, self.out, self.result = case_paths, options, out, result


def small_build_options():
    """The options of :func:`small_build` (two starts: the suite's budget)."""
    from dataclasses import replace

    from servct_reg.align.optimise import AlignOptions
    from servct_reg.pipeline import BuildOptions

    return replace(BuildOptions(), align=replace(AlignOptions(), n_starts=2, seed=0))


@pytest.fixture(scope="session")
def small_build(phantom_expt1, phantom_expt2, tmp_path_factory):
    """One build per test run shared by the tests of the build at scale and of the report."""
    from servct_reg.pipeline import build_dataset

    case_paths = [phantom_expt1.result.case_path, phantom_expt2.result.case_path]
    options = small_build_options()
    out = tmp_path_factory.mktemp("small_build") / "dataset"
    return SmallBuild(case_paths, options, out, build_dataset(case_paths, out, options))


class CheckSfM:
    """Small-preset photos of the calibration object, their COLMAP model and the beads measured.

    Attributes: ``photo_dir``, ``obj``, ``truth`` ({photo: (K, cam_from_board)}), ``sfm``
    (SfMResult), ``model`` (PhotoModel), ``options`` (PhotoOptions).
    """

    def __init__(self, photo_dir, obj, truth, sfm, model, options):
        self.photo_dir, self.obj, self.truth = photo_dir, obj, truth
        self.sfm, self.model, self.options = sfm, model, options


@pytest.fixture(scope="session")
def check_sfm(check_phantom, tmp_path_factory):
    """One pycolmap run per test run on the check phantom's photos (10 at 800x600; SIFT from full size)."""
    from calibration_check.photo_points import PhotoOptions, measure_object
    from calibration_check.photogrammetry import SfMOptions, reconstruct

    root = tmp_path_factory.mktemp("check_sfm")
    photo_dir = check_phantom.check_dir / "photos"
    obj = check_phantom.truth.object
    truth = {p.file: (p.K, p.cam_from_board) for p in check_phantom.truth.photos}
    options = PhotoOptions(sfm=SfMOptions(first_octave=0, max_features=4096))
    sfm = reconstruct(photo_dir, root / "colmap", options.sfm)
    model = measure_object(photo_dir, obj, root / "colmap", options, sfm=sfm)
    return CheckSfM(photo_dir, obj, truth, sfm, model, options)


class CheckPhantom:
    """The small-preset calibration-check phantom (Experiment 1, seed 0).

    Attributes: ``result`` (CheckPhantomResult), ``root``, ``check_dir``, ``spec`` (the
    CheckSpec of its check.toml), ``truth`` (CheckTruth).
    """

    def __init__(self, result):
        from calibration_check.check_file import read_check
        from calibration_check.phantom import load_check_truth

        self.result, self.root = result, result.root
        self.check_dir = result.root / "check"
        self.spec = read_check(result.check_toml)
        self.truth = load_check_truth(result.truth_dir)


@pytest.fixture(scope="session")
def check_phantom(tmp_path_factory):
    """One calibration-check phantom per test run (small preset: 10 photos at 800x600, ~1 mm CT)."""
    from calibration_check.phantom import CheckPhantomOptions, generate_check_phantom

    out = tmp_path_factory.mktemp("check_phantom") / "phantom"
    return CheckPhantom(generate_check_phantom(out, CheckPhantomOptions(experiment=1, seed=0, preset="small")))
