"""experiments/diagnose_xfeat.py: the detector/descriptor swap tables, on hand cases."""

import pytest

from conftest import load_experiment


def _rec(seq, k, error, matches, correct):
    return {"seq": seq, "k": k, "error": error, "matches": matches, "correct": correct}


def test_bare_workdirs_are_labelled_by_folder_and_repeats_are_refused(tmp_path, monkeypatch):
    d = load_experiment("diagnose_xfeat")
    assert d.parse_students(["a=runs/x", "runs/w/method=csd/", "asymloc-xfeat-s170k"]) == {
        "a": "runs/x", "method=csd": "runs/w/method=csd/",
        "asymloc-xfeat-s170k": "asymloc-xfeat-s170k"}
    with pytest.raises(ValueError, match="given twice"):
        d.parse_students(["runs/a/csd", "runs/b/csd"])
    # an existing folder is bare even without a '/' before its '='
    (tmp_path / "method=aml").mkdir()
    monkeypatch.chdir(tmp_path)
    assert d.parse_students(["method=aml"]) == {"method=aml": "method=aml"}


def test_summary_rows_give_accuracy_and_mma_with_standard_errors():
    d = load_experiment("diagnose_xfeat")
    # errors 0.5, 2, 4, inf -> acc@1 .25, acc@3 .5 (binomial s.e. sqrt(.5 * .5 / 4)
    # = 0.25), acc@5 .75
    # MMA per pair 1, .5, .25, 0 (no matches) -> .4375, s.e. std(ddof=1)/2 = 0.2135;
    # matches 4 4 8 0 -> 4, correct 4 2 2 0 -> 2
    recs = [_rec("v_a-0", 2, 0.5, 4, 4), _rec("v_a-0", 3, 2.0, 4, 2),
            _rec("v_a-0", 4, 4.0, 8, 2), _rec("v_a-0", 5, float("inf"), 0, 0)]
    md = d.summary_table({"s": {"st_kpT": recs}})
    assert md.splitlines()[2] == (
        "| s | st_kpT | 0.25 | 0.50 +- 0.25 | 0.75 | 0.438 +- 0.213 | 4 | 2 |")


def test_baseline_rows_are_paired_differences_per_swap_without_tt():
    d = load_experiment("diagnose_xfeat")
    base = [_rec("v_a-0", 2, 1.0, 10, 5), _rec("v_a-0", 3, 9.0, 10, 1)]
    other = [_rec("v_a-0", 2, 4.0, 10, 7), _rec("v_a-0", 3, 2.0, 10, 3)]
    recs = {"base": {"tt": base, "st_descT": base}, "x": {"tt": base, "st_descT": other}}
    lines = d.baseline_table(recs, "base").splitlines()
    assert len(lines) == 3  # header, rule, x's st_descT (tt and the baseline skipped)
    # acc@3: x within on pair 2 only, base on pair 1 only -> differences -1, +1: mean 0,
    # paired s.e. std(ddof=1) / sqrt(2) = 1; MMA: x .7 .3, base .5 .1 -> +0.2 on both
    assert lines[2] == "| x | st_descT | +0.00 +- 1.00 | 1 / 1 | +0.200 +- 0.000 | 2 / 0 |"
    with pytest.raises(ValueError, match="not one of the students"):
        d.baseline_table(recs, "nope")


def test_unswapped_hybrid_is_the_extractor_on_an_image_xfeat_must_resize():
    """tt of the swap diagnostic equals the package's XFeat extractor on a 240x320 image
    (the val pairs' size, resized to 224x320 inside): the same keypoints mapped back with
    the pixel-centre convention, the same descriptors."""
    import numpy as np
    from skimage import data as skdata

    import asymloc_jax
    from conftest import require_xfeat_weights

    require_xfeat_weights()
    d = load_experiment("diagnose_xfeat")
    img = skdata.camera()[100:340, 60:380].astype(np.float32) / 255.0  # 240x320
    teacher = asymloc_jax.load_extractor("xfeat")
    got = d.hybrid(teacher, teacher, subpixel=True)(img)
    ref = asymloc_jax.load_extractor("xfeat", subpixel=True).extract(img)
    assert len(ref["keypoints"]) > 500
    np.testing.assert_allclose(got["keypoints"], ref["keypoints"], atol=1e-3)
    np.testing.assert_allclose(got["descriptors"], ref["descriptors"], atol=1e-4)
    # the map-back moved them: on the 224-row input the largest y is at most 223
    assert got["keypoints"][:, 1].max() > 224
