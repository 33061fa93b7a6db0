r"""What does the teacher's joint detector-descriptor target of L_KD look like?

    python experiments/diagnose_kd.py [--config experiments/xfeat.py] [--batches 6]
    python experiments/diagnose_kd.py --config experiments/silk.py \
        --config.teacher.checkpoint=runs/silk_t

On TRAINING pairs (the config's data pipeline, seed 0; never the evaluation images) the
frozen teacher runs on both images and the loss's own positions are drawn
(objectives.pair_positions, pixel and per-cell). At the valid positions it reports

  * the teacher's confidence w (mean, median, 90th percentile) and the fraction above
    tau_d: the positions L_match supervises;
  * for the row softmax of S_bar^TT_ij = (w_i / tau_t) S^TT_ij (w_j / tau_t) (paper
    eq. 5, S = <d_i, d_j> / temperature), of S^TT alone and of S_bar^TT with w
    replaced by w ** p (`--powers`, the loss.kd_conf_power variant):
      - entropy / log N (1 = uniform: the target says nothing),
      - the fraction of rows whose most likely column is the true correspondence.

A target near uniform, or one whose mass sits on high-confidence columns rather than on
the correspondence, gives L_KD little to teach about matching.

It also reports w at the teacher's own `--keypoints` (default 2048) detections on the
first `--photos` full training photos: the fraction above tau_d is the share of the
keypoints used at test time whose descriptors L_match supervises.
"""

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from asymloc_jax import data, objectives, pairs  # noqa: E402
from asymloc_jax.train import config_lib  # noqa: E402
from asymloc_jax.models import presets as models  # noqa: E402
from asymloc_jax.train import trainer as train  # noqa: E402
from asymloc_jax.train import train_step as ts  # noqa: E402


def target_stats(logits):
    """Row-softmax statistics of a square logit matrix [N, N] whose diagonal is the
    correspondence: (mean entropy / log N, fraction of rows with argmax on the diagonal).
    """
    logits = np.asarray(logits, np.float64)
    n = logits.shape[0]
    if n < 2:
        raise ValueError(f"need at least 2 positions, got {n}")
    z = logits - logits.max(axis=1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=1, keepdims=True)
    ent = -(p * np.log(np.where(p > 0, p, 1.0))).sum(axis=1) / np.log(n)
    return float(ent.mean()), float(np.mean(logits.argmax(axis=1) == np.arange(n)))


def weighted(S, wa, wb, tau_t):
    """S_bar [N, N] = (wa / tau_t)_i S_ij (wb / tau_t)_j."""
    return (wa / tau_t)[:, None] * S * (wb / tau_t)[None, :]


def load_frozen_teacher(cfg):
    """(net, family, variables) of the config's teacher."""
    if not cfg.teacher.checkpoint and cfg.teacher.preset != "xfeat":
        raise SystemExit(f"teacher {cfg.teacher.preset!r} has no pretrained weights: pass "
                         "--config.teacher.checkpoint=WORKDIR (a teacher-stage workdir)")
    tnet, fam = models.build(cfg.teacher.preset)
    return tnet, fam, train.load_teacher(cfg, None)


def teacher_samples(cfg, teacher, batches, modes):
    """{mode name: [(wa [n], wb [n], S [n, n])]} at the valid positions of `batches`
    training batches; modes: [(name, per_cell, num_positions)]. The teacher runs once
    per batch for all modes."""
    tnet, fam, tvars = teacher
    src = data.training_source(cfg.data)
    bsz = cfg.data.batch_size
    out = {name: [] for name, _, _ in modes}
    make_pairs = jax.jit(lambda k, s, c: pairs.make_batch(k, s, c, cfg.data))
    for step in range(batches):
        crops = data.make_crops(src, cfg.seed, step, bsz, cfg.data.crop)["crop"]
        batch = make_pairs(jax.random.key(cfg.seed), step, crops)
        images = jnp.concatenate([batch["image_a"], batch["image_b"]], 0)
        arr, consts = ts.split_dense(fam.dense(tnet, tnet.apply(tvars, images, train=False)))
        for i in range(bsz):
            ta = {k: v[i] for k, v in arr.items()} | consts
            tb = {k: v[bsz + i] for k, v in arr.items()} | consts
            key = jax.random.PRNGKey(1000 * step + i)
            for name, per_cell, num_positions in modes:
                pa, pb, mask = objectives.pair_positions(
                    key, ta, batch["valid_b"][i].shape, batch["H_ab"][i],
                    batch["valid_b"][i], num_positions, per_cell)
                fa, fb = objectives.sample_features(ta, pa), objectives.sample_features(tb, pb)
                m = np.asarray(mask & fa["inside"] & fb["inside"])
                if m.sum() < 2:
                    continue
                S = (np.asarray(fa["desc"])[m] @ np.asarray(fb["desc"])[m].T
                     / cfg.loss.temperature)
                out[name].append((np.asarray(fa["w"])[m], np.asarray(fb["w"])[m], S))
    return out


