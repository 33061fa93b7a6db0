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


def test_ransac_orders_reach_every_pairing_and_the_differences_average_them(monkeypatch):
    """Every row's pairing is evaluated with --ransac-orders, and its difference from tt
    is taken on the pairs' order means: hand-made corner errors, models stood in."""
    m = load_experiment("multiscale_xfeat")
    seen = []
    # 2 pairs x 2 orders: tt's acc@3 per pair 0.5 and 1.0, every other row's 1.0 and 1.0
    errors = {True: [[1.0, 9.0], [0.0, 2.0]], False: [[1.0, 1.0], [2.0, 2.0]]}

    def fake_pairing(q, d, root, k, db_keypoints=None, ransac_orders=1):
        seen.append(ransac_orders)
        tt = q == d == "xfeat,subpixel=False,scales=None"
        e = errors[tt]
        pairs = [{"seq": str(i), "k": 2, "error": r[0], "errors": r, "matches": 4,
                  "correct": 2} for i, r in enumerate(e)]
        return {"num_pairs": 2, "acc@1": 0.0, "acc@3": 0.0, "acc@5": 0.0, "auc@5": 0.0,
                "mma@3": 0.5, "pairs": pairs}

    monkeypatch.setattr(m.asymloc_jax, "load_extractor",
                        lambda name, subpixel=False, scales=None, **kw:
                        f"{name},subpixel={subpixel},scales={scales}")
    monkeypatch.setattr(m, "CachedExtractor", lambda e: e)
    monkeypatch.setattr(m, "sets", lambda shared, tmp, which: {"two pairs": "/nowhere"})
    monkeypatch.setattr(m.studies, "evaluate_pairing", fake_pairing)
    lines = []
    monkeypatch.setattr(m.studies, "emit", lambda md, out=None: lines.append(md))
    assert m.main(["--ransac-orders", "2", "--sets", "val"]) == 0
    assert seen and set(seen) == {2}
    table = lines[0]
    assert "homography metrics over 2 RANSAC orders" in table
    # st against tt: acc@3 (1.0 - 0.5 + 1.0 - 1.0) / 2 = +0.25, paired s.e. 0.25
    st = next(r for r in table.splitlines() if r.startswith("| two pairs | st |"))
    assert "+0.250 +- 0.250" in st
    with pytest.raises(SystemExit):
        m.main(["--ransac-orders", "0"])
