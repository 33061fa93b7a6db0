"""extract / match CLIs checked with an independent reader written from hloc's format
description (docs/ecosystem.md 1.1-1.2), including hloc's reversed-pair lookup."""

import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest

from asymloc_jax import data
from conftest import require_xfeat_weights


def _get_keypoints(path, name):  # hloc utils/io.get_keypoints, re-stated
    with h5py.File(path, "r") as f:
        return f[name]["keypoints"].__array__()


def _find_pair(f, n0, n1):  # hloc utils/io.find_pair, re-stated from its description
    def key(a, b, sep="/"):
        return sep.join((a.replace("/", "-"), b.replace("/", "-")))
    if key(n0, n1) in f:
        return key(n0, n1), False
    if key(n1, n0) in f:
        return key(n1, n0), True
    for sep in ("_",):
        if key(n0, n1, sep) in f:
            return key(n0, n1, sep), False
    raise ValueError(f"pair {n0} {n1} not found")


def _get_matches(path, n0, n1):  # hloc utils/io.get_matches, re-stated
    with h5py.File(path, "r") as f:
        k, rev = _find_pair(f, n0, n1)
        m = f[k]["matches0"].__array__()
        s = f[k]["matching_scores0"].__array__()
    idx = np.where(m != -1)[0]
    matches = np.stack([idx, m[idx]], -1)
    if rev:
        matches = np.flip(matches, -1)
    return matches, s[idx]


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgs")
    (d / "db").mkdir()
    (d / "query").mkdir()
    img = data.to_gray(data.builtin_image("astronaut"))
    crop = (img[100:292, 100:356] * 255).astype(np.uint8)
    cv2.imwrite(str(d / "db" / "a.png"), crop)
    H = np.array([[1.02, 0.03, 3.0], [-0.02, 0.99, 2.0], [0, 0, 1.0]])
    cv2.imwrite(str(d / "query" / "q.png"), cv2.warpPerspective(crop, H, (256, 192)))
    cv2.imwrite(str(d / "db" / "big.png"), cv2.resize(crop, (512, 384)))
    return d, H


def test_extract_and_match_files_read_back_like_hloc(image_dir, tmp_path):
    require_xfeat_weights()
    d, H = image_dir
    feats = tmp_path / "f.h5"
    cmd = [sys.executable, "-m", "asymloc_jax.extract", "--model", "xfeat", "--images", str(d),
           "--out", str(feats), "--max-keypoints", "512", "--resize-max", "300"]
    r = subprocess.run(cmd, check=True, capture_output=True, text=True)
    assert "written 3, skipped 0" in r.stdout
    with h5py.File(feats, "r") as f:
        g = f["db/a.png"]
        assert g["keypoints"].dtype == np.float32 and g["keypoints"].shape[1] == 2
        assert g["descriptors"].shape[0] == 64  # D x N
        assert g["image_size"].dtype == np.int64 and list(g["image_size"][()]) == [256, 192]
        np.testing.assert_allclose(np.linalg.norm(g["descriptors"][()], axis=0), 1, atol=1e-4)
        big = f["db/big.png"]
        assert list(big["image_size"][()]) == [512, 384]
        assert big["keypoints"][()][:, 0].max() > 300  # original resolution, not resized
    r = subprocess.run(cmd, check=True, capture_output=True, text=True)
    assert "written 0, skipped 0; 3 already in" in r.stdout  # resume skips finished images
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("query/q.png db/a.png\n")
    out = tmp_path / "m.h5"
    subprocess.run([sys.executable, "-m", "asymloc_jax.match", "--pairs", str(pairs),
                    "--features", str(feats), "--features-ref", str(feats), "--out", str(out)],
                   check=True, capture_output=True)
    with h5py.File(out, "r") as f:
        assert "query-q.png" in f and "db-a.png" in f["query-q.png"]
        assert f["query-q.png/db-a.png/matches0"].dtype == np.int16
    m, s = _get_matches(out, "query/q.png", "db/a.png")
    mr, _ = _get_matches(out, "db/a.png", "query/q.png")  # reversed lookup flips columns
    np.testing.assert_array_equal(mr, m[:, ::-1])
    kq = _get_keypoints(feats, "query/q.png")
    kd = _get_keypoints(feats, "db/a.png")
    p = np.c_[kd[m[:, 1]], np.ones(len(m))] @ H.T
    err = np.linalg.norm(p[:, :2] / p[:, 2:] - kq[m[:, 0]], axis=1)
    assert len(m) > 100 and np.mean(err < 3) > 0.6 and s.dtype == np.float16