def keypoint_confidence(cfg, teacher, photos, k):
    """w [sum of keypoints] of the teacher at its own top-k keypoints on `photos` full
    training photos (cropped to the family's input multiple)."""
    from asymloc_jax.deploy import extractor as api

    tnet, fam, tvars = teacher
    ex = api.Extractor(cfg.teacher.preset, tvars, info={"preset": cfg.teacher.preset})
    src = data.training_source(cfg.data)
    m = max(fam.input_multiple, 32 if fam.name == "xfeat" else 1)
    out = []
    for i in range(min(photos, len(src))):
        g = np.asarray(src.get(i), np.float32)
        g = g[: g.shape[0] // m * m, : g.shape[1] // m * m]
        arr, consts = ts.split_dense(fam.dense(tnet, tnet.apply(
            tvars, jnp.asarray(g)[None, ..., None], train=False)))
        dense = {k_: v[0] for k_, v in arr.items()} | consts
        kp = ex.extract(g, k)["keypoints"]
        out.append(np.asarray(objectives.sample_features(dense, jnp.asarray(kp))["w"]))
    return np.concatenate(out)


def report(samples, tau_d, taus, powers=(), tau_t=0.5):
    """Markdown lines for one position mode; `powers`: extra rows for L_KD with
    w ** power (loss.kd_conf_power) at the config's tau_t."""
    w = np.concatenate([s[0] for s in samples])
    lines = [f"positions per pair (valid): {np.mean([len(s[0]) for s in samples]):.0f}; "
             f"teacher w mean {w.mean():.3f}, median {np.median(w):.3f}, "
             f"p90 {np.percentile(w, 90):.3f}; fraction > tau_d = {tau_d}: "
             f"{np.mean(w > tau_d):.3f}", "",
             "| target | row entropy / log N | argmax = correspondence |", "|---|---|---|"]
    rows = [("S^TT alone", lambda s: s[2])]
    rows += [(f"S_bar^TT, tau_t = {t:g}", lambda s, t=t: weighted(s[2], s[0], s[1], t))
             for t in taus]
    rows += [(f"S_bar^TT with w^{p:g}, tau_t = {tau_t:g}",
              lambda s, p=p: weighted(s[2], s[0] ** p, s[1] ** p, tau_t)) for p in powers]
    for label, f in rows:
        st = np.array([target_stats(f(s)) for s in samples])
        lines.append(f"| {label} | {st[:, 0].mean():.3f} | {st[:, 1].mean():.3f} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="experiments/xfeat.py")
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--taus", default="1,0.5,0.25,0.1")
    ap.add_argument("--powers", default="0.5,0",
                    help="loss.kd_conf_power values for extra target rows ('' for none)")
    ap.add_argument("--keypoints", type=int, default=2048)
    ap.add_argument("--photos", type=int, default=8)
    a, rest = ap.parse_known_args(argv)
    cfg, _ = config_lib.load_config(a.config)
    for item in rest:  # --config.key=value overrides, as for train
        if not item.startswith("--config.") or "=" not in item:
            raise SystemExit(f"unknown argument {item!r}")
        k, v = item[len("--config."):].split("=", 1)
        config_lib.set_override(cfg, k, v)
    taus = [float(t) for t in a.taus.split(",")]
    powers = [float(p) for p in a.powers.split(",") if p]
    lines = [f"## L_KD target of {cfg.teacher.preset} ({a.config}; temperature "
             f"{cfg.loss.temperature}, {a.batches} training batches)", ""]
    teacher = load_frozen_teacher(cfg)
    modes = [("pixel positions", False, cfg.loss.num_positions)]
    if teacher[1].name in ("xfeat", "superpoint"):  # cell families
        modes.append(("per-cell positions", True, cfg.loss.num_positions // 4))
    for name, samples in teacher_samples(cfg, teacher, a.batches, modes).items():
        lines += [f"### {name}", ""]
        lines += report(samples, cfg.loss.tau_d, taus, powers, cfg.loss.tau_t)
        lines.append("")
    w = keypoint_confidence(cfg, teacher, a.photos, a.keypoints)
    thr = sorted({cfg.loss.tau_d, 0.25, 0.1, 0.05}, reverse=True)
    lines += [f"### w at the teacher's top-{a.keypoints} keypoints ({a.photos} training "
              f"photos, full size)", "", f"median {np.median(w):.3f}; "
              + ", ".join(f"fraction > {t:g}: {np.mean(w > t):.3f}" for t in thr), ""]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
