import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from asymloc_jax import data
from asymloc_jax.evaluation import runner, scoring, stats
from asymloc_jax.evaluation import hpatches, sets
from conftest import require_shared, require_xfeat_weights


def _np_corner_error(H_est, H_gt, w, h):
    """Independent NumPy re-derivation: the mean over the (w-1, h-1) corners."""
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    a, b = c @ np.asarray(H_est, float).T, c @ np.asarray(H_gt, float).T
    return float(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).mean())


def _pair_eval(f0, f1, H, size, ransac_orders=1, seed=0):
    return runner.score_planar_features([f0], [f1], [H], [size], orders=ransac_orders,
                                        seed=seed)[0]


def test_corner_error_accuracy_and_auc_hand_cases():
    H = np.eye(3)
    T = np.array([[1, 0, 2.0], [0, 1, 0], [0, 0, 1]])
    assert scoring.corner_error(T, H, 10, 10) == pytest.approx(2.0)
    assert scoring.corner_error(None, H, 10, 10) == np.inf
    s = stats.homography_summary([0.5, 2.0, 4.0, np.inf])
    assert s["acc@1"] == 0.25 and s["acc@3"] == 0.5 and s["acc@5"] == 0.75
    # errors uniform on [0, 1] (many pairs): recall(e) = e -> AUC@1 = 0.5
    e = np.linspace(0, 1, 10001)[1:]
    assert stats.error_auc(e, [1])[1] == pytest.approx(0.5, abs=1e-3)
    # all perfect -> AUC 1; failures stay in the denominator
    assert stats.error_auc([0.0, 0.0], [3])[3] == pytest.approx(1.0)
    assert stats.error_auc([0.0, np.inf], [3])[3] == pytest.approx(0.5)
    assert scoring.estimate_homography(np.zeros((3, 2)), np.zeros((3, 2)),
                                          np.array([[0, 0], [1, 1], [2, 2]])) is None


def test_correct_matches_and_mma_hand_cases():
    # H_gt: x + 10, y * 2. Match 0 lands exactly; match 1 is 2.9 px off (counts);
    # match 2 is 3.1 px off (does not); match 3's image-1 point is 5 px off.
    H = np.array([[1, 0, 10.0], [0, 2, 0], [0, 0, 1]])
    k0 = np.array([[0, 0], [1, 1], [2, 2], [3, 3]], np.float32)
    k1 = np.array([[10, 0], [11, 4.9], [12 + 3.1, 4], [13, 11]], np.float32)
    pairs = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
    assert scoring.correct_matches(k0, k1, pairs, H) == 2
    import cv2  # warp_points against OpenCV on a projective H
    Hp = np.array([[1.1, 0.2, 3.0], [-0.1, 0.9, 5.0], [1e-3, 2e-3, 1.0]])
    ref = cv2.perspectiveTransform(k1[None].astype(np.float64), Hp)[0]
    np.testing.assert_allclose(scoring.warp(Hp, k1), ref, rtol=1e-9)
    assert scoring.correct_matches(k0, k1, pairs[:1], H, threshold=0.5) == 1
    assert scoring.correct_matches(k0, k1, pairs[:0], H) == 0
    s = stats.matching_summary([{"matches": 4, "correct": 2},
                                     {"matches": 0, "correct": 0},
                                     {"matches": 10, "correct": 10}])
    assert s["mma@3"] == pytest.approx((0.5 + 0 + 1) / 3)
    assert s["correct@3"] == pytest.approx(4.0)
    assert s["matches"] == pytest.approx(14 / 3)
    # per-pair MMA 0.5, 0, 1: sample sd 0.5, so s.e. 0.5 / sqrt(3)
    assert s["mma@3_se"] == pytest.approx(0.5 / 3 ** 0.5)
    assert stats.matching_summary([{"matches": 2, "correct": 1}])["mma@3_se"] == 0.0


