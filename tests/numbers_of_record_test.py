"""The numbers of record are unchanged: the evaluation pipeline (sets, runner, jitted
scoring, statistics), run from scratch (a fresh feature cache, in a process with the
default XLA build, as a user runs it) on the first pairs of every real set and of val,
gives the committed records' values (results/val_gap/*_dtkp2x.json, written by earlier
code) for the teacher (tt) and the shipped student (st, ss).

Tolerance: the same pairs, assignment and keypoints; per pair the same MNN match counts
(within 1%) and, per set, each metric's mean within 0.01. On the machine the records
were made on the values agree to 1e-13 (the features are bit-identical); another CPU's
float rounding can move one RANSAC order of a pair, which 16 orders average down. A
change of protocol (resize, coordinate convention, keypoint budget, assignment, corner
convention) moves the match counts or the means by far more."""

import json
import os
import subprocess
import sys

import numpy as np

from asymloc_jax.evaluation import compare, stats
from conftest import require_shared, require_xfeat_weights

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = """
import json, sys
from asymloc_jax.evaluation import compare, sets
out = {}
for bench, n in (("real", 1), ("val", 8)):
    res = compare.run(compare.parse_models(["ship=asymloc-xfeat-s170k"]), bench,
                      shared=sets.default_shared(), cache_dir=sys.argv[1], max_pairs=n,
                      progress=False)
    out[bench] = compare.jsonable({"protocol": res["protocol"], "sets": res["sets"],
                                    "records": res["records"]})
json.dump(out, open(sys.argv[2], "w"))
"""


def test_numbers_of_record_are_unchanged(tmp_path):
    require_xfeat_weights()
    require_shared("data", "photos")
    require_shared("data", "strecha")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # the default build
    env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, env.get("PYTHONPATH")) if p)
    out = tmp_path / "new.json"
    subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "cache"), str(out)],
                   check=True, env=env, cwd=ROOT, timeout=900)
    with open(out) as f:
        new = {b: compare.from_json(r) for b, r in json.load(f).items()}
    checked = 0
    for bench in ("real", "val"):
        record = compare.load(os.path.join(ROOT, "results", "val_gap",
                                           f"{bench}_dtkp2x.json"))
        assert new[bench]["protocol"] == record["protocol"]
        for label, pairing in (("tt", None), ("ship", "st"), ("ship", "ss")):
            got = new[bench]["records"][label]
            ref = record["records"][label]
            if pairing:
                got, ref = got[pairing], ref[pairing]
            for name, recs in got.items():
                old = ref[name][:len(recs)]
                kind = new[bench]["sets"][name]["kind"]
                where = f"{bench} {label} {pairing} {name}"
                assert [stats.pair_key(r) for r in recs] == \
                    [stats.pair_key(r) for r in old], where
                np.testing.assert_allclose([r["matches"] for r in recs],
                                           [r["matches"] for r in old], rtol=0.01,
                                           err_msg=where)
                for m in (("auc@5", "acc@3", "mma@3") if kind == "planar" else ("auc@10",)):
                    assert abs(stats.values(recs, m).mean() - stats.values(old, m).mean()) \
                        <= 0.01, f"{where} {m}"
                checked += len(recs)
    # real: one pair of each planar set and of Strecha; val: 8 pairs; 3 pairings
    assert checked == 3 * (4 + 8)
