"""Compatibility diagnostics: where a query model's features part from the teacher's.

    python -m asymloc_jax.evaluate diagnose --models a=asymloc-xfeat-s170k \
        c=csd-xfeat-s170k --baseline c --bench val [--out results/diag]

For XFeat-family models against the XFeat teacher, on the planar pairs of a bench (`val`:
the 328 synthetic val pairs; `real`: the real planar pairs; pose pairs have no
homography and are not used). Every image is run at its size floored to a multiple of
32 (the extractors' preprocessing), keypoints are XFeat's (5x5 NMS above 0.05, top-K of
probability x reliability, integer pixels) mapped back to input pixels with the
package's pixel-centre convention. Per pair (the mean over its two images or its two
directions):

* **detector agreement:** `det@1`, `det@3`: the share of the teacher's keypoints with one
  of the model's within 1 / 3 px; `cell_argmax`: over the 8x8 cells that hold a teacher
  keypoint, the share where the model's most likely in-cell pixel (argmax of the 64
  in-cell logits) is the teacher's;
* **descriptor fidelity at the teacher's keypoints:** `cosine` of the model's descriptor
  to the teacher's at the same point; `nn@0`: the teacher descriptor nearest the model's
  (same image) is the same keypoint's; `nn@2`: across the pair, the nearest teacher
  descriptor of the other image lies within 2 px of the true point (over the keypoints
  whose true point has a teacher keypoint within 2 px); the teacher's own `nn@2` is the
  reference (its `nn@0` and `cosine` are 1 by definition);
* **the swap** (the protocol of `evaluate compare`: MNN, RANSAC 3 px over `orders`
  orders, the paired random map / query assignment): `st` the model's query against the
  teacher's map, `st_kpT` the model's descriptors at the teacher's keypoints, `st_descT`
  the teacher's descriptors at the model's keypoints, with `tt` beside them (acc@3,
  AUC@5, MMA@3). st_kpT near tt puts the gap in the keypoints, st_descT near tt in the
  descriptors;
* **objective values** (`obj:NAME`): each training objective of `OBJECTIVES` on the
  pair at the trainer's positions (512, seeded per pair), with the model in the
  student's place and with the teacher there (`teacher` row): an objective whose value
  for the model is below the teacher's does not have the teacher as its optimum.

Every value is a mean over pairs with its standard error; `--baseline` adds each model's
paired difference from the baseline model (and from the teacher where the teacher has a
value), pair by pair.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import ml_collections as mlc
import numpy as np

from asymloc_jax import data, objectives
from asymloc_jax.cli import BadInput
from asymloc_jax.evaluation import runner, scoring, sets, stats
from asymloc_jax.extraction import split_dense
from asymloc_jax.models import xfeat as xfeat_lib

DETECTOR = ("det@1", "det@3", "cell_argmax")
DESCRIPTOR = ("cosine", "nn@0", "nn@2")
SWAPS = ("st", "st_kpT", "st_descT")
SWAP_METRICS = ("acc@3", "auc@5", "mma@3")
# name -> loss-section overrides of the XFeat recipe's (experiments/xfeat.py, the
# repository's), with tau_desc = 0 as the shipped AsymLoc students were trained
XFEAT_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), "experiments", "xfeat.py")
OBJECTIVES = {
    "asymloc": {"method": "asymloc"},
    "asymloc_match": {"method": "asymloc", "use_kd": False, "cell_detector_weight": 0.0},
    "asymloc_anchored": {"method": "asymloc", "match_anchor": True},
    "csd": {"method": "csd"},
}


def loss_config(name):
    """The `loss` section that objective `name` is evaluated with."""
    from asymloc_jax.train import config_lib

    if not os.path.isfile(XFEAT_CONFIG):
        raise BadInput(f"the objective values need the XFeat recipe {XFEAT_CONFIG} "
                       "(run from a clone of the repository, or --no-objectives)")
    cfg = config_lib.recipe(XFEAT_CONFIG).loss
    cfg.tau_desc = 0.0
    for k, v in OBJECTIVES[name].items():
        cfg[k] = v
    return mlc.ConfigDict(cfg.to_dict())


# -- per-image pure parts (NumPy; hand-checked in tests/diagnose_test.py) ---------------

def _nearest_distance(a, b):
    """[N] distance from each point of a [N, 2] to its nearest in b [M, 2] (inf if M=0)."""
    if len(b) == 0:
        return np.full(len(a), np.inf)
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)


def detector_agreement(t_xy, s_xy, radii=(1, 3)):
    """{det@r: share of the teacher keypoints t_xy [N, 2] with a model keypoint of
    s_xy [M, 2] within r px} (NaN without teacher keypoints)."""
    d = _nearest_distance(np.asarray(t_xy, np.float64), np.asarray(s_xy, np.float64))
    return {f"det@{r}": float(np.mean(d <= r + 1e-6)) if len(d) else float("nan")
            for r in radii}


def cell_argmax_agreement(t_logits, s_logits, t_xy_net):
    """Share of the cells holding a teacher keypoint where the model's in-cell argmax is
    the teacher's. t_logits, s_logits: [h, w, 65] cell logits; t_xy_net: [N, 2] integer
    teacher keypoints in network-input pixels."""
    xy = np.asarray(t_xy_net, np.int64)
    if len(xy) == 0:
        return float("nan")
    cells = np.unique(xy // 8, axis=0)
    t = np.argmax(t_logits[cells[:, 1], cells[:, 0], :64], -1)
    s = np.argmax(s_logits[cells[:, 1], cells[:, 0], :64], -1)
    return float(np.mean(t == s))


def descriptor_fidelity(t_desc, s_desc):
    """(mean cosine, nn@0) of the model's descriptors s_desc [N, D] against the teacher's
    t_desc [N, D] at the same N points (both L2-normalised)."""
    if len(t_desc) == 0:
        return float("nan"), float("nan")
    cos = np.sum(t_desc * s_desc, -1)
    nn = np.argmax(s_desc @ t_desc.T, -1)
    return float(np.mean(cos)), float(np.mean(nn == np.arange(len(t_desc))))


def nn_across(q_desc, q_xy, t_desc_other, t_xy_other, H, radius=2.0):
    """(share, count): over the points q_xy [N, 2] whose true point H(q_xy) has a teacher
    keypoint of the other image within `radius`, the share whose nearest teacher
    descriptor there (t_desc_other [M, D] at t_xy_other [M, 2]) lies within `radius` of
    the true point."""
    if len(q_xy) == 0 or len(t_xy_other) == 0:
        return float("nan"), 0
    true = scoring.warp(H, q_xy)
    ok = _nearest_distance(true, t_xy_other) <= radius
    if not ok.any():
        return float("nan"), 0
    nn = np.argmax(q_desc[ok] @ t_desc_other.T, -1)
    hit = np.linalg.norm(t_xy_other[nn] - true[ok], axis=-1) <= radius
    return float(np.mean(hit)), int(ok.sum())


# -- networks ---------------------------------------------------------------------------

class _Net:
    """One XFeat-family extractor's per-image network outputs and sparse steps, jitted
    per image shape."""

    def __init__(self, ext, top_k):
        if ext.family.name != "xfeat":
            raise BadInput(f"diagnose compares XFeat-family models; {ext.name} is "
                           f"{ext.family.name}")
        self.ext, self.top_k = ext, top_k
        self._out = jax.jit(lambda v, x: jax.tree.map(lambda a: a[0],
                                                      ext.net.apply(v, x[None])))

    def outputs(self, x):
        return self._out(self.ext.variables, x)


@jax.jit
def _prep(img):
    return xfeat_lib.preprocess(img[..., None])[0]


def _sparse(det_out, desc_out, shape, top_k):
    xy, _, mask, d = xfeat_lib.sparse(det_out, desc_out, shape, top_k=top_k,
                                      threshold=0.05)
    return xy, mask, d


_sparse_jit = jax.jit(_sparse, static_argnums=(2, 3))


def _to_input(xy_net, r):
    return (np.asarray(xy_net, np.float32) + 0.5) * r - 0.5


def _feats(xy_in, desc, size):
    return {"keypoints": np.asarray(xy_in, np.float32),
            "descriptors": np.asarray(desc, np.float32),
            "image_size": np.array(size, np.int64)}


def _net_homography(H, ra, rb):
    """H (input pixels of A -> B) in network-input pixels: x_in = (x + 0.5) r - 0.5."""
    def S(r):  # network -> input
        return np.array([[r[0], 0, 0.5 * (r[0] - 1)], [0, r[1], 0.5 * (r[1] - 1)],
                         [0, 0, 1]])
    return np.linalg.inv(S(rb)) @ H @ S(ra)


def _valid_b(Hn, shape_a, shape_b):
    """[h, w] bool: pixels of B whose preimage under Hn lies inside A."""
    h, w = shape_b
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    back = scoring.warp(np.linalg.inv(Hn), pts)
    ha, wa = shape_a
    ok = (back[:, 0] >= 0) & (back[:, 0] <= wa - 1) & (back[:, 1] >= 0) & \
        (back[:, 1] <= ha - 1)
    return ok.reshape(h, w)


@dataclasses.dataclass
class _Objectives:
    """pair_loss of each objective, jitted per shape: the loss total for (teacher,
    model) dense views."""

    def __post_init__(self):
        from asymloc_jax.models import families

        self.family = families.FAMILIES["xfeat"]
        self.cfgs = {n: loss_config(n) for n in OBJECTIVES}
        self._fn = {}

    def dense(self, net, out):
        d = self.family.dense(net, jax.tree.map(lambda a: a[None], out))
        arr, consts = split_dense(d)
        return {**jax.tree.map(lambda a: a[0], arr), **consts}

    def values(self, seed, t_net, t_a, t_b, s_net, s_a, s_b, Hn, valid_b):
        td_a, td_b = self.dense(t_net, t_a), self.dense(t_net, t_b)
        sd_a, sd_b = self.dense(s_net, s_a), self.dense(s_net, s_b)
        key = jax.random.key(seed)
        out = {}
        for name, cfg in self.cfgs.items():
            v = objectives.pair_loss(key, td_a, td_b, sd_a, sd_b, jnp.asarray(Hn, jnp.float32),
                                     jnp.asarray(valid_b), cfg=cfg)
            out[f"obj:{name}"] = float(v["total"])
        return out


# -- the run ----------------------------------------------------------------------------

def pair_diagnostics(t, s, img_a, img_b, H, *, db_first, orders, objs, seed, tt_cache):
    """One pair's record for model net `s` against teacher net `t` (see the module
    docstring); tt_cache holds the teacher's per-pair values, computed once."""
    xa, xb = _prep(jnp.asarray(img_a, jnp.float32)), _prep(jnp.asarray(img_b, jnp.float32))
    sa, sb = tuple(xa.shape[:2]), tuple(xb.shape[:2])
    r_a = np.array([img_a.shape[1] / sa[1], img_a.shape[0] / sa[0]], np.float32)
    r_b = np.array([img_b.shape[1] / sb[1], img_b.shape[0] / sb[0]], np.float32)
    k = t.top_k
    to_a, to_b = t.outputs(xa), t.outputs(xb)
    so_a, so_b = s.outputs(xa), s.outputs(xb)
    views = {}
    for side, (tout, sout, shp, r) in {"a": (to_a, so_a, sa, r_a),
                                      "b": (to_b, so_b, sb, r_b)}.items():
        got = {}
        for name, (det, desc) in {"TT": (tout, tout), "SS": (sout, sout),
                                  "TS": (tout, sout), "ST": (sout, tout)}.items():
            xy, m, d = jax.device_get(_sparse_jit(det, desc, shp, k))
            got[name] = (xy[m], d[m])
        views[side] = got
    size_a = (img_a.shape[1], img_a.shape[0])
    rec = {}
    # detector and descriptor, per image, averaged over A and B
    per_img = []
    for side, tout, sout, r in (("a", to_a, so_a, r_a), ("b", to_b, so_b, r_b)):
        v = views[side]
        t_xy, t_d = v["TT"]
        s_xy = v["SS"][0]
        _, s_at_t = v["TS"]
        row = detector_agreement(_to_input(t_xy, r), _to_input(s_xy, r))
        row["cell_argmax"] = cell_argmax_agreement(np.asarray(tout["cell_logits"]),
                                                   np.asarray(sout["cell_logits"]), t_xy)
        row["cosine"], row["nn@0"] = descriptor_fidelity(t_d, s_at_t)
        per_img.append(row)
    for key in DETECTOR + ("cosine", "nn@0"):
        rec[key] = float(np.nanmean([p[key] for p in per_img]))
    # nn@2 across the pair, both directions (A -> B with H, B -> A with H^-1)
    Hinv = np.linalg.inv(H)
    ta_xy, tb_xy = (_to_input(views[s_]["TT"][0], r) for s_, r in (("a", r_a), ("b", r_b)))

    def across(desc_a_at_t, desc_b_at_t):
        hits, counts = [], []
        for q_desc, q_xy, o_desc, o_xy, HH in (
                (desc_a_at_t, ta_xy, views["b"]["TT"][1], tb_xy, H),
                (desc_b_at_t, tb_xy, views["a"]["TT"][1], ta_xy, Hinv)):
            h_, c_ = nn_across(q_desc, q_xy, o_desc, o_xy, HH)
            if c_:
                hits.append(h_ * c_)
                counts.append(c_)
        return float(sum(hits) / sum(counts)) if counts else float("nan")

    rec["nn@2"] = across(views["a"]["TS"][1], views["b"]["TS"][1])
    if "nn@2" not in tt_cache:
        tt_cache["nn@2"] = across(views["a"]["TT"][1], views["b"]["TT"][1])
    # the swap: the model's query against the teacher's map (paired assignment)
    def pairing(q_name):
        if db_first:  # image 1 (A) on the map side
            fa = _feats(ta_xy, views["a"]["TT"][1], size_a)
            q_xy, q_d = views["b"][q_name]
            fb = _feats(_to_input(q_xy, r_b), q_d, size_a)
        else:
            q_xy, q_d = views["a"][q_name]
            fa = _feats(_to_input(q_xy, r_a), q_d, size_a)
            fb = _feats(tb_xy, views["b"]["TT"][1], size_a)
        return runner.score_planar_features([fa], [fb], [H], [size_a], orders=orders)[0]

    swaps = {"st": pairing("SS"), "st_kpT": pairing("TS"), "st_descT": pairing("ST")}
    if "tt" not in tt_cache:
        tt_cache["tt"] = pairing("TT")
    # objectives, model and teacher in the student's place
    if objs is not None:
        Hn = _net_homography(H, r_a, r_b)
        vb = _valid_b(Hn, sa, sb)
        rec.update(objs.values(seed, t.ext.net, to_a, to_b, s.ext.net, so_a, so_b, Hn, vb))
        if "obj" not in tt_cache:
            tt_cache["obj"] = objs.values(seed, t.ext.net, to_a, to_b, t.ext.net, to_a,
                                          to_b, Hn, vb)
    return rec, swaps


