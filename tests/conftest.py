"""Session fixtures shared by the test modules.

The phantom cases are expensive (about 30 s each on the small preset), so the
tests that need a realistic case share these two: Experiment 1's first view
(bowel loops, a membrane, fat with an air pocket; 30 degree scope) and
Experiment 2's first view (the bare, smooth, specular kidney; 0 degree scope).
"""

import pytest

from servct_reg.case import read_case
from servct_reg.phantom.generate import PhantomOptions, generate_phantom
from servct_reg.phantom.truth import load_truth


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
