"""Periodic validation on held-out built-in photos (or on the training images,
`eval.photos`): homography accuracy at 1/3/5 px,
MMA@3 and the mean numbers of MNN matches and correct ones for teacher-teacher,
student-teacher (asymmetric: teacher on the map image A, student on the query B) and
student-student, plus the end-of-run summary table (results.json)."""

from __future__ import annotations

import json
import os

import jax

from asymloc_jax import data, outputs
from asymloc_jax.evaluation import runner, stats


def validation_source(cfg):
    """The ImageSource validation pairs come from: eval.folder (+ eval.list / eval.split)
    when set, else the held-out built-in photos or the training images (eval.photos)."""
    if cfg.eval.folder:
        return data.source_from(cfg.eval.folder, cfg.eval.list, cfg.eval.split, what="eval",
                                cache_mb=0)
    if cfg.eval.list or cfg.eval.split:
        raise ValueError("eval.list / eval.split need eval.folder")
    if cfg.eval.photos == "heldout":
        return data.ImageSource(None, "heldout")
    if cfg.eval.photos == "train":
        return data.training_source(cfg.data)
    raise ValueError(f"unknown eval.photos {cfg.eval.photos!r} (heldout or train)")


def validation_pairs(cfg, src=None):
    """cfg.eval.num_pairs fixed pairs from the photos validation_source(cfg) names; with
    eval.folder set, pair i comes from photo i % n (the photos in turn, not at random)."""
    src = src or validation_source(cfg)
    vcfg = cfg.data.copy_and_resolve_references()
    with vcfg.unlocked():
        vcfg.crop = tuple(cfg.eval.size)
        vcfg.augment.enabled = False
        vcfg.homography = cfg.eval.homography
    in_turn = bool(cfg.eval.folder)
    return [data.eval_pair(src, cfg.seed + 12345, 0, i, vcfg,
                           image_index=i % len(src) if in_turn else None)
            for i in range(cfg.eval.num_pairs)]


class Validator:
    def __init__(self, cfg, student_preset, teacher_vars, source=None):
        self.cfg = cfg
        self.preset = student_preset
        self.teacher_vars = teacher_vars
        self.pairs = validation_pairs(cfg, source) if cfg.eval.num_pairs else []
        self._teacher_feats = None

    def _extractor(self, preset, variables):
        from asymloc_jax.models.extractor import Extractor

        return Extractor(preset, jax.device_get(variables),
                         max_num_keypoints=self.cfg.eval.max_keypoints)

    def _features(self, ext):
        imgs = [p["image_a"][..., 0] for p in self.pairs] + [p["image_b"][..., 0]
                                                               for p in self.pairs]
        f = ext.extract_batch(imgs)
        n = len(self.pairs)
        return f[:n], f[n:]

    def run(self, state):
        if not self.pairs:
            return {}
        stud = self._extractor(self.preset, {"params": state.params,
                                             "batch_stats": state.batch_stats})
        teacher = (self._extractor(self.cfg.teacher.preset, self.teacher_vars)
                   if self.teacher_vars is not None else None)
        return self.evaluate(stud, teacher)

    def evaluate(self, stud, teacher=None):
        """val_{ss,tt,st}_* metrics of extractor `stud` (and `teacher`) on the pairs."""
        if not self.pairs:
            return {}
        sa, sb = self._features(stud)
        combos = {"ss": (sa, sb)}
        if teacher is not None:
            if self._teacher_feats is None:
                self._teacher_feats = self._features(teacher)
            ta, tb = self._teacher_feats
            combos["tt"] = (ta, tb)
            combos["st"] = (ta, sb)
        out = {}
        h, w = self.pairs[0]["image_a"].shape[:2]
        orders = self.cfg.eval.ransac_orders
        for name, (fa, fb) in combos.items():
            recs = runner.score_planar_features(fa, fb, [p["H_ab"] for p in self.pairs],
                                                [(w, h)] * len(fa), orders=orders)
            s = stats.homography_summary(stats.pair_errors(recs))
            out.update({f"val_{name}_{k}": v for k, v in s.items() if k != "num_pairs"})
            # MNN matches per pair and the correct ones: a student can be as precise as
            # another against the teacher yet form fewer mutual matches,
            # which costs RANSAC accuracy
            m = stats.matching_summary(recs)
            out.update({f"val_{name}_{k}": m[k] for k in ("mma@3", "correct@3", "matches")})
        return out


def summary_table(workdir):
    """Reads the last validation record of each stage, prints and saves results.json."""
    path = os.path.join(workdir, "metrics.jsonl")
    last = {}
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            if any(k.startswith("val_") for k in r):
                last[r["stage"]] = r
    outputs.write_json(os.path.join(workdir, "results.json"), last)
    lines = ["| stage | pairing | acc@1 | acc@3 | acc@5 | MMA@3 | matches |",
             "|---|---|---|---|---|---|---|"]
    for stage, r in last.items():
        # the teacher stage validates the model it trains against itself: its "ss"
        # record is a teacher-teacher result
        labels = ((("tt", "teacher-teacher (tt)"),
                   ("ss", "teacher-teacher (the teacher this stage trained)"))
                  if stage == "teacher" else
                  (("tt", "teacher-teacher (tt)"), ("st", "student query, teacher map (st)"),
                   ("ss", "student-student (ss)")))
        for combo, label in labels:
            if f"val_{combo}_acc@1" in r:
                # MMA and match counts are absent from records of older runs
                mma, nm = r.get(f"val_{combo}_mma@3"), r.get(f"val_{combo}_matches")
                cells = [f"{r[f'val_{combo}_acc@{t}']:.3f}" for t in (1, 3, 5)] + [
                    "-" if mma is None else f"{mma:.3f}", "-" if nm is None else f"{nm:.0f}"]
                lines.append(f"| {stage} | {label} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    with outputs.atomic_path(os.path.join(workdir, "results.md")) as tmp, open(tmp, "w") as f:
        f.write(table + "\n")
    return table
