"""evaluation/protocols.py: the named homography protocols, against hand-computed cases."""

import cv2
import numpy as np
import pytest

from asymloc_jax.evaluation import protocols, scoring, stats


def test_the_ground_truth_follows_a_short_side_resize():
    img = np.zeros((960, 1280), np.float32)
    small, S = protocols.resize_short_side(img, 480)
    assert small.shape == (480, 640)
    # pixel centres: x' = (x + 0.5) / 2 - 0.5, so pixel 1 -> 0.25, pixel 3 -> 1.25
    assert cv2.perspectiveTransform(np.array([[[1.0, 3.0]]]), S)[0] == pytest.approx(
        np.array([[0.25, 1.25]]))
    H = np.array([[1.0, 0, 10], [0, 1, -4], [0, 0, 1]])  # a translation by (10, -4)
    Hs = S @ H @ np.linalg.inv(S)
    assert Hs == pytest.approx(np.array([[1.0, 0, 5], [0, 1, -2], [0, 0, 1]]))


def test_magsac_recovers_an_exact_homography():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, 0.1, 12.0], [-0.05, 1.1, -7.0], [1e-4, -2e-4, 1.0]])
    p0 = rng.uniform(0, 400, (60, 2))
    p1 = cv2.perspectiveTransform(p0[None], H)[0]
    pairs = np.stack([np.arange(60), np.arange(60)], 1)
    est = scoring.estimate_homography(p0, p1, pairs, 3.0, scoring.ESTIMATORS["magsac"])
    assert np.abs(est / est[2, 2] - H).max() < 1e-3
    assert scoring.corner_error(est, H, 400, 400) < 1e-3


def test_summary_reports_the_protocols_metrics():
    recs = [{"error": e, "errors": [e], "matches": 10, "correct": 5}
            for e in (0.5, 2.0, 4.0, 6.0, 9.0)]
    xf = protocols.PROTOCOLS["xfeat"]
    s = stats.summary(recs, "planar", xf.metrics)
    # MHA@3/5/7: pairs with error <= 3, 5, 7 of 5
    assert (s["acc@3"], s["acc@5"], s["acc@7"]) == (0.4, 0.6, 0.8)
    assert s["mma@3"] == 0.5 and "auc@5" not in s
    sk = stats.summary(recs, "planar", protocols.PROTOCOLS["silk"].metrics)
    assert set(sk) >= {"auc@1", "auc@3", "auc@5"} and "acc@3" not in sk
    # the trapezoid AUC up to 1 px of a recall curve rising from (0, 0) to (0.5, 0.2)
    # (one pair of five at 0.5 px), then flat: (0.5 * 0.2 / 2 + 0.5 * 0.2) / 1 = 0.15
    assert sk["auc@1"] == pytest.approx(0.15)


def test_an_unknown_protocol_is_refused():
    from asymloc_jax.cli import BadInput

    with pytest.raises(BadInput, match="unknown --protocol"):
        protocols.get("superglue")


def test_compare_under_the_silk_protocol_resizes_and_reports_auc(tmp_path):
    """Two photos of the user's own (the val protocol's pairs, 240x320): under `silk` the
    short side becomes 480, so the records' corner errors are in the resized pixels and
    the summary carries AUC@1/3/5."""
    from skimage import data as skd

    from asymloc_jax.evaluation import compare
    from tests.conftest import require_xfeat_weights

    require_xfeat_weights()
    photos = tmp_path / "p"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), skd.camera())
    cv2.imwrite(str(photos / "b.png"), skd.coins())
    specs = compare.parse_models(["s=asymloc-xfeat-s50k"])
    res = compare.run(specs, "val", shared=str(tmp_path), cache_dir=str(tmp_path / "c"),
                      images=str(photos), orders=1, keypoints=256, progress=False,
                      protocol="silk")
    assert res["protocol"]["name"] == "silk" and res["protocol"]["resolution"] == \
        "short side 480"
    tt = res["summary"]["images"]["teacher"]["tt"]
    assert {"auc@1", "auc@3", "auc@5", "mma@3"} <= set(tt) and "acc@1" not in tt
    from asymloc_jax.reporting.markdown import compare_report

    assert "protocol silk" in compare_report(res)


def test_evaluate_hpatches_under_the_xfeat_protocol_reports_mha_at_7(tmp_path, capsys):
    import json

    from skimage import data as skd

    from asymloc_jax import cli
    from asymloc_jax import evaluate as ecli
    from asymloc_jax.evaluation import sets
    from tests.conftest import require_xfeat_weights

    require_xfeat_weights()
    root = sets.write_synthetic(str(tmp_path / "seq"), [skd.camera() / 255.0], ["cam"],
                                    pairs_per_seq=2, size=(224, 288))
    out = tmp_path / "r.json"
    rc = cli.run(ecli.main, argv=["hpatches", "--protocol", "xfeat", "--query",
                                  "asymloc-xfeat-s50k", "--data", root, "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "acc@7=" in printed and "acc@1=" not in printed
    res = json.load(open(out))
    assert res["protocol"] == "xfeat" and "acc@7" in res["overall"]
    assert res["overall"]["num_pairs"] == 2