def test_per_pair_values_and_paired_difference_hand_cases():
    recs = [{"error": 0.5, "matches": 4, "correct": 2}, {"error": 4.0, "matches": 0, "correct": 0},
            {"error": np.inf, "matches": 10, "correct": 1}, {"error": 3.0, "matches": 5, "correct": 5}]
    np.testing.assert_array_equal(stats.values(recs, "acc@3"), [1, 0, 0, 1])
    np.testing.assert_array_equal(stats.values(recs, "acc@5"), [1, 1, 0, 1])
    np.testing.assert_allclose(stats.values(recs, "mma@3"), [0.5, 0, 0.1, 1])
    # AUC@5 shares: 1 - 0.5 / 5, 1 - 4 / 5, 0 (inf), 1 - 3 / 5
    np.testing.assert_allclose(stats.values(recs, "auc@5"), [0.9, 0.2, 0, 0.4])
    with pytest.raises(ValueError, match="unknown per-pair metric 'pck@3'"):
        stats.values(recs, "pck@3")
    # the mean share is the area under the step recall curve: within 1 / (2N) of the
    # trapezoid AUC (error_auc) on random errors
    e = np.random.default_rng(0).exponential(3.0, 200)
    share = stats.values([{"error": x} for x in e], "auc@5").mean()
    assert abs(share - stats.error_auc(e, [5])[5]) <= 1 / (2 * len(e))
    # differences 1, 0, 0, 1: mean 0.5, sample sd sqrt(1 / 3), s.e. sqrt(1 / 3) / 2
    d = stats.paired_difference([1, 0, 1, 1], [0, 0, 1, 0])
    assert d["diff"] == 0.5 and d["se"] == pytest.approx((1 / 3) ** 0.5 / 2)
    assert (d["a_better"], d["b_better"], d["n"]) == (2, 0, 4)
    # a shared per-pair offset cancels: the paired s.e. is 0 where the unpaired is not
    assert stats.paired_difference([0.9, 0.1, 0.5], [0.8, 0.0, 0.4])["se"] == \
        pytest.approx(0.0, abs=1e-12)
    assert stats.paired_difference([0.3], [0.1])["se"] == 0.0
    with pytest.raises(ValueError, match="same pairs"):
        stats.paired_difference([1, 0], [1, 0, 1])


def test_synthetic_hpatches_through_loader_and_cli(tmp_path):
    require_xfeat_weights()
    imgs, names = data.builtin_images("heldout")
    root = sets.write_synthetic(str(tmp_path / "hp"), imgs[:2], names[:2],
                                    pairs_per_seq=2, size=(240, 320))
    pairs = sets.list_pairs(root)
    assert len(pairs) == 4
    from asymloc_jax.evaluation import protocols

    i1, S = protocols.resizer(hpatches.RESIZES["short480"])(data.read_image(pairs[0][2]))
    assert i1.shape == (480, 640) and S[0, 0] == S[1, 1] == 2.0
    out = tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "asymloc_jax.evaluate", "hpatches", "--query",
                    "xfeat", "--db", "xfeat", "--data", root, "--out", str(out),
                    "--max-keypoints", "1024"], check=True, capture_output=True)
    r = json.load(open(out))
    assert r["overall"]["num_pairs"] == 4 and "v" in r
    # the real model finds real matches (a broken loader or convention gives errors of
    # tens of pixels or inf; RANSAC's exact outcome on 4 pairs moves with float rounding)
    assert min(p["error"] for p in r["pairs"]) < 10.0
    os.remove(os.path.join(root, "v_" + names[0], "2.png"))
    with pytest.raises(FileNotFoundError, match="image 2 is missing"):
        sets.list_pairs(root)


def test_boat_pair_in_hpatches_layout(tmp_path):
    require_xfeat_weights()
    d = require_shared("data", "boat")
    seq = tmp_path / "hp" / "v_boat"
    seq.mkdir(parents=True)
    shutil.copy(f"{d}/img1.pgm", seq / "1.pgm")
    shutil.copy(f"{d}/img2.pgm", seq / "2.pgm")
    shutil.copy(f"{d}/H1to2p", seq / "H_1_2")
    import asymloc_jax
    from asymloc_jax.evaluation.hpatches import evaluate as hpatches_eval

    x = asymloc_jax.load_extractor("xfeat")
    r = hpatches_eval(x, x, str(tmp_path / "hp"), resize="none", progress=False)
    assert r["pairs"][0]["error"] < 1.0


