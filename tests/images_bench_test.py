"""`evaluate compare --bench val --images DIR`: the val protocol on a user's own photos."""

import cv2
import numpy as np

from asymloc_jax import cli
from asymloc_jax import evaluate as ecli
from tests.conftest import require_xfeat_weights


def _run(argv):
    return cli.run(ecli.main, prog="evaluate", argv=["compare"] + argv)


def test_an_empty_or_unreadable_folder_is_one_line_and_exit_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run(["--models", "a=asymloc-xfeat-s50k", "--bench", "val", "--images",
                 str(empty), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "no image files" in err and err.count("\n") == 1
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.jpg").write_bytes(b"not a jpeg")
    assert _run(["--models", "a=asymloc-xfeat-s50k", "--bench", "val", "--images",
                 str(bad), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "broken.jpg" in err and err.count("\n") == 1
    assert _run(["--models", "a=asymloc-xfeat-s50k", "--bench", "real", "--images",
                 str(bad), "--cache", str(tmp_path / "c")]) == 2
    assert "needs --bench val" in capsys.readouterr().err


def test_own_photos_give_one_val_pair_each(tmp_path, capsys):
    require_xfeat_weights()
    from skimage import data as skd

    photos = tmp_path / "photos"
    (photos / "sub").mkdir(parents=True)
    cv2.imwrite(str(photos / "a.png"), skd.camera())
    cv2.imwrite(str(photos / "sub" / "b.jpg"), cv2.cvtColor(skd.astronaut(),
                                                            cv2.COLOR_RGB2BGR))
    out = tmp_path / "res"
    assert _run(["--models", "a=asymloc-xfeat-s50k", "--bench", "val", "--images",
                 str(photos), "--cache", str(tmp_path / "c"), "--ransac-orders", "1",
                 "--keypoints", "256", "--no-progress", "--out", str(out)]) == 0
    import json

    res = json.load(open(str(out) + ".json"))
    assert res["sets"] == {"images": {"kind": "planar", "pairs": 2}}
    assert res["images"] == str(photos)
    recs = res["records"]["tt"]["images"]
    assert [r["seq"] for r in recs] == ["v_000_a", "v_001_b"]
    # the teacher on its own pairs: most matches correct under the known homography
    assert np.mean([r["correct"] / max(r["matches"], 1) for r in recs]) > 0.5
