"""OpenCV 5's own XFeat detector running our exports (deploy/opencv.py, export --format
opencv) against the JAX extractor on real images."""

import numpy as np
import pytest

from tests.conftest import require_shared, require_xfeat_weights


def _need_onnx_extra():
    pytest.importorskip("jax2onnx", reason="the ONNX extra (requirements-onnx.txt)")
    import cv2

    if not hasattr(cv2, "XFeat_create"):
        pytest.skip("needs OpenCV >= 5.1 (cv2.XFeat_create)")


def test_cv2_xfeat_with_the_exported_teacher_agrees_with_the_jax_teacher(tmp_path):
    """Tolerance: OpenCV samples the descriptors bilinearly (XFeat: bicubic) and
    interpolates the reliability its own way, so scores differ by about 0.01 and the
    top-2048 cut moves by a few keypoints: measured on boat, churchill and wormhole
    (2026-12-24), 89-92% of the keypoints at the same pixel, descriptor cosine median
    0.98, 5th percentile 0.95-0.96. The bounds leave a margin for other CPUs."""
    import asymloc_jax
    from asymloc_jax import data
    from asymloc_jax.deploy.opencv import OpenCVXFeat

    _need_onnx_extra()
    require_xfeat_weights()
    boat = require_shared("data", "boat", "img1.pgm")
    im = data.read_image(boat)
    o = OpenCVXFeat("xfeat", str(tmp_path)).extract(im, 2048)
    j = asymloc_jax.load_extractor("xfeat", subpixel=False).extract(im, 2048)
    assert o["keypoints"].shape == (2048, 2) and o["descriptors"].shape == (2048, 64)
    assert np.allclose(np.linalg.norm(o["descriptors"], axis=1), 1, atol=1e-5)
    d = np.sqrt(((o["keypoints"][:, None] - j["keypoints"][None]) ** 2).sum(-1))
    nearest, dist = d.argmin(1), d.min(1)
    same = dist <= 0.5
    assert same.mean() >= 0.85
    cos = np.sum(o["descriptors"][same] * j["descriptors"][nearest[same]], 1)
    assert np.median(cos) >= 0.97 and np.percentile(cos, 5) >= 0.93
    dscore = np.abs(o["keypoint_scores"][same] - j["keypoint_scores"][nearest[same]])
    assert np.median(dscore) <= 0.02


def test_export_opencv_writes_the_three_named_outputs_and_refuses_other_families(
        tmp_path, capsys):
    import onnx

    from asymloc_jax import cli
    from asymloc_jax.deploy import export

    _need_onnx_extra()
    require_xfeat_weights()
    out = tmp_path / "s.onnx"
    rc = cli.run(export.main, argv=["--model", "asymloc-xfeat-s50k", "--format", "opencv",
                                    "--size", "96x128", "--out", str(out)])
    assert rc == 0 and "cv2.XFeat_create" in capsys.readouterr().out
    m = onnx.load(str(out))
    assert [o.name for o in m.graph.output] == list(export.OPENCV_OUTPUTS)
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 1, 96, 128]
    rc = cli.run(export.main, argv=["--model", "silk-s5k", "--format", "opencv",
                                    "--size", "96x128", "--out", str(tmp_path / "x.onnx")])
    assert rc == 2 and "XFeat-family" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_compare_runtime_opencv_refuses_options_it_cannot_honour():
    from asymloc_jax.cli import BadInput
    from asymloc_jax.evaluation import compare

    s = compare.parse_model("a=asymloc-xfeat-s170k:runtime=opencv:keypoints=1024")
    assert s.runtime == "opencv" and s.keypoints == 1024
    with pytest.raises(BadInput, match="subpixel"):
        compare.parse_model("a=asymloc-xfeat-s170k:runtime=opencv:subpixel=1")
    with pytest.raises(BadInput, match="runtime must be one of"):
        compare.parse_model("a=asymloc-xfeat-s170k:runtime=tflite")


def test_the_documented_python_lines_localise_a_real_query(tmp_path, monkeypatch):
    """docs/opencv.md's Python block, run as written on the boat pair (the map image 1,
    the query image 2) with the teacher and the shipped student exported at 480x640:
    the homography it estimates is the ground truth's within a few pixels."""
    import os
    import re
    import shutil

    import cv2

    from asymloc_jax import cli
    from asymloc_jax.deploy import export
    from asymloc_jax.evaluation import scoring

    _need_onnx_extra()
    require_xfeat_weights()
    boat = require_shared("data", "boat")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "docs", "opencv.md")).read()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    for model, name in (("xfeat", "xfeat.onnx"), ("asymloc-xfeat-s170k", "student.onnx")):
        assert cli.run(export.main, argv=["--model", model, "--format", "opencv", "--size",
                                          "480x640", "--out", str(tmp_path / name)]) == 0
    shutil.copy(os.path.join(boat, "img1.pgm"), tmp_path / "map.png")
    shutil.copy(os.path.join(boat, "img2.pgm"), tmp_path / "query.png")
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(block, "docs/opencv.md", "exec"), ns)  # noqa: S102
    assert len(ns["matches"]) > 200
    # ground truth at the 640x480 the block resized to: H_1to2 maps map -> query pixels
    h, w = cv2.imread(os.path.join(boat, "img1.pgm"), 0).shape
    S = np.diag([640 / w, 480 / h, 1.0])
    H_gt = np.loadtxt(os.path.join(boat, "H1to2p"))
    H_q_to_d = S @ np.linalg.inv(H_gt) @ np.linalg.inv(S)
    err = scoring.corner_error(ns["H"], H_q_to_d, 640, 480)
    assert err < 5.0
