"""experiments/multiscale_xfeat.py: argument parsing and the paired-difference cells."""

import pytest

from conftest import load_experiment


def test_students_merges_and_sets_are_parsed_or_refused_by_name():
    m = load_experiment("multiscale_xfeat")
    assert m.parse_student("ms=runs/ms_14k") == ("ms", "runs/ms_14k")
    assert m.parse_student("asymloc-xfeat-s170k") == ("asymloc-xfeat-s170k",) * 2
    assert m.parse_merge("equal:2") == ("equal", 2.0)
    assert m.parse_merge("score") == ("score", 0.0)
    with pytest.raises(SystemExit, match="'quota:1'"):
        m.parse_merge("quota:1")
    with pytest.raises(SystemExit, match="unknown set 'imc'"):
        m.sets("/nowhere", "/tmp", ["imc"])
    assert m.parse_map_keypoints(None, 2048) == (2048,)
    assert m.parse_map_keypoints("2048,8192", 2048) == (2048, 8192)
    with pytest.raises(SystemExit, match="--map-keypoints must be positive, got 2048,0"):
        m.main(["--map-keypoints", "2048,0"])
    with pytest.raises(SystemExit, match="'4k': comma-separated positive integers"):
        m.parse_map_keypoints("4k", 2048)


def test_difference_cells_hand_case():
    m = load_experiment("multiscale_xfeat")
    c = {"acc@3": {"diff": 0.1, "se": 0.05}, "auc@5": {"diff": -0.02, "se": 0.01},
         "mma@3": {"diff": 0.0, "se": 0.0}}
    assert m.diffs(c) == "+0.100 +- 0.050 | -0.020 +- 0.010 | +0.000 +- 0.000"
