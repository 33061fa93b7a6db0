"""The paired real-pair benchmark (evaluation/sets.py, runner.py, compare.py) against
hand-computed cases: exact features give zero error, a known keypoint shift gives its
corner error, a failed pose estimate counts as a miss; the whole `evaluate compare`
command on a tiny self-made `shared/data` tree (no ../shared needed); bad input
refused before any extraction."""

import json
import os

import cv2
import numpy as np
import pytest

from asymloc_jax import cli
from asymloc_jax import evaluate
from asymloc_jax.evaluation import compare, runner, scoring, sets, stats
from conftest import require_xfeat_weights

RNG = np.random.default_rng(0)


def _rigid(deg, tx, ty):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), tx], [np.sin(a), np.cos(a), ty], [0, 0, 1.0]])


class TableExtractor:
    """Features looked up by image content: image 1 of each pair has keypoints P and
    descriptors D, image k the points H P with the same descriptors; the images marked
    `query_shift` get their keypoints moved by that many pixels (a query model whose
    keypoints sit off by a known offset)."""

    def __init__(self, table, shift=(0.0, 0.0)):
        self.table, self.shift = table, np.asarray(shift, np.float32)

    def extract(self, image, k):
        f = self.table[image.tobytes()]
        return {"keypoints": f["keypoints"] + self.shift, "descriptors": f["descriptors"],
                "keypoint_scores": np.ones(len(f["keypoints"]), np.float32),
                "image_size": f["image_size"]}


def _planar_fixture(tmp_path, Hs, size=(60, 80)):
    """HPatches-layout sequence `seq` (images 1..n, H_1_k) and the lookup table."""
    d = tmp_path / "seq"
    d.mkdir()
    h, w = size
    P = np.stack(np.meshgrid(np.linspace(10, w - 10, 8), np.linspace(10, h - 10, 6)),
                 -1).reshape(-1, 2).astype(np.float32)
    D = RNG.normal(size=(len(P), 16)).astype(np.float32)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    table = {}
    for k, H in enumerate([np.eye(3)] + Hs, start=1):
        img = RNG.integers(0, 255, size, dtype=np.uint8)
        cv2.imwrite(str(d / f"{k}.png"), img)
        q = (np.c_[P, np.ones(len(P))] @ H.T)
        table[(img.astype(np.float32) / 255).tobytes()] = {
            "keypoints": (q[:, :2] / q[:, 2:]).astype(np.float32), "descriptors": D,
            "image_size": np.array([w, h])}
        if k > 1:
            np.savetxt(d / f"H_1_{k}", H)
    return table


def test_exact_features_give_zero_error_and_a_known_shift_its_corner_error(tmp_path):
    """Rigid ground truth, so a query whose keypoints are all off by s px gives RANSAC
    a homography off by s everywhere: corner error |s| = 2.5 px on every pair, whichever
    side the query takes. Hand-computed: acc@1 0, acc@3 1, acc@5 1, AUC@5 (per pair
    share) 1 - 2.5 / 5 = 0.5, MMA@3 1 (every match within 3 px); exact: error 0."""
    table = _planar_fixture(tmp_path, [_rigid(10, 3, -2), _rigid(-20, -4, 5),
                                       _rigid(5, 1, 1)])
    bset = sets.planar_set("tiny", str(tmp_path))
    assert [p.k for p in bset.pairs] == [2, 3, 4]
    exact = TableExtractor(table)
    off = TableExtractor(table, shift=(1.5, 2.0))  # |s| = 2.5 px
    tt = runner.run_set(exact, exact, bset, orders=3)
    st = runner.run_set(off, exact, bset, orders=3)
    assert all(len(r["errors"]) == 3 for r in tt)
    np.testing.assert_allclose([e for r in tt for e in r["errors"]], 0, atol=1e-3)
    np.testing.assert_allclose([e for r in st for e in r["errors"]], 2.5, atol=1e-3)
    s = stats.summary(st, "planar")
    assert (s["acc@1"], s["acc@3"], s["acc@5"], s["mma@3"]) == (0.0, 1.0, 1.0, 1.0)
    np.testing.assert_allclose(stats.values(st, "auc@5"), 0.5, atol=1e-3)
    d = stats.difference(st, tt, "auc@5")
    assert d["diff"] == pytest.approx(-0.5, abs=1e-3) and d["se"] == pytest.approx(0, abs=1e-3)
    assert d["b_better"] == 3
    # the assignment is the seeded draw, the same for every pairing
    assert [r["db_image"] for r in st] == [r["db_image"] for r in tt]
    assert [r["db_image"] == 1 for r in st] == runner.assignment(3, 0)