def run(models, bench, *, shared, cache_dir, teacher="xfeat", keypoints=2048, orders=16,
        seed=0, baseline=None, with_objectives=True, progress=True):
    """models: {label: model name or workdir} -> the result dict (`markdown` renders
    it): per model and per pair the diagnostics, the swap records, and the teacher's
    reference values on the same pairs."""
    import asymloc_jax
    from tqdm import tqdm

    from asymloc_jax.evaluation import compare

    t0 = time.time()
    if baseline is not None and baseline not in models:
        raise BadInput(f"--baseline {baseline!r} is not one of the --models labels "
                       f"{sorted(models)}")
    if bench not in ("val", "real", "planar"):
        raise BadInput(f"diagnose runs on the planar pairs of --bench val or real, not "
                       f"{bench!r}")
    specs = [compare.ModelSpec(label, m) for label, m in models.items()]
    compare.check_models(specs, teacher)
    bsets = [b for b in sets.load("planar" if bench == "real" else bench, shared, cache_dir)
             if b.kind == "planar"]
    t = _Net(asymloc_jax.load_extractor(teacher), keypoints)
    objs = _Objectives() if with_objectives else None
    pairs = [(b.name, p, db) for b in bsets
             for p, db in zip(b.pairs, runner.assignment(len(b.pairs), seed))]
    images = {}

    def load(path):
        if path not in images:
            images[path] = data.read_image(path)
        return images[path]

    per_model, swaps, teacher_rec = {}, {}, []
    bar = tqdm(total=len(pairs) * len(models), desc=f"diagnose {bench}",
               disable=not progress, unit="pair")
    for i, (label, model) in enumerate(models.items()):
        s = _Net(asymloc_jax.load_extractor(model), keypoints)
        recs, sw = [], {n: [] for n in SWAPS}
        for j, (set_name, p, db_first) in enumerate(pairs):
            cache = teacher_rec[j] if i else {}
            rec, got = pair_diagnostics(t, s, load(p.path1), load(p.pathk), p.H,
                                        db_first=db_first, orders=orders, objs=objs,
                                        seed=seed * 100003 + j, tt_cache=cache)
            key = {"set": set_name, "seq": p.seq, "k": p.k, "db_image": 1 if db_first
                   else p.k}
            recs.append({**key, **rec})
            for n in SWAPS:
                sw[n].append({**key, **got[n]})
            if not i:
                teacher_rec.append(cache)
            bar.update(1)
        per_model[label], swaps[label] = recs, sw
    bar.close()
    tt = [{"set": r["set"], "seq": r["seq"], "k": r["k"], "db_image": r["db_image"],
           **c["tt"]} for r, c in zip(per_model[next(iter(models))], teacher_rec)]
    result = {"bench": bench, "protocol": {
        "keypoints": keypoints, "ransac_orders": orders, "assignment_seed": seed,
        "teacher": teacher, "resolution": "each image floored to a multiple of 32",
        "objectives": {n: dict(v) for n, v in OBJECTIVES.items()} if with_objectives
        else None},
        "sets": {b.name: len(b.pairs) for b in bsets},
        "models": dict(models), "per_pair": per_model, "swaps": swaps, "tt": tt,
        "teacher_values": [{"nn@2": c["nn@2"], **c.get("obj", {})} for c in teacher_rec],
        "seconds": round(time.time() - t0, 1)}
    result["summary"] = summarize(result, baseline)
    return result


