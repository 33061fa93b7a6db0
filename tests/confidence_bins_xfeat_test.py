"""experiments/confidence_bins_xfeat.py: per-confidence-bin match rates, on hand cases."""

import numpy as np

from conftest import load_experiment


def test_bin_counts_by_hand():
    d = load_experiment("confidence_bins_xfeat")
    # 6 keypoints of A; edges 0.1, 0.25 -> bins [0, .1), [.1, .25), [.25, 1]
    w = np.array([0.05, 0.2, 0.3, 0.1, 0.9, 0.02])
    #               b0    b1   b2   b1   b2   b0
    pairs = np.array([[1, 7], [2, 0], [4, 3], [5, 5]])  # 0 and 3 unmatched
    correct = np.array([True, False, True, True])
    c = d.bin_counts(w, pairs, correct, [0.1, 0.25])
    # b0: {0, 5}: 5 matched + correct; b1: {1, 3}: 1 matched + correct;
    # b2: {2, 4}: both matched, 4 correct
    np.testing.assert_array_equal(c, [[2, 1, 1], [2, 1, 1], [2, 2, 1]])


def test_bins_table_rates_and_per_pair_means():
    d = load_experiment("confidence_bins_xfeat")
    counts = {"teacher": np.array([[10, 5, 4], [30, 15, 9]]),
              "s": np.array([[10, 1, 0], [30, 30, 12]])}
    md = d.bins_table(counts, [0.25], num_pairs=2).splitlines()
    assert md[2] == "| [0, 0.25) | 0.25 | 0.500 / 0.400 | 0.100 / 0.000 |"
    assert md[3] == "| [0.25, 1] | 0.75 | 0.500 / 0.300 | 1.000 / 0.400 |"
    assert md[-1] == "per pair (keypoints mutual correct): teacher: 20 10 6; s: 20 16 6"


def test_bins_figure_draws_the_correct_match_rate_of_each_model(tmp_path):
    import matplotlib.image as mpimg

    d = load_experiment("confidence_bins_xfeat")
    counts = {"teacher": np.array([[10, 5, 4], [30, 15, 9]]),
              "s": np.array([[10, 1, 0], [30, 30, 12]])}
    path = tmp_path / "bins.png"
    h = d.bins_figure(counts, [0.25], str(path))
    assert h == {"teacher": [0.4, 0.3], "s": [0.0, 0.4]}
    img = mpimg.imread(str(path))
    assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0.05  # drawn, not blank
