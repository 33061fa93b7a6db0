"""experiments/diagnose_kd.py: the target statistics on hand-computed cases."""

import math

import numpy as np
import pytest

from conftest import load_experiment


def _module():
    return load_experiment("diagnose_kd")


def test_target_stats_hand_cases():
    d = _module()
    ent, acc = d.target_stats(np.zeros((4, 4)))  # uniform rows; argmax is column 0
    assert ent == pytest.approx(1.0) and acc == pytest.approx(0.25)
    ent, acc = d.target_stats(100.0 * np.eye(5))  # one-hot on the correspondence
    assert ent == pytest.approx(0.0, abs=1e-9) and acc == 1.0
    # rows softmax to (1/4, 3/4) and (3/4, 1/4): H = 0.811 bits each; row 0 misses
    ent, acc = d.target_stats(np.array([[0.0, math.log(3)], [math.log(3), 0.0]]))
    h = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75)) / math.log(2)
    assert ent == pytest.approx(h) and acc == 0.0
    with pytest.raises(ValueError, match="at least 2"):
        d.target_stats(np.zeros((1, 1)))


def test_weighted_is_the_papers_detector_weighted_similarity():
    d = _module()
    S = np.array([[1.0, 2.0], [3.0, 4.0]])
    wa, wb = np.array([0.5, 1.0]), np.array([0.25, 0.5])
    # (wa_i / 0.5) S_ij (wb_j / 0.5): rows x1 and x2, columns x0.5 and x1
    np.testing.assert_allclose(d.weighted(S, wa, wb, 0.5), [[0.5, 2.0], [3.0, 8.0]])
    # a confident wrong column takes the argmax from the correspondence
    S = np.array([[2.0, 1.5], [1.5, 2.0]])
    assert d.target_stats(S)[1] == 1.0
    assert d.target_stats(d.weighted(S, np.ones(2), np.array([0.1, 0.5]), 0.5))[1] == 0.5


def test_power_rows_drop_the_detector_weighting():
    d = _module()
    # row 0 has its correspondence at S = 2 but a confident wrong column; with w ** 0
    # the weighting is gone and the argmax is the correspondence again
    S = np.array([[2.0, 1.5], [1.5, 2.0]])
    wa, wb = np.ones(2), np.array([0.1, 0.5])
    lines = d.report([(wa, wb, S)], 0.25, [0.5], powers=[0.0], tau_t=0.5)
    rows = {ln.split("|")[1].strip(): ln.split("|")[2:4] for ln in lines if ln.startswith("| S")}
    ent, acc = d.target_stats(S / 0.25)  # (1 / tau_t)^2 S
    assert float(rows["S_bar^TT with w^0, tau_t = 0.5"][0]) == pytest.approx(ent, abs=1e-3)
    assert float(rows["S_bar^TT with w^0, tau_t = 0.5"][1]) == 1.0
    assert float(rows["S_bar^TT, tau_t = 0.5"][1]) == 0.5