def test_pose_pairs_exact_and_a_failed_estimate_counts_as_a_miss():
    """Points of a synthetic scene seen by two cameras: exact matches give the ground
    truth pose (error < 0.1 deg); a pair with fewer than 5 matches fails (inf) and stays
    in: pose AUC@5 of [0, 0, inf] is 2/3 (hand-computed), failures 1/3."""
    X = RNG.uniform([-2, -2, 4], [2, 2, 8], size=(200, 3))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, -0.15, 0.01]))[0]
    t = np.array([0.8, 0.05, 0.1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t

    def project(Xc):
        p = Xc @ K.T
        return (p[:, :2] / p[:, 2:]).astype(np.float32)

    D = RNG.normal(size=(len(X), 32)).astype(np.float32)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    f0 = {"keypoints": project(X), "descriptors": D}
    f1 = {"keypoints": project(X @ R.T + t), "descriptors": D}
    good, few = scoring.score_pose([
        scoring.pose_estimate(f0, f1, K, K, T, orders=2, threshold=1.0),
        scoring.pose_estimate({k: v[:4] for k, v in f0.items()},
                              {k: v[:4] for k, v in f1.items()}, K, K, T, orders=2)])
    assert max(good["errors"]) < 0.1 and good["matches"] == 200
    assert few["errors"] == [np.inf, np.inf]
    recs = [{**good, "errors": [0.0, 0.0]}, {**good, "errors": [0.0, 0.0]}, few]
    s = stats.summary(recs, "pose")
    assert s["auc@5"] == pytest.approx(2 / 3) and s["failures"] == pytest.approx(1 / 3)
    np.testing.assert_allclose(stats.values(recs, "auc@10"), [1, 1, 0])


def test_pose_pairs_file_errors_name_the_file_and_line(tmp_path):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((8, 8), np.uint8))
    K = "500 0 4 0 500 4 0 0 1"
    T = "1 0 0 1 0 1 0 0 0 0 1 0 0 0 0 1"
    good = f"a.png a.png 0 0 {K} {K} {T}"
    cases = [("a.png a.png 0 0 1 2 3", "expected 38 fields"),
             (good.replace("500 0 4", "x 0 4", 1), "must be numbers"),
             (good.replace(T, "2 0 0 1 0 1 0 0 0 0 1 0 0 0 0 1"), "not a rigid transform"),
             (good.replace("0 0 1 ", "0 1 1 ", 1), "not an intrinsic matrix"),
             (good.replace("a.png a.png", "a.png nope.png"), "nope.png does not exist")]
    for i, (line, msg) in enumerate(cases):
        p = tmp_path / f"p{i}.txt"
        p.write_text(f"{good}\n{line}\n")
        with pytest.raises(cli.BadInput) as e:
            sets.read_pose_pairs(str(p), str(tmp_path))
        assert msg in str(e.value) and (f"{p}:2" in str(e.value)), str(e.value)


def _tiny_shared(root):
    """A shared/data tree of the layouts `--bench real` reads, with small images: one
    HPatches sequence, one Oxford-affine sequence, the boat pair, two Strecha pairs."""
    d = root / "data"
    tex = cv2.resize(RNG.integers(0, 255, (24, 32)).astype(np.uint8), (128, 96),
                     interpolation=cv2.INTER_CUBIC)
    for folder, seq, ext in (("hpatches-sample", "v_x", "pgm"), ("oxford-affine", "bark",
                                                                  "png")):
        s = d / folder / seq
        s.mkdir(parents=True)
        cv2.imwrite(str(s / f"1.{ext}"), tex)
        for k, H in ((2, _rigid(3, 2, 1)), (3, _rigid(-4, -1, 2))):
            cv2.imwrite(str(s / f"{k}.{ext}"), cv2.warpPerspective(tex, H, (128, 96)))
            np.savetxt(s / f"H_1_{k}", H)
    b = d / "boat"
    b.mkdir()
    cv2.imwrite(str(b / "img1.pgm"), tex)
    cv2.imwrite(str(b / "img2.pgm"), cv2.warpPerspective(tex, _rigid(2, 1, 1), (128, 96)))
    np.savetxt(b / "H1to2p", _rigid(2, 1, 1))
    for scene in ("sc", "sd"):
        st = d / "strecha" / scene
        st.mkdir(parents=True)
        for n in ("0000", "0001"):
            cv2.imwrite(str(st / f"{n}.jpg"), np.roll(tex, int(n) * 3, axis=1))
    K = "100 0 63.5 0 100 47.5 0 0 1"
    T = "1 0 0 0.1 0 1 0 0 0 0 1 0 0 0 0 1"
    (d / "strecha" / "pairs_with_gt.txt").write_text(
        f"sc/0000.jpg sc/0001.jpg 0 0 {K} {K} {T}\nsd/0000.jpg sd/0001.jpg 0 0 {K} {K} {T}\n")
    return root


def test_compare_end_to_end_on_a_tiny_real_layout_resumes_from_its_cache(tmp_path):
    """`evaluate compare --bench real` on the tiny tree: every set, the pooled planar
    group and each Strecha scene in the Markdown and JSON; the teacher against itself
    (`t=xfeat`) gives st = tt exactly; a second run extracts nothing (every feature
    from the disk cache) and gives the same numbers."""
    require_xfeat_weights()
    shared = _tiny_shared(tmp_path / "shared")
    out, cache = tmp_path / "res", tmp_path / "cache"
    args = ["compare", "--bench", "real", "--shared", str(shared), "--cache", str(cache),
            "--models", "t=xfeat", "s=asymloc-xfeat-s50k", "--baseline", "t",
            "--keypoints", "256", "--ransac-orders", "2", "--pose-orders", "1",
            "--out", str(out), "--no-progress"]
    assert evaluate.main(args) == 0
    res = json.load(open(f"{out}.json"))
    md = open(f"{out}.md").read()
    assert set(res["sets"]) == {"hpatches-sample", "oxford-affine", "boat", "strecha"}
    for g in ("real planar, pooled", "strecha", "strecha sc", "oxford-affine"):
        assert g in res["summary"] and f"## {g} (" in md
    pooled = res["summary"]["real planar, pooled"]
    assert pooled["teacher"]["tt"]["num_pairs"] == 5
    assert pooled["t"]["st"] == pooled["teacher"]["tt"]  # the same features, the same pairs
    assert res["paired"]["strecha"]["s"]["vs_baseline"]["auc@10"]["n"] == 2
    files = sorted(p for p in cache.rglob("*.npz"))
    assert files
    stamp = {p: p.stat().st_mtime_ns for p in files}
    assert evaluate.main(args) == 0
    again = json.load(open(f"{out}.json"))
    assert again["summary"] == res["summary"]
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")} == stamp


@pytest.mark.parametrize("models,msg", [
    (["a=no-such-model"], "--models a: 'no-such-model' does not resolve"),
    (["a=xfeat:map_scales=1,0"], "map_scales: scales must be positive"),
    (["a=xfeat:zoom=2"], "unknown option 'zoom=2'"),
    (["a=xfeat:keypoints=1.5"], "keypoints must be a positive integer"),
    (["a=xfeat", "a=xfeat"], "label(s) ['a'] given twice"),
    (["axfeat"], "expected LABEL=MODEL"),
])
def test_compare_refuses_bad_models_before_any_extraction(tmp_path, capsys, models, msg):
    shared = _tiny_shared(tmp_path / "shared")
    cache = tmp_path / "cache"
    rc = cli.run(evaluate.main, ["compare", "--shared", str(shared), "--cache", str(cache),
                                 "--models", *models, "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not cache.exists() or not list(cache.rglob("*.npz"))


def test_compare_refuses_bad_benchmark_files_naming_them(tmp_path, capsys):
    """A malformed ground-truth homography, a pairs line with the wrong field count and a
    missing image are each refused, naming the file (and line), before extraction."""
    for damage, msg in (
            (lambda d: (d / "oxford-affine" / "bark" / "H_1_2").write_text("1 2 3\n"),
             "H_1_2 holds 3 numbers"),
            (lambda d: (d / "strecha" / "pairs_with_gt.txt").write_text("a b c\n"),
             "pairs_with_gt.txt:1: expected 38 fields"),
            (lambda d: os.remove(d / "boat" / "img2.pgm"), "img2.pgm does not exist")):
        shared = _tiny_shared(tmp_path / f"s{msg[:4]}")
        damage(shared / "data")
        cache = tmp_path / f"c{msg[:4]}"
        rc = cli.run(evaluate.main, ["compare", "--shared", str(shared), "--cache",
                                     str(cache), "--models", "a=xfeat", "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
        assert not cache.exists() or not list(cache.rglob("*.npz"))


def test_model_specs_parse_and_describe():
    s = compare.parse_model("ms=xfeat:map_scales=1,0.5:map_rotations=0,90:map_keypoints=4096")
    assert (s.label, s.model, s.map_scales, s.map_rotations, s.map_keypoints) == (
        "ms", "xfeat", (1.0, 0.5), (0.0, 90.0), 4096)
    assert s.describe() == "xfeat:map_scales=1,0.5:map_rotations=0,90:map_keypoints=4096"
    assert compare.parse_model("a=runs/x:subpixel=0").subpixel is False


def test_evaluate_subcommands_have_their_own_options(capsys):
    """`evaluate pose --help` lists pose's options only; another subcommand's flag is
    refused (exit 2), never ignored."""
    with pytest.raises(SystemExit):
        evaluate.main(["pose", "--help"])
    out = capsys.readouterr().out
    assert "--pairs" in out and "--manifest" not in out and "--resize" not in out
    with pytest.raises(SystemExit) as e:
        evaluate.main(["pose", "--data", ".", "--pairs", "p.txt", "--manifest", "m.json"])
    assert e.value.code == 2


def test_share_report_gives_st_and_ss_as_shares_of_tt(tmp_path):
    """The trainer's closing table (eval.report_val_pairs) on the first 3 val pairs: each
    share is st / tt (and ss / tt) of the same row's numbers, and the pair count is 3."""
    import re

    from asymloc_jax.evaluation import compare
    from tests.conftest import SHARED, require_shared, require_xfeat_weights

    require_xfeat_weights()
    require_shared("data", "photos", "MANIFEST.tsv")
    md = compare.share_report({"a": "asymloc-xfeat-s50k"}, shared=SHARED,
                              cache_dir=str(tmp_path), benches=(("val", 3),))
    rows = [r for r in md.splitlines() if r.startswith("| val (3)")]
    assert len(rows) == 2  # auc@5 and mma@3
    for r in rows:
        tt, st, st_pct, ss, ss_pct = re.search(
            r"\| ([\d.]+) \| ([\d.]+) \((\d+)% \+- \d+\) \| ([\d.]+) \((\d+)%\) \|", r).groups()
        if float(tt) > 0:
            assert abs(int(st_pct) - 100 * float(st) / float(tt)) <= 1
            assert abs(int(ss_pct) - 100 * float(ss) / float(tt)) <= 1


def test_seed_groups_pair_the_seed_means_hand_computed():
    """Per-pair AUC@5 (errors 0 / 2.5 / 5 px -> 1 / 0.5 / 0): a0 [1, .5], a1 [.5, .5],
    b0 [.5, 0], b1 [.5, .5]. Seed means a [.75, .5], b [.5, .25]: d = +0.25 on both
    pairs (s.e. 0); same-seed differences a0 - b0 = +0.5, a1 - b1 = 0: not consistent;
    a's seed-mean spread: means 0.75, 0.5 -> sd 0.177 / sqrt(2) = 0.125."""
    def recs(errors):
        return [{"seq": "s", "k": k, "db_image": 1, "errors": [e], "error": e,
                 "matches": 4, "correct": 2} for k, e in zip((2, 3), errors)]
    errs = {"a0": [0.0, 2.5], "a1": [2.5, 2.5], "b0": [2.5, 5.0], "b1": [2.5, 2.5]}
    res = {"sets": {"s": {"kind": "planar", "pairs": 2}}, "protocol": {},
           "records": {"tt": {"s": recs([0.0, 0.0])},
                       **{lb: {"st": {"s": recs(e)}} for lb, e in errs.items()}}}
    g = compare.seed_groups(res, {"a": ["a0", "a1"], "b": ["b0", "b1"]}, "b")
    d = g["a"]["s"]["auc@5"]
    assert d["diff"] == pytest.approx(0.25) and d["se"] == pytest.approx(0.0, abs=1e-12)
    assert d["per_seed"] == pytest.approx([0.5, 0.0]) and not d["consistent"]
    assert d["a_spread"] == pytest.approx(0.125) and "b" not in g
    with pytest.raises(cli.BadInput, match="not among"):
        compare.seed_groups(res, {"a": ["a0", "zz"], "b": ["b0"]}, "b")
    with pytest.raises(cli.BadInput, match="--group-baseline"):
        compare.seed_groups(res, {"a": ["a0"]}, "b")
