r"""`python -m asymloc_jax.evaluate compare`: several models on one benchmark, pair by pair.

    python -m asymloc_jax.evaluate compare --models a=asymloc-xfeat-s170k \
        b=csd-xfeat-s170k --baseline b --bench real [--out results/real]

A model is `LABEL=MODEL[:OPTION=VALUE...]`: MODEL a shipped name, preset or workdir (the
query side); options (each refused if unknown or malformed):

    keypoints=N        the query's keypoint budget (default --keypoints, 2048)
    subpixel=0|1       the query's sub-pixel refinement (default the model's, XFeat: 1)
    runtime=jax|opencv opencv: the query AND the st pairing's map run inside OpenCV 5's
                       own cv2.XFeat (deploy/opencv.py: exported per image size, integer
                       keypoints; XFeat family, single-view map only)
    map_scales=S,S..   the map's image scales, e.g. 1,0.7071,0.5,1.4142 (default 1)
    map_rotations=A,A.. the map's in-plane rotations in degrees, e.g. 0,45,-45 (default 0)
    map_keypoints=N    the map's keypoint budget (default --keypoints)
    map_subpixel=0|1   the map's sub-pixel refinement (default the teacher's)

The map is the teacher's (`--teacher`, default the pretrained XFeat). For every model
three pairings run on the same pairs and assignment (evaluation/runner.py): **tt** the
teacher's own single-scale pipeline (once, shared), **st** the model's query against the
teacher's map built with the model's map options, **ss** the model on both sides (its
query options, single view). Benchmarks (`--bench`, evaluation/sets.py): `real` = the
real planar sets (hpatches-sample, oxford-affine, boat; pooled) + Strecha relative pose
(per scene, pooled); `val` = the 328 synthetic validation pairs; `planar` / `pose`
either half of `real`; `--bench val --images DIR` builds the val pairs from a folder of
the user's own photos instead (one pair per image), to check a student on one's domain.

Every image's features are extracted once per model and options and kept in `--cache`
(one .npz per image, written atomically: an interrupted run resumes where it stopped).
Outputs: a Markdown report on stdout and in `<out>.md`, everything (protocol, summaries,
paired differences, per-pair records) in `<out>.json`. Every model name, option and
benchmark file is checked before the first extraction.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from asymloc_jax import outputs
from asymloc_jax.cli import BadInput
from asymloc_jax.evaluation import protocols, runner, sets, stats

QUERY_OPTIONS = ("keypoints", "subpixel", "runtime")
RUNTIMES = ("jax", "opencv")
MAP_OPTIONS = ("map_scales", "map_rotations", "map_keypoints", "map_subpixel")
HEADLINE = {"planar": ("auc@5", "acc@3", "mma@3"), "pose": ("auc@10",)}


def default_cache():
    """$ASYMLOC_CACHE_DIR/compare, else ~/.cache/asymloc_jax/compare."""
    return os.path.join(os.environ.get("ASYMLOC_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "asymloc_jax"), "compare")


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    label: str
    model: str
    keypoints: int | None = None
    subpixel: bool | None = None
    map_scales: tuple = (1.0,)
    map_rotations: tuple = (0.0,)
    map_keypoints: int | None = None
    map_subpixel: bool | None = None
    runtime: str = "jax"

    def map_options(self):
        return {"scales": self.map_scales, "rotations": self.map_rotations,
                "subpixel": self.map_subpixel}

    def describe(self):
        opts = [f"{n}={_fmt(getattr(self, n))}" for n in QUERY_OPTIONS + MAP_OPTIONS
                if getattr(self, n) != ModelSpec.__dataclass_fields__[n].default]
        return self.model + ("".join(f":{o}" for o in opts))


def _fmt(v):
    if isinstance(v, tuple):
        return ",".join(f"{x:g}" for x in v)
    if isinstance(v, bool):
        return str(int(v))
    return str(v)


def _int(name, v, where):
    try:
        n = int(v)
    except ValueError:
        raise BadInput(f"{where}: {name} must be a positive integer, got {v!r}") from None
    if n < 1 or str(n) != v.strip():
        raise BadInput(f"{where}: {name} must be a positive integer, got {v!r}")
    return n


def _bool(name, v, where):
    if v not in ("0", "1", "true", "false", "True", "False"):
        raise BadInput(f"{where}: {name} must be 0 or 1, got {v!r}")
    return v in ("1", "true", "True")


def parse_model(text):
    """'LABEL=MODEL[:OPTION=VALUE...]' -> ModelSpec; malformed text, an unknown option
    or a bad value is refused naming it (the model itself is resolved later)."""
    from asymloc_jax.models.extractor import check_rotations, check_scales

    where = f"--models {text!r}"
    label, eq, rest = text.partition("=")
    if not eq or not label or not rest:
        raise BadInput(f"{where}: expected LABEL=MODEL[:OPTION=VALUE...]")
    model, *opts = rest.split(":")
    if not model:
        raise BadInput(f"{where}: no model name after {label}=")
    kw = {}
    for o in opts:
        name, eq, v = o.partition("=")
        if name not in QUERY_OPTIONS + MAP_OPTIONS or not eq:
            raise BadInput(f"{where}: unknown option {o!r}; options are "
                           f"{', '.join(n + '=' for n in QUERY_OPTIONS + MAP_OPTIONS)}")
        if name in kw:
            raise BadInput(f"{where}: option {name} given twice")
        try:
            if name in ("keypoints", "map_keypoints"):
                kw[name] = _int(name, v, where)
            elif name in ("subpixel", "map_subpixel"):
                kw[name] = _bool(name, v, where)
            elif name == "runtime":
                if v not in RUNTIMES:
                    raise BadInput(f"{where}: runtime must be one of {', '.join(RUNTIMES)}, "
                                   f"got {v!r}")
                kw[name] = v
            elif name == "map_scales":
                kw[name] = check_scales(v)
            else:
                kw[name] = check_rotations(v)
        except ValueError as e:
            if isinstance(e, BadInput):
                raise
            raise BadInput(f"{where}: {name}: {e}") from None
    if kw.get("runtime") == "opencv":
        clash = sorted(set(kw) & {"subpixel", "map_subpixel", "map_scales", "map_rotations"})
        if clash:
            raise BadInput(f"{where}: runtime=opencv runs OpenCV's own single-view, "
                           f"integer-keypoint XFeat; {', '.join(clash)} cannot apply")
    return ModelSpec(label, model, **kw)


def parse_models(texts):
    specs = [parse_model(t) for t in texts]
    labels = [s.label for s in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise BadInput(f"--models: label(s) {dup} given twice")
    return specs


class _Extractors:
    """Extractors (each behind a DiskFeatureCache) by (model, options), built once."""

    def __init__(self, cache_dir, teacher):
        self.cache_dir, self.teacher = cache_dir, teacher
        self._made = {}

    def get(self, model, runtime="jax", **options):
        import asymloc_jax
        from asymloc_jax.deploy.feature_cache import DiskFeatureCache

        options = {k: v for k, v in options.items() if v is not None and v not in
                   ((1.0,), (0.0,))}
        key = (model, runtime, tuple(sorted(options.items())))
        if key not in self._made:
            if runtime == "opencv":
                from asymloc_jax.deploy.opencv import OpenCVXFeat

                e = OpenCVXFeat(model, os.path.join(self.cache_dir, "opencv-models"))
                self._made[key] = DiskFeatureCache(e, self.cache_dir, e.fingerprint())
            else:
                e = asymloc_jax.load_extractor(model, **options)
                self._made[key] = DiskFeatureCache(e, self.cache_dir)
        return self._made[key]


def check_models(specs, teacher):
    """Resolves every model name (and the teacher) before anything is extracted; one
    that does not resolve is refused naming it."""
    from asymloc_jax.models import registry

    for name, where in [(teacher, "--teacher")] + [(s.model, f"--models {s.label}")
                                                    for s in specs]:
        try:
            registry.resolve(name)
        except (KeyError, ValueError, OSError) as e:
            msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            raise BadInput(f"{where}: {name!r} does not resolve: {msg}") from None


def run(specs, bench, *, shared, cache_dir=None, teacher="xfeat", keypoints=None,
        orders=16, pose_orders=4, pose_threshold=1.0, seed=0, baseline=None,
        progress=True, images=None, protocol="asymloc", max_pairs=None, method_groups=None,
        group_baseline=None):
    """Evaluates every model (tt, st, ss) on the bench's sets. Returns the result dict
    that `markdown` renders and --out stores (see the module docstring). `baseline`:
    the label every model's st is also compared with, pair by pair. `method_groups`
    {name: [labels]} with `group_baseline`: methods over seeds (`seed_groups`)."""
    from tqdm import tqdm

    t0 = time.time()
    proto = protocols.get(protocol)
    keypoints = proto.keypoints if keypoints is None else keypoints
    cache_dir = cache_dir or default_cache()
    if baseline is not None and baseline not in [s.label for s in specs]:
        raise BadInput(f"--baseline {baseline!r} is not one of the --models labels "
                       f"{[s.label for s in specs]}")
    for name, v in (("--keypoints", keypoints), ("--ransac-orders", orders),
                    ("--pose-orders", pose_orders)):
        if int(v) != v or v < 1:
            raise BadInput(f"{name} must be a positive integer, got {v!r}")
    if not (np.isfinite(pose_threshold) and pose_threshold > 0):
        raise BadInput(f"--pose-threshold must be a positive number of pixels, got "
                       f"{pose_threshold!r}")
    if method_groups:  # checked before anything runs
        labels = [s.label for s in specs]
        bad = sorted({lb for g in method_groups.values() for lb in g} - set(labels))
        if bad or group_baseline not in method_groups:
            raise BadInput(f"--groups: labels {bad} are not --models labels, or "
                           f"--group-baseline {group_baseline!r} is not a group")
    bsets = sets.load(bench, shared, cache_dir, images=images)  # before any model loads
    if max_pairs:  # the first pairs of each set (a quick look, not a number of record)
        bsets = [dataclasses.replace(b, pairs=b.pairs[:max_pairs]) for b in bsets]
    check_models(specs, teacher)
    ex = _Extractors(cache_dir, teacher)
    tq = ex.get(teacher)
    work = [("tt", None)] + [(p, s) for s in specs for p in ("st", "ss")]
    total = sum(len(b.pairs) for b in bsets) * len(work)
    bar = tqdm(total=total, desc=f"compare {bench}", disable=not progress, unit="pair")
    records = {"tt": {}}
    for pairing, s in work:
        if s is None:
            query, db = tq, tq
        else:
            if s.runtime == "opencv":
                query = ex.get(s.model, runtime="opencv")
                db = ex.get(teacher, runtime="opencv") if pairing == "st" else query
            else:
                query = ex.get(s.model, subpixel=s.subpixel)
                db = (ex.get(teacher, **s.map_options()) if pairing == "st" else query)
        kq = (s.keypoints if s and s.keypoints else keypoints)
        kd = (s.map_keypoints if s and pairing == "st" and s.map_keypoints else
              (kq if s and pairing == "ss" else keypoints))
        recs = {}
        for b in bsets:
            bar.set_postfix_str(f"{s.label if s else 'teacher'} {pairing} {b.name}")
            recs[b.name] = runner.run_set(query, db, b, query_keypoints=kq,
                                          map_keypoints=kd, orders=orders,
                                          pose_orders=pose_orders,
                                          pose_threshold=pose_threshold, seed=seed,
                                          progress=bar.update, protocol=proto)
        if s is None:
            records["tt"] = recs
        else:
            records.setdefault(s.label, {})[pairing] = recs
    bar.close()
    result = {
        "bench": bench,
        "images": images,
        "protocol": {"name": proto.name, "keypoints": keypoints, "ransac_orders": orders,
                     "pose_ransac_orders": pose_orders,
                     "homography_estimator": proto.estimator,
                     "homography_ransac_px": proto.ransac_px,
                     "pose_ransac_px": pose_threshold,
                     "assignment_seed": seed, "teacher": teacher,
                     "resolution": "each image at its own size" if proto.short_side is None
                     else f"short side {proto.short_side}",
                     "planar_metrics": list(proto.metrics),
                     "planar_headline": list(proto.headline),
                     "source": proto.source},
        "sets": {b.name: {"kind": b.kind, "pairs": len(b.pairs)} for b in bsets},
        "models": {s.label: {"spec": s.describe(), **{
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(s).items()}} for s in specs},
        "records": records,
        "seconds": round(time.time() - t0, 1),
    }
    result.update(tabulate(result, baseline))
    if method_groups:
        result["seed_groups"] = seed_groups(result, method_groups, group_baseline)
        result["group_baseline"] = group_baseline
    return result


def groups(result):
    """[(group name, kind, set names)]: each set, then the pooled planar sets and, for
    pose, each scene of a pose set."""
    out = []
    planar = [n for n, s in result["sets"].items() if s["kind"] == "planar"]
    for n, s in result["sets"].items():
        out.append((n, s["kind"], [n]))
    if len(planar) > 1:
        out.append(("real planar, pooled", "planar", planar))
    return out


def select(records_by_set, names, part=None):
    """The records of the sets `names` (pooled), or of one scene / sequence `part`."""
    recs = stats.pooled(records_by_set, names)
    return [r for r in recs if part is None or r.get("scene", r.get("seq")) == part]


def tabulate(result, baseline=None):
    """{"summary": {group: {label: {pairing: metrics}}}, "paired": {group: {label:
    {"vs_tt" | "vs_baseline": {metric: difference}}}}} for every group (set, pooled
    planar, pose scene)."""
    recs = result["records"]
    labels = [lb for lb in recs if lb != "tt"]
    summ, diffs = {}, {}
    gl = []
    for name, kind, names in groups(result):
        gl.append((name, kind, names, None))
        if len(names) == 1:  # each scene / sequence of a set that has several
            field = "scene" if kind == "pose" else "seq"
            parts = list(dict.fromkeys(r[field] for r in select(recs["tt"], names)))
            if 1 < len(parts) <= 12:
                gl += [(f"{name} {sc}", kind, names, sc) for sc in parts]
    pm = planar_metrics(result)
    for name, kind, names, scene in gl:
        tt = select(recs["tt"], names, scene)
        metrics_ = pm if kind == "planar" else stats.POSE_METRICS
        summ[name] = {"teacher": {"tt": stats.summary(tt, kind, pm)}}
        diffs[name] = {}
        for lb in labels:
            st = select(recs[lb]["st"], names, scene)
            ss = select(recs[lb]["ss"], names, scene)
            summ[name][lb] = {"st": stats.summary(st, kind, pm),
                              "ss": stats.summary(ss, kind, pm)}
            d = {"vs_tt": {m: stats.difference(st, tt, m) for m in metrics_},
                 "ss_vs_tt": {m: stats.difference(ss, tt, m) for m in metrics_}}
            if baseline and baseline != lb:
                bst = select(recs[baseline]["st"], names, scene)
                d["vs_baseline"] = {m: stats.difference(st, bst, m) for m in metrics_}
            diffs[name][lb] = d
    return {"summary": summ, "paired": diffs, "baseline": baseline}


def seed_groups(result, groups_, baseline):
    """Methods trained with several seeds: groups_ {name: [labels, one per seed, in the
    same seed order in every group]} -> {name: {group: {metric:
    stats.seed_group_difference of its st against the `baseline` group's}}} on every set
    and pooled group (the paired s.e. over pairs, the seeds' spread, the same-seed
    differences and whether they agree in sign)."""
    known = [lb for lb in result["records"] if lb != "tt"]
    for name, labels in groups_.items():
        missing = [lb for lb in labels if lb not in known]
        if missing or not labels:
            raise BadInput(f"--groups {name}: {missing or 'no labels'} not among the "
                           f"--models labels {known}")
    if baseline not in groups_:
        raise BadInput(f"--group-baseline {baseline!r} is not one of the --groups "
                       f"{sorted(groups_)}")
    recs, out = result["records"], {}
    for name, labels in groups_.items():
        if name == baseline:
            continue
        out[name] = {}
        for g, kind, names in groups(result):
            ms = HEADLINE[kind] if kind == "pose" else planar_metrics(result)
            out[name][g] = {m: stats.seed_group_difference(
                [stats.values(select(recs[lb]["st"], names), m) for lb in labels],
                [stats.values(select(recs[lb]["st"], names), m) for lb in groups_[baseline]])
                for m in ms}
    return out


def planar_metrics(result):
    """The planar metrics a result reports (its protocol's; older results: asymloc's)."""
    return tuple(result["protocol"].get("planar_metrics", stats.PLANAR_METRICS))


def write(result, out, md):
    """<out>.md (the report `md`, reporting.markdown.compare_report) and <out>.json,
    each written whole or not at all; returns md."""
    if out:
        base = out[:-5] if out.endswith(".json") else out[:-3] if out.endswith(".md") \
            else out
        with outputs.atomic_path(base + ".md") as tmp, open(tmp, "w") as f:
            f.write(md)
        outputs.write_json(base + ".json", jsonable(result))
    return md


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)  # inf (a failed estimate): null
    if isinstance(x, np.integer):
        return int(x)
    return x


def load(path):
    """A result written by `write` (OUT.json), with failed estimates (null) restored to
    inf, ready for `tabulate` (e.g. against another baseline) and `markdown`."""
    import json

    with open(path) as f:
        return from_json(json.load(f))


def from_json(res):
    """A result read from JSON (`jsonable`'s form) with each failed estimate's error
    (null) restored to inf, in place; returns it."""
    for by in res["records"].values():
        for recs_by_set in ([by] if "st" not in by else by.values()):
            for recs in recs_by_set.values():
                for r in recs:
                    r["errors"] = [np.inf if e is None else e for e in r["errors"]]
                    r["error"] = np.inf if r["error"] is None else r["error"]
    return res


def share_report(models, *, shared, cache_dir=None, val_pairs=64, progress=False,
                 benches=None):
    """The shares-of-tt table a training run closes with: `models` {label: model} on the
    real planar pairs and the first `val_pairs` val pairs (the benchmark's protocol), st
    and ss as shares of tt with the paired s.e. of st - tt (over tt). Markdown."""
    specs = [ModelSpec(lb, m) for lb, m in models.items()]
    lines = ["| pairs | model | tt | st (share of tt) | ss (share of tt) |",
             "|---|---|---|---|---|"]
    for bench, n in benches or (("planar", None), ("val", val_pairs)):
        res = run(specs, bench, shared=shared, cache_dir=cache_dir, max_pairs=n,
                  progress=progress)
        group = "real planar, pooled" if bench == "planar" else "val"
        summ, diffs = res["summary"][group], res["paired"][group]
        npairs = summ["teacher"]["tt"]["num_pairs"]
        for m in ("auc@5", "mma@3"):
            tt = summ["teacher"]["tt"][m]
            for lb in models:
                st, ss = summ[lb]["st"][m], summ[lb]["ss"][m]
                d = diffs[lb]["vs_tt"][m]
                share = (f"{st:.3f} ({100 * st / tt:.0f}% +- {100 * d['se'] / tt:.0f})"
                         if tt > 0 else f"{st:.3f}")
                ss_share = f"{ss:.3f} ({100 * ss / tt:.0f}%)" if tt > 0 else f"{ss:.3f}"
                lines.append(f"| {group} ({npairs}) {m} | {lb} | {tt:.3f} | {share} | "
                             f"{ss_share} |")
    return "\n".join(lines)