def summarize(result, baseline=None):
    """{label: {metric: {mean, se, n}, "swap": {pairing: {metric: ...}},
    "vs_teacher": {metric: paired diff}, "vs_baseline": {...}}} and the teacher's row."""
    keys = DETECTOR + DESCRIPTOR + tuple(f"obj:{n}" for n in OBJECTIVES)
    tv = result["teacher_values"]
    out = {"teacher": {k: stats.mean_se([t.get(k, np.nan) for t in tv])
                       for k in ("nn@2",) + tuple(f"obj:{n}" for n in OBJECTIVES)}}
    out["teacher"]["swap"] = {"tt": {m: stats.mean_se(stats.values(result["tt"], m))
                                     for m in SWAP_METRICS}}
    for label, recs in result["per_pair"].items():
        row = {k: stats.mean_se([r.get(k, np.nan) for r in recs]) for k in keys}
        row["swap"] = {n: {m: stats.mean_se(stats.values(result["swaps"][label][n], m))
                           for m in SWAP_METRICS} for n in SWAPS}
        row["vs_teacher"] = {k: stats.paired_difference(
            [r.get(k, np.nan) for r in recs], [t.get(k, np.nan) for t in tv],
            finite_only=True) for k in ("nn@2",) + tuple(f"obj:{n}" for n in OBJECTIVES)}
        row["vs_teacher"].update({f"{n}:{m}": stats.paired_difference(
            stats.values(result["swaps"][label][n], m), stats.values(result["tt"], m))
            for n in SWAPS for m in SWAP_METRICS})
        if baseline and label != baseline:
            base = result["per_pair"][baseline]
            row["vs_baseline"] = {k: stats.paired_difference(
                [r.get(k, np.nan) for r in recs], [b.get(k, np.nan) for b in base],
                finite_only=True) for k in keys}
            row["vs_baseline"].update({f"{n}:{m}": stats.paired_difference(
                stats.values(result["swaps"][label][n], m),
                stats.values(result["swaps"][baseline][n], m))
                for n in SWAPS for m in SWAP_METRICS})
        out[label] = row
    return out