def test_seed_group_difference_hand_case():
    # a's seeds [1 0 1] and [1 1 1] -> per-pair means [1 .5 1]; b's [0 0 1], [1 0 0] ->
    # [.5 0 .5]: differences .5 everywhere (s.e. 0); seed 0: [1 0 0] -> 1/3, seed 1:
    # [0 1 1] -> 2/3; a's overall means 2/3 and 1 -> sd sqrt(1/18), spread 1/6
    g = stats.seed_group_difference([[1, 0, 1], [1, 1, 1]], [[0, 0, 1], [1, 0, 0]])
    assert g["diff"] == pytest.approx(0.5) and g["se"] == pytest.approx(0.0, abs=1e-12)
    assert g["per_seed"] == pytest.approx([1 / 3, 2 / 3]) and g["consistent"]
    assert g["a_spread"] == pytest.approx(1 / 6) and g["b_spread"] == 0.0 and g["n"] == 3
    # a seed that goes the other way makes the groups' order inconsistent
    g = stats.seed_group_difference([[1, 1, 1], [0, 0, 0]], [[0, 0, 0], [0, 1, 0]])
    assert g["per_seed"] == pytest.approx([1.0, -1 / 3]) and not g["consistent"]
    assert not stats.seed_group_difference([[1, 0]], [[1, 0]])["consistent"]  # a tie
    with pytest.raises(ValueError, match="same pairs"):
        stats.seed_group_difference([[1, 0]], [[1, 0, 1]])


class _Recorder:
    """A stand-in extractor: k random unit descriptors at random pixels, recording each
    call's keypoint budget."""

    def __init__(self):
        self.budgets = []

    def extract(self, image, k):
        self.budgets.append(k)
        rng = np.random.default_rng(len(self.budgets))
        h, w = image.shape[:2]
        d = rng.normal(size=(k, 8)).astype(np.float32)
        return {"keypoints": rng.uniform(0, [w - 1, h - 1], (k, 2)).astype(np.float32),
                "descriptors": d / np.linalg.norm(d, axis=1, keepdims=True)}


def test_hpatches_eval_gives_the_map_side_its_own_keypoint_budget(tmp_path):
    from asymloc_jax.evaluation.hpatches import evaluate as hpatches_eval

    imgs, names = data.builtin_images("heldout")
    root = sets.write_synthetic(str(tmp_path / "hp"), imgs[:1], names[:1],
                                    pairs_per_seq=3, size=(96, 128))
    q, d = _Recorder(), _Recorder()
    r = hpatches_eval(q, d, root, resize="none", max_keypoints=64, db_keypoints=256,
                      progress=False)
    # every pair: one query image at 64, one map image at 256, whichever side is which
    assert len(r["pairs"]) == 3 and q.budgets == [64] * 3 and d.budgets == [256] * 3
    q, d = _Recorder(), _Recorder()
    hpatches_eval(q, d, root, resize="none", max_keypoints=64, progress=False)
    assert q.budgets == d.budgets == [64] * 3  # the default: the same budget
    with pytest.raises(ValueError, match="db_keypoints must be a positive integer"):
        hpatches_eval(q, d, root, resize="none", db_keypoints=0, progress=False)


def _outlier_matches(seed=0, n=300, inliers=0.4, noise=1.2):
    """Features whose MNN matches are the identity: a share `inliers` of image 0's
    points map under H with Gaussian noise, the rest land anywhere in the image."""
    import cv2

    rng = np.random.default_rng(seed)
    H = np.array([[0.9, 0.05, 12.0], [-0.04, 1.05, -6.0], [2e-4, -1e-4, 1.0]])
    k0 = rng.uniform([0, 0], [319, 239], (n, 2))
    k1 = cv2.perspectiveTransform(k0[None], H)[0] + rng.normal(0, noise, (n, 2))
    out = rng.random(n) > inliers
    k1[out] = rng.uniform([0, 0], [319, 239], (out.sum(), 2))
    d = np.eye(n, dtype=np.float32)  # descriptor i matches only i: MNN = identity
    return {"keypoints": k0, "descriptors": d}, {"keypoints": k1, "descriptors": d}, H


