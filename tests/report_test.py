import json
import os

import numpy as np

from asymloc_jax.reporting import report
from conftest import require_shared, require_xfeat_weights


def _res(path, query, db, acc1, acc3, bench="hpatches"):
    s = ({"acc@1": acc1, "acc@3": acc3, "acc@5": acc3, "auc@1": 0, "auc@3": 0, "auc@5": 0,
          "num_pairs": 10} if bench == "hpatches" else
         {"auc@5": 0.1, "auc@10": acc1, "auc@20": acc3, "num_pairs": 5, "failures": 0})
    json.dump({"query": query, "db": db, "benchmark": bench, "overall": s}, open(path, "w"))
    return str(path)


def test_table_layout_and_pareto_png(tmp_path):
    files = [_res(tmp_path / "a.json", "xfeat-s50k", "xfeat", 0.3, 0.6),
             _res(tmp_path / "b.json", "xfeat-s50k", "xfeat-s50k", 0.2, 0.5),
             _res(tmp_path / "c.json", "xfeat", "xfeat", 0.5, 0.8),
             _res(tmp_path / "d.json", "xfeat-s50k", "xfeat", 0.2, 0.4, bench="pose")]
    rows = report.table_rows(files, latency={"xfeat-s50k": 22.8})
    assert len(rows) == 3
    asym = next(r for r in rows if r["asym"])
    assert asym["params_online"] == 48_054 and asym["params_offline"] == 657_910
    assert asym["hpatches_acc@3"] == 0.6 and asym["pose_auc@20"] == 40.0
    assert asym["cpu_ms_480x640"] == 22.8
    md = report.write_table(rows, str(tmp_path / "out"))
    assert "| method |" in md and "0.05M" in md and "0.66M" in md
    png = report.pareto_figure(rows, str(tmp_path / "p.png"))
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_figure5_panels_hand_computed(tmp_path):
    files = [_res(tmp_path / "a.json", "xfeat-s50k", "xfeat", 0.3, 0.6),
             _res(tmp_path / "b.json", "xfeat-s50k", "xfeat-s50k", 0.2, 0.5),
             _res(tmp_path / "c.json", "xfeat", "xfeat", 0.5, 0.8)]
    json.dump({"query": "xfeat-s50k", "db": "xfeat", "benchmark": "imc", "mAA": 0.25,
               "overall": {"mAA": 0.25}}, open(tmp_path / "i.json", "w"))
    rows = report.table_rows(files + [str(tmp_path / "i.json")])
    a = report.panel_points(rows, "hpatches_acc@3", "gmacs")
    assert [(round(x, 3), y) for x, y, _ in a[True]] == [(0.297, 0.6)]
    assert [(round(x, 3), y) for x, y, _ in a[False]] == [(0.297, 0.5), (1.311, 0.8)]
    b = report.panel_points(rows, "hpatches_acc@3", "per_gmac")
    assert [x for x, _, _ in b[False]] == [48_054, 657_910]
    np.testing.assert_allclose([y for _, y, _ in b[False]], [0.5 / 0.297, 0.8 / 1.311])
    d = report.panel_points(rows, "imc_mAA", "per_gmac")
    assert len(d[True]) == 1 and d[False] == []
    np.testing.assert_allclose(d[True][0][1], 0.25 / 0.297)
    png = report.pareto_figure(rows, str(tmp_path / "f5.png"))
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[:2] == (975, 1350)  # 9 x 6.5 in at 150 dpi


def test_match_figure_on_the_boat_pair(tmp_path):
    require_xfeat_weights()
    d = require_shared("data", "boat")
    import asymloc_jax
    from asymloc_jax import data

    t = asymloc_jax.load_extractor("xfeat")
    s = asymloc_jax.load_extractor("xfeat-s50k", weights=None)
    i0, i1 = data.read_image(f"{d}/img1.pgm"), data.read_image(f"{d}/img2.pgm")
    H = np.loadtxt(f"{d}/H1to2p")
    p = report.match_figure(i0, i1, H, t, s, str(tmp_path / "m.png"), max_keypoints=256)
    assert os.path.getsize(p) > 10_000
