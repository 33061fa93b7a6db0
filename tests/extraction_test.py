import cv2
import jax.numpy as jnp
import numpy as np
import pytest

import asymloc_jax
from asymloc_jax import keypoints
from asymloc_jax.models import extractor as api
from asymloc_jax.deploy.opencv import CV2Feature2D


def _blob(h, w, x0, y0, sigma):
    ys, xs = np.mgrid[0:h, 0:w]
    return np.exp(-((xs - x0) ** 2 + (ys - y0) ** 2) / (2 * sigma ** 2)).astype(np.float32)


def _identity_dense(v, x):
    """A 'network' whose score map is the image itself (stride 1, offset 0)."""
    img = x[..., 0]
    desc = jnp.stack([img, 1 - img], axis=-1)
    return {"score": img, "conf": img, "logits": img, "desc": desc, "score_offset": 0.0,
            "desc_offset": 0.0, "desc_stride": 1.0}


@pytest.mark.parametrize("x0,y0", [(123.3, 77.8), (40.55, 150.2)])
def test_subpixel_blob_survives_resize_extract_and_scale_back(x0, y0):
    img = _blob(200, 300, x0, y0, sigma=6.0)
    ext = api.Extractor("silk-s5k", {}, resize=150, nms_radius=3, dense_fn=_identity_dense,
                        threshold=None)
    f = ext.extract(img, max_num_keypoints=1)
    assert f["image_size"].tolist() == [300, 200]
    np.testing.assert_allclose(f["keypoints"][0], [x0, y0], atol=0.1)


def test_compiled_shapes_stay_bounded_and_results_survive_the_reset(monkeypatch):
    # Blobs at known pixels in images of 4 sizes; with room for 2 compiled shapes the
    # extractor must drop its compilations (jax.clear_caches) and still find each blob.
    import jax

    cleared = []
    real = jax.clear_caches
    monkeypatch.setattr(api.jax, "clear_caches", lambda: (cleared.append(1), real())[1])
    ext = api.Extractor("silk-s5k", {}, nms_radius=3, dense_fn=_identity_dense,
                        threshold=None, max_compiled_shapes=2)
    sizes = [(40, 50), (44, 50), (40, 56), (48, 60), (40, 50)]
    for h, w in sizes:
        f = ext.extract(_blob(h, w, 20.3, 17.6, sigma=3.0), max_num_keypoints=1)
        np.testing.assert_allclose(f["keypoints"][0], [20.3, 17.6], atol=0.1)
        assert len(ext._shapes) <= 2
    # shapes 1, 2 fill the budget; 3 resets (-> {3}), 4 fits, 5 (= 1) resets again
    assert len(cleared) == 2
    with pytest.raises(ValueError, match="max_compiled_shapes"):
        api.Extractor("silk-s5k", {}, dense_fn=_identity_dense, max_compiled_shapes=0)


def test_topk_nms_border_and_masking():
    s = jnp.zeros((10, 12)).at[2, 3].set(0.9).at[2, 4].set(0.8).at[7, 8].set(0.5)
    xy, vals, mask = keypoints.detect(s, k=5, nms_radius=1, border=0, threshold=0.1)
    assert mask.tolist() == [True, True, False, False, False]
    assert xy[:2].tolist() == [[3, 2], [8, 7]]
    xy, vals, mask = keypoints.detect(s.at[5, 5].set(0.3), k=5, nms_radius=0, border=3,
                                      threshold=0.1)
    assert xy[mask].tolist() == [[5, 5]]  # (3, 2) and (8, 7) are within 3 px of the edge
    big = keypoints.detect(s, k=500, nms_radius=0)  # K larger than H*W
    assert big[2].sum() == 120 and big[0].shape == (500, 2)
    nan = keypoints.detect(s.at[0, 0].set(jnp.nan), k=3)
    assert [0, 0] not in np.asarray(nan[0])[np.asarray(nan[2])].tolist()


@pytest.fixture(scope="module")
def rnd():
    return api.load_extractor("silk-s5k", weights=None)