def test_ransac_orders_average_opencv_over_seeded_orders_of_the_matches():
    import cv2

    f0, f1, H = _outlier_matches()
    r = _pair_eval(f0, f1, H, (320, 240), ransac_orders=5, seed=3)
    assert r["matches"] == 300 and len(r["errors"]) == 5
    # independent re-derivation: the given order, then default_rng(3)'s permutations
    rng = np.random.default_rng(3)
    orders = [np.arange(300)] + [rng.permutation(300) for _ in range(4)]
    ref = []
    for o in orders:
        Hh, _ = cv2.findHomography(f0["keypoints"][o], f1["keypoints"][o], cv2.RANSAC, 3.0)
        ref.append(_np_corner_error(Hh, H, 320, 240))
    np.testing.assert_allclose(r["errors"], ref, rtol=1e-12)
    assert r["error"] == r["errors"][0] == pytest.approx(ref[0], rel=1e-12)
    # OpenCV's RANSAC is deterministic for one order and differs between orders
    assert _pair_eval(f0, f1, H, (320, 240), ransac_orders=5, seed=3) == r
    assert len(set(np.round(ref, 9))) > 1
    # one order is the protocol's record: errors == [error]
    one = _pair_eval(f0, f1, H, (320, 240))
    assert one["errors"] == [one["error"]] and one["error"] == pytest.approx(ref[0], rel=1e-12)
    with pytest.raises(ValueError, match="ransac_orders must be a positive integer"):
        _pair_eval(f0, f1, H, (320, 240), ransac_orders=0)


def test_ransac_orders_metrics_are_means_over_orders_hand_case():
    recs = [{"error": 1.0, "errors": [1.0, 7.0], "matches": 4, "correct": 2},
            {"error": 3.0, "errors": [3.0, 3.0], "matches": 4, "correct": 4},
            {"error": np.inf, "errors": [np.inf, 0.0], "matches": 4, "correct": 1}]
    np.testing.assert_allclose(stats.values(recs, "acc@3"), [0.5, 1, 0.5])
    # AUC@5 shares: (0.8 + 0) / 2, (0.4 + 0.4) / 2, (0 + 1) / 2
    np.testing.assert_allclose(stats.values(recs, "auc@5"), [0.4, 0.4, 0.5])
    s = stats.homography_summary(stats.pair_errors(recs))
    assert s["num_pairs"] == 3 and s["acc@3"] == pytest.approx(4 / 6)
    assert s["acc@1"] == pytest.approx(2 / 6)
    # MMA does not involve RANSAC
    np.testing.assert_allclose(stats.values(recs, "mma@3"), [0.5, 1, 0.25])
    assert stats.pair_errors([{"error": 2.0}]).shape == (1, 1)
    with pytest.raises(ValueError, match="different ransac_orders"):
        stats.pair_errors(recs + [{"error": 1.0}])


def test_ransac_orders_shrink_the_paired_noise_of_one_feature_set_reordered():
    # the same matches in two orders: one RANSAC run per pair differs by sampling alone;
    # averaged over 8 orders the two agree far better (the noise the runner's orders remove;
    # independent orders would shrink the spread by 1 / sqrt(8) = 0.35)
    d1, d8 = [], []
    for seed in range(24):
        f0, f1, H = _outlier_matches(seed, n=150, inliers=0.5, noise=1.5)
        rev = {k: v[::-1] for k, v in f0.items()}, {k: v[::-1] for k, v in f1.items()}
        a = _pair_eval(f0, f1, H, (320, 240), ransac_orders=8)
        b = _pair_eval(*rev, H, (320, 240), ransac_orders=8, seed=1)
        auc = [stats.values([x], "auc@5")[0] for x in (a, b)]
        one = [max(0.0, 1 - x["error"] / 5) for x in (a, b)]
        d1.append(one[0] - one[1])
        d8.append(auc[0] - auc[1])
    assert np.std(d1) > 0.05  # one order: the sampling noise is there to remove
    assert np.std(d8) < 0.6 * np.std(d1)


def test_hpatches_eval_refuses_a_bad_ransac_orders_before_any_pair(tmp_path):
    from asymloc_jax.evaluation.hpatches import evaluate as hpatches_eval

    imgs, names = data.builtin_images("heldout")
    root = sets.write_synthetic(str(tmp_path / "hp"), imgs[:1], names[:1],
                                    pairs_per_seq=2, size=(96, 128))
    q = _Recorder()
    with pytest.raises(ValueError, match="ransac_orders must be a positive integer"):
        hpatches_eval(q, q, root, resize="none", ransac_orders=0, progress=False)
    assert q.budgets == []
    r = hpatches_eval(q, _Recorder(), root, resize="none", max_keypoints=64,
                      ransac_orders=3, progress=False)
    assert all(len(p["errors"]) == 3 and p["errors"][0] == p["error"] for p in r["pairs"])
