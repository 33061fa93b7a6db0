"""evaluation/diagnose.py against hand-computed cases: agreement and fidelity of a model
equal to the teacher are 1, a copy whose keypoints sit 2 px off scores 0 within 1 px and
1 within 3 px, descriptors negated score cosine -1."""

import numpy as np
import pytest

from asymloc_jax.evaluation import diagnose as D
from tests.conftest import require_shared, require_xfeat_weights


def test_detector_agreement_counts_teacher_keypoints_with_a_model_keypoint_nearby():
    t = np.array([[10.0, 10.0], [20.0, 20.0], [40.0, 5.0]])
    s = np.array([[11.0, 10.0], [22.0, 20.0], [100.0, 100.0]])
    # distances 1, 2, sqrt(60^2 + 95^2): within 1 px one of three, within 3 px two
    assert D.detector_agreement(t, s) == pytest.approx({"det@1": 1 / 3, "det@3": 2 / 3})
    assert D.detector_agreement(t, t) == {"det@1": 1.0, "det@3": 1.0}
    assert D.detector_agreement(t, np.zeros((0, 2)))["det@3"] == 0.0


def test_cell_argmax_agreement_over_the_cells_of_teacher_keypoints():
    t = np.zeros((2, 3, 65))
    s = np.zeros((2, 3, 65))
    t[0, 0, 9] = t[1, 2, 20] = 5.0  # cells (x0, y0) and (x2, y1)
    s[0, 0, 9] = 5.0  # the same pixel in the first cell
    s[1, 2, 21] = 5.0  # one pixel to the right in the second
    s[0, 1, 3] = 9.0  # a cell without a teacher keypoint does not count
    xy = np.array([[1, 1], [2 * 8 + 4, 8 + 2]])  # in-cell (1, 1) and (4, 2)
    assert D.cell_argmax_agreement(t, s, xy) == 0.5


def test_descriptor_fidelity_cosine_and_nearest_neighbour():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6, 8))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert D.descriptor_fidelity(d, d) == pytest.approx((1.0, 1.0))
    cos, nn = D.descriptor_fidelity(d, -d)
    assert cos == pytest.approx(-1.0) and nn == 0.0
    swapped = d[[1, 0, 2, 3, 4, 5]]  # two points exchange descriptors
    assert D.descriptor_fidelity(d, swapped)[1] == pytest.approx(4 / 6)


def test_nn_across_counts_only_points_with_a_teacher_keypoint_at_the_true_point():
    H = np.array([[1.0, 0, 5], [0, 1, 0], [0, 0, 1]])  # x + 5
    q_xy = np.array([[0.0, 0], [10, 0], [50, 50]])
    o_xy = np.array([[5.0, 0], [15, 1], [90, 90]])  # true points of the first two
    e = np.eye(3)
    # query 0 nearest to other 0 (right), query 1 nearest to other 2 (wrong), query 2's
    # true point (55, 50) has no teacher keypoint within 2 px: not counted
    q_desc = e[[0, 2, 1]]
    share, n = D.nn_across(q_desc, q_xy, e, o_xy, H)
    assert n == 2 and share == 0.5


class _Fake:
    """A _Net stand-in whose outputs are given arrays (the network is not run)."""

    def __init__(self, out, top_k=64):
        self.out, self.top_k = out, top_k

    def outputs(self, x):
        return self.out


def _outputs(dx, sign=1.0, h=8, w=12):
    """Cell logits with an isolated keypoint at in-cell (3 + dx, 3) of six cells spaced
    four apart (dustbin high elsewhere), reliability 1, fixed random descriptors."""
    logits = np.zeros((h, w, 65), np.float32)
    logits[..., 64] = 10.0
    for cy in (1, 5):
        for cx in (1, 5, 9):
            logits[cy, cx, 64] = 0.0
            logits[cy, cx, 3 * 8 + 3 + dx] = 10.0
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(h, w, 64)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    return {"cell_logits": logits, "reliability": np.ones((h, w), np.float32),
            "descriptors": sign * desc, "feats": sign * desc}


def _diag(student_out):
    img = np.zeros((64, 96), np.float32)
    t = _Fake(_outputs(0))
    rec, swaps = D.pair_diagnostics(t, _Fake(student_out), img, img, np.eye(3),
                                    db_first=True, orders=1, objs=None, seed=0,
                                    tt_cache={})
    return rec


def test_a_model_equal_to_the_teacher_agrees_everywhere():
    rec = _diag(_outputs(0))
    for k in ("det@1", "det@3", "cell_argmax", "cosine", "nn@0", "nn@2"):
        assert rec[k] == pytest.approx(1.0), k


def test_a_copy_shifted_by_two_pixels_scores_what_the_shift_predicts():
    rec = _diag(_outputs(2))
    assert rec["det@1"] == 0.0 and rec["det@3"] == 1.0 and rec["cell_argmax"] == 0.0
    # the descriptor maps are the teacher's, sampled at the teacher's keypoints
    assert rec["cosine"] == pytest.approx(1.0) and rec["nn@0"] == 1.0
    assert _diag(_outputs(0, sign=-1.0))["cosine"] == pytest.approx(-1.0)


def test_teacher_against_itself_on_a_real_pair_and_the_swap():
    """The teacher in the model's place: agreement 1, its swap rows equal tt, and each
    objective's model - teacher difference 0 (the teacher's own values)."""
    import asymloc_jax
    from asymloc_jax import data
    from asymloc_jax.evaluation import sets

    require_xfeat_weights()
    root = require_shared("data", "hpatches-sample")
    import cv2

    p = sets.planar_set("hpatches-sample", root).pairs[0]
    t = D._Net(asymloc_jax.load_extractor("xfeat"), 512)
    a = np.ascontiguousarray(data.read_image(p.path1)[200:456, 200:520])  # textured
    H = np.array([[0.98, 0.05, 6.0], [-0.04, 1.01, 3.0], [0.0, 0.0, 1.0]])
    b = cv2.warpPerspective(a, H, (320, 256), flags=cv2.INTER_LINEAR)
    cache = {}
    rec, swaps = D.pair_diagnostics(t, t, a, b, H, db_first=False, orders=1,
                                    objs=D._Objectives(), seed=0, tt_cache=cache)
    for k in ("det@1", "det@3", "cell_argmax", "cosine", "nn@0"):
        assert rec[k] == pytest.approx(1.0), k
    assert 0.5 < rec["nn@2"] == pytest.approx(cache["nn@2"])
    for name in D.SWAPS:
        assert swaps[name]["error"] == cache["tt"]["error"]
        assert swaps[name]["correct"] == cache["tt"]["correct"]
    for name in D.OBJECTIVES:
        assert rec[f"obj:{name}"] == pytest.approx(cache["obj"][f"obj:{name}"], rel=1e-5)
    # the anchored L_match and L_KD are zero for the teacher: what remains is the
    # detector distillation term, which CSD has too (the teacher's own entropy)
    assert cache["obj"]["obj:asymloc_anchored"] == pytest.approx(cache["obj"]["obj:csd"],
                                                                 rel=1e-5)


def test_cli_refuses_a_model_that_does_not_resolve(capsys):
    from asymloc_jax import cli
    from asymloc_jax import evaluate as ecli

    root = require_shared("data", "photos")
    rc = cli.run(ecli.main, prog="evaluate", argv=[
        "diagnose", "--models", "a=no-such-model", "--bench", "val",
        "--shared", root.rsplit("/data/", 1)[0]])
    assert rc == 2
    assert "no-such-model" in capsys.readouterr().err