def test_bad_images_give_clear_errors(rnd):
    with pytest.raises(ValueError, match="HxW or HxWx3"):
        rnd.extract(np.zeros((2, 3, 4, 5), np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        rnd.extract(np.full((64, 64), np.nan, np.float32))
    with pytest.raises(ValueError, match="unsupported dtype"):
        rnd.extract(np.zeros((64, 64), np.complex64))
    with pytest.raises(ValueError, match="too small"):
        rnd.extract(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        rnd.extract(np.zeros((0, 10), np.uint8))
    with pytest.raises(ValueError, match="positive"):
        rnd.extract(np.zeros((64, 64), np.uint8), max_num_keypoints=0)


def test_output_contract_and_random_only_when_asked(rnd):
    rng = np.random.default_rng(0)
    img = (rng.uniform(0, 255, (60, 70, 3))).astype(np.uint8)
    f = rnd.extract(img, max_num_keypoints=20)
    assert f["keypoints"].shape == (20, 2) and f["keypoints"].dtype == np.float32
    assert f["descriptors"].shape == (20, 128)
    np.testing.assert_allclose(np.linalg.norm(f["descriptors"], axis=1), 1, atol=1e-5)
    assert f["image_size"].dtype == np.int64 and f["image_size"].tolist() == [70, 60]
    with pytest.raises(ValueError, match="weights=None"):
        api.load_extractor("silk-s5k")
    with pytest.raises(KeyError, match="neither a preset"):
        api.load_extractor("no-such-model")


def test_opencv_adapter_with_bfmatcher(rnd):
    rng = np.random.default_rng(1)
    img = (rng.uniform(0, 255, (64, 80))).astype(np.uint8)
    det = CV2Feature2D(rnd, max_num_keypoints=50)
    kps, desc = det.detectAndCompute(img, None)
    assert len(kps) == 50 and isinstance(kps[0], cv2.KeyPoint) and desc.dtype == np.float32
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(desc, desc)
    assert sorted(m.queryIdx for m in matches) == sorted(m.trainIdx for m in matches)
    assert len(matches) >= 45
    mask = np.zeros_like(img)
    mask[:, :40] = 1
    kps_m, _ = det.detectAndCompute(img, mask)
    assert all(k.pt[0] < 40.5 for k in kps_m)
    kp2, d2 = asymloc_jax.to_cv2(rnd.extract(img, 10))
    assert len(kp2) == 10 and d2.shape == (10, 128)


def test_subpixel_is_honoured_for_the_xfeat_family_not_ignored():
    """subpixel=True used to be silently ignored on the XFeat path (identical keypoints).
    Now it refines the same keypoint set: every refined keypoint lies within half a
    pixel (per axis) of an integer keypoint of the exact-parity path, and most move."""
    import asymloc_jax

    img = np.random.default_rng(5).uniform(0, 1, (96, 128)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    exact = asymloc_jax.load_extractor("asymloc-xfeat-s50k", max_num_keypoints=64,
                                       subpixel=False)
    fine = asymloc_jax.load_extractor("asymloc-xfeat-s50k", max_num_keypoints=64)
    assert fine.subpixel  # the XFeat family's default since 2026-12-18 (measured)
    k0 = exact.extract(img)["keypoints"]
    k1 = fine.extract(img)["keypoints"]
    np.testing.assert_array_equal(k0, np.round(k0))  # parity path: integer pixels
    assert len(k1) == len(k0) > 10
    d = np.abs(k1[:, None, :] - k0[None, :, :]).max(-1).min(1)  # Chebyshev to nearest
    assert np.all(d <= 0.5 + 1e-5)
    assert np.mean(np.abs(k1 - np.round(k1)).max(-1) > 1e-3) > 0.5


def _boat_like(seed=0, size=(120, 160)):
    """A textured test image: smoothed noise with a few bright blobs."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random(size).astype(np.float32), (0, 0), 2.0)
    return (255 * (img - img.min()) / np.ptp(img)).astype(np.uint8)


def test_multi_scale_map_is_the_union_of_scales_mapped_back_and_cut_by_score():
    img = _boat_like()
    ms = asymloc_jax.load_extractor("xfeat", max_num_keypoints=300, scales=(1.0, 0.5))
    got = ms.extract(img)
    # independently: each scale by hand (cv2 area resize), pixel-centre map-back, merge
    single = asymloc_jax.load_extractor("xfeat", max_num_keypoints=300)
    half = cv2.resize(img.astype(np.float32) / 255.0, (80, 60), interpolation=cv2.INTER_AREA)
    f1, f2 = single.extract(img), single.extract(half)
    kp2 = (f2["keypoints"] + 0.5) * 2.0 - 0.5
    kp = np.concatenate([f1["keypoints"], kp2])
    sc = np.concatenate([f1["keypoint_scores"], f2["keypoint_scores"]])
    de = np.concatenate([f1["descriptors"], f2["descriptors"]])
    order = np.argsort(-sc, kind="stable")[:300]
    np.testing.assert_allclose(got["keypoints"], kp[order], atol=1e-4)
    np.testing.assert_allclose(got["descriptors"], de[order], atol=1e-5)
    assert got["keypoints"].shape == (300, 2) and list(got["image_size"]) == [160, 120]
    # both scales contribute, and every keypoint lies inside the input image
    assert 0 < np.isin(got["keypoint_scores"], f2["keypoint_scores"]).sum() < 300
    assert got["keypoints"].min() >= -0.5 and (got["keypoints"] <= [159.5, 119.5]).all()


def test_rotated_views_map_back_to_input_pixels_exactly():
    """A map at rotations (0, 90): the 90-degree view is XFeat run on np.rot90(image);
    its keypoints, taken back by the independent formula (u, v) -> (W - 1 - v, u) for
    np.rot90's counter-clockwise turn, are the merged map's (score order, budget cut);
    and a 45-degree view (bilinear, on a larger canvas) keeps only keypoints inside the
    image, at least 4 px from its edge."""
    img = _boat_like(1)
    h, w = img.shape
    mv = asymloc_jax.load_extractor("xfeat", max_num_keypoints=300, rotations=(0, 90))
    got = mv.extract(img)
    single = asymloc_jax.load_extractor("xfeat", max_num_keypoints=300)
    f0, f90 = single.extract(img), single.extract(np.rot90(img).copy())
    uv = f90["keypoints"]
    back = np.stack([w - 1 - uv[:, 1], uv[:, 0]], 1)
    inside = ((back >= 4) & (back <= np.array([w - 1, h - 1]) - 4)).all(1)
    kp = np.concatenate([f0["keypoints"], back[inside]])
    sc = np.concatenate([f0["keypoint_scores"], f90["keypoint_scores"][inside]])
    order = np.argsort(-sc, kind="stable")[:300]
    np.testing.assert_allclose(got["keypoints"], kp[order], atol=1e-4)
    r45 = asymloc_jax.load_extractor("xfeat", max_num_keypoints=300, rotations=(45,))
    k45 = r45.extract(img)["keypoints"]
    assert len(k45) > 50
    assert (k45 >= 4 - 1e-3).all() and (k45 <= np.array([w - 1, h - 1]) - 4 + 1e-3).all()


def test_rotate_view_against_opencv_and_numpy():
    from asymloc_jax.models.extractor import check_rotations, rotate_view

    x = np.random.default_rng(0).random((30, 50)).astype(np.float32)
    for a in (90, 180, 270, -90):
        xr, back = rotate_view(x, a)
        np.testing.assert_array_equal(xr, np.rot90(x, (a // 90) % 4))
        v, u = np.mgrid[:xr.shape[0], :xr.shape[1]]
        p = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]) .T @ back.T
        np.testing.assert_array_equal(xr.ravel(), x[p[:, 1].round().astype(int),
                                                    p[:, 0].round().astype(int)])
    x = cv2.GaussianBlur(x, (0, 0), 3.0)  # smooth: bilinear twice ~ bilinear once
    xr, back = rotate_view(x, 30)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    assert xr.shape == (int(np.ceil(30 * c + 50 * s)), int(np.ceil(50 * c + 30 * s)))
    # the canvas centre holds the image centre; bilinear samples agree with cv2.remap
    p = np.array([[30.0, 25.0], [35.5, 22.25], [28.0, 31.5]])  # inside the rotated image
    src = np.c_[p, np.ones(3)] @ back.T
    assert ((src >= 2) & (src <= [47, 27])).all()
    ref = cv2.remap(x, src[:, :1].astype(np.float32), src[:, 1:].astype(np.float32),
                    cv2.INTER_LINEAR)[:, 0]
    got = cv2.remap(xr, p[:, :1].astype(np.float32), p[:, 1:].astype(np.float32),
                    cv2.INTER_LINEAR)[:, 0]
    np.testing.assert_allclose(got, ref, atol=5e-3)
    with pytest.raises(ValueError, match="repeated angle"):
        check_rotations((0, 360))
    with pytest.raises(ValueError, match="finite"):
        check_rotations((0, float("inf")))


@pytest.mark.parametrize("scales, message", [
    ((1.0, 0.0), "positive and finite"), ((1.0, float("nan")), "positive and finite"),
    ((), "empty"), ((1.0, 1.0), "repeated"), ("1,x", "list of numbers")])
def test_bad_scale_lists_are_refused_naming_the_value(scales, message):
    with pytest.raises(ValueError, match=message):
        asymloc_jax.load_extractor("xfeat", scales=scales)


def _greedy_cross_scale_reference(xy, scores, sid, r):
    """Brute force: all pairwise distances, kept list grown in score order."""
    kept = []
    for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
        if all(sid[j] == sid[i] or np.hypot(*(xy[i] - xy[j])) > r for j in kept):
            kept.append(i)
    return kept


def test_cross_scale_nms_hand_case_and_brute_force_reference():
    from asymloc_jax.models import multiscale

    # hand case, r = 2: B (scale 1) lies 1.5 px from A (scale 0, stronger) -> dropped;
    # C (scale 0) is 1 px from A but of the same scale -> kept; D (scale 1) is 2.5 px
    # from A and 1.5 px from C -> dropped by C; E (scale 1) is far -> kept
    xy = np.array([[10, 10], [11.5, 10], [10, 11], [10, 12.5], [30, 30]], np.float32)
    sc = np.array([0.9, 0.8, 0.7, 0.6, 0.5], np.float32)
    sid = np.array([0, 1, 0, 1, 1])
    assert multiscale.cross_scale_nms(xy, sc, sid, 2.0).tolist() == [0, 2, 4]
    assert multiscale.cross_scale_nms(xy, sc, sid, 0.0).tolist() == [0, 1, 2, 3, 4]
    rng = np.random.default_rng(0)
    for r in (1.0, 3.0, 7.5):
        xy = rng.uniform(0, 60, (400, 2))
        sc = rng.random(400)
        sid = rng.integers(0, 4, 400)
        assert multiscale.cross_scale_nms(xy, sc, sid, r).tolist() == \
            _greedy_cross_scale_reference(xy, sc, sid, r)


def test_multi_scale_merge_options_equal_budget_and_suppression():
    from asymloc_jax.models import multiscale

    img = _boat_like(1)
    single = asymloc_jax.load_extractor("xfeat", max_num_keypoints=150)
    half = cv2.resize(img.astype(np.float32) / 255.0, (80, 60), interpolation=cv2.INTER_AREA)
    # equal: 30 keypoints per scale, all kept (no suppression), whatever the scores
    got = asymloc_jax.load_extractor("xfeat", max_num_keypoints=60, scales=(1.0, 0.5),
                                     scale_budget="equal").extract(img)
    f1, f2 = single.extract(img, 30), single.extract(half, 30)
    assert len(f2["keypoints"]) == 30 and len(got["keypoints"]) == 60
    np.testing.assert_allclose(np.sort(got["keypoint_scores"]), np.sort(np.concatenate(
        [f1["keypoint_scores"], f2["keypoint_scores"]])), atol=1e-6)
    assert multiscale.per_scale_budgets(10, 3, "equal") == [4, 3, 3]
    assert multiscale.per_scale_budgets(10, 3, "score") == [10, 10, 10]
    # suppression at 3 px: no two kept keypoints of different scales within 3 px, and the
    # kept set is the brute-force greedy reference on the mapped-back union
    ms = asymloc_jax.load_extractor("xfeat", max_num_keypoints=150, scales=(1.0, 0.5),
                                    scale_nms=3.0)
    got = ms.extract(img)
    g1, g2 = single.extract(img), single.extract(half)
    kp = np.concatenate([g1["keypoints"], (g2["keypoints"] + 0.5) * 2.0 - 0.5])
    sc = np.concatenate([g1["keypoint_scores"], g2["keypoint_scores"]])
    sid = np.repeat([0, 1], [len(g1["keypoints"]), len(g2["keypoints"])])
    ref = _greedy_cross_scale_reference(kp, sc, sid, 3.0)[:150]
    np.testing.assert_allclose(got["keypoints"], kp[ref], atol=1e-4)
    assert len(ref) == 150 and len(_greedy_cross_scale_reference(kp, sc, sid, 3.0)) < len(kp)


@pytest.mark.parametrize("options, message", [
    ({"scale_budget": "quota"}, "scale_budget must be one of"),
    ({"scale_nms": -1.0}, "scale_nms must be finite and >= 0"),
    ({"scale_nms": "wide"}, "scale_nms must be a number")])
def test_bad_merge_options_are_refused_naming_them(options, message):
    with pytest.raises(ValueError, match=message):
        asymloc_jax.load_extractor("xfeat", scales=(1.0, 0.5), **options)
