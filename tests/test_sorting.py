"""Natural name order, shared by the dataset reader and the image-pair finder."""

import itertools

from servct_reg.sorting import natural_key

NAMES = ["Experiment_1", "experiment_2", "Experiment_10", "left_9.png", "left_10.png", "LEFT_11.png", "x", "X"]


def test_numbers_compare_as_numbers_and_letters_ignore_case():
    assert sorted(["f10", "f2", "F3", "f1"], key=natural_key) == ["f1", "f2", "F3", "f10"]
    assert sorted(["Experiment_10", "experiment_2", "Experiment_1"], key=natural_key) == \
        ["Experiment_1", "experiment_2", "Experiment_10"]


def test_the_order_does_not_depend_on_the_order_names_come_in():
    # Names equal but for case (x, X) still get one order: a folder listing's order never shows.
    orders = {tuple(sorted(p, key=natural_key)) for p in itertools.permutations(NAMES[-4:])}
    assert orders == {("left_10.png", "LEFT_11.png", "X", "x")}
