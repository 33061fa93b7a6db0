r"""Extract features for a folder of images into an hloc-format HDF5 file.

    python -m asymloc_jax.extract --model xfeat --images db/ --out feats-teacher.h5 \
        [--resize-max 1024] [--max-keypoints 4096] [--batch-size 8] [--strict] \
        [--overwrite]

Batched (same-size images share one jitted call), with a progress bar. Resumable: an
image counts as done only when its group is complete (hloc_io marks it last), so an
interrupted run redoes at most the batch it was writing. The file records the model and
settings that wrote it; a rerun with another model or settings is refused naming both,
unless `--overwrite`, which writes a new file beside the old one and replaces it only
when complete. An unreadable or too-small image is skipped with a warning and listed in
the summary and in the file's `skipped` attribute; `--strict` makes a skip an error.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings

import h5py

from asymloc_jax import cli, data, outputs
from asymloc_jax.cli import BadInput
from asymloc_jax.deploy import hloc_io


def settings_record(model, max_keypoints, resize_max, scales=(1.0,), *,
                    scale_budget="score", scale_nms=0.0, subpixel=None, rotations=(0.0,)):
    """What the file's features depend on (stored in its `asymloc_settings` attribute;
    `scales`, `rotations`, `scale_budget`, `scale_nms` and `subpixel` only when they
    differ from the defaults, so older files still match)."""
    rec = {"model": str(model), "max_keypoints": int(max_keypoints),
           "resize_max": None if resize_max is None else int(resize_max)}
    if tuple(scales) != (1.0,):
        rec["scales"] = [float(s) for s in scales]
    if tuple(rotations) != (0.0,):
        rec["rotations"] = [float(r) for r in rotations]
    if scale_budget != "score":
        rec["scale_budget"] = str(scale_budget)
    if float(scale_nms) != 0.0:
        rec["scale_nms"] = float(scale_nms)
    if subpixel is not None:
        rec["subpixel"] = bool(subpixel)
    return rec


def _existing_settings(out):
    """The settings an existing features file was written with (None if it holds none:
    an hloc file from elsewhere). Raises BadInput if the file cannot be opened."""
    try:
        with h5py.File(out, "r") as f:
            raw = f.attrs.get(hloc_io.SETTINGS_ATTR)
    except OSError as e:
        raise BadInput(f"--out {out} exists but is not a readable HDF5 file ({e}); it may "
                       "be from a run killed before its first write: remove it or pass "
                       "--overwrite") from None
    return None if raw is None else json.loads(raw)


def plan(model, images, out, *, max_keypoints=4096, resize_max=None, overwrite=False,
         scales=(1.0,), scale_budget="score", scale_nms=0.0, subpixel=None,
         rotations=(0.0,)):
    """Everything checked before any image is read: (names, paths, done set, settings).

    Refuses a missing image folder, an empty one, an output that is a folder, and an
    existing file written by another model or settings (unless overwrite)."""
    if not os.path.isdir(images):
        raise BadInput(f"--images {images} is not a folder")
    if os.path.isdir(out):
        raise BadInput(f"--out {out} is a folder; give an .h5 file path")
    paths = data.list_images(images)
    if not paths:
        raise BadInput(f"no images below {images!r} (looked for {', '.join(data.IMAGE_EXTS)})")
    names = [os.path.relpath(p, images).replace(os.sep, "/") for p in paths]
    settings = settings_record(model, max_keypoints, resize_max, scales,
                               scale_budget=scale_budget, scale_nms=scale_nms,
                               subpixel=subpixel, rotations=rotations)
    done = set()
    if os.path.exists(out) and not overwrite:
        have = _existing_settings(out)
        if have is not None and have != settings:
            raise BadInput(f"--out {out} was written with {have}, not {settings}; pass "
                           "--overwrite to replace it or choose another --out")
        done = set(hloc_io.list_names(out))
    return names, paths, done, settings


def run(model, images, out, *, resize_max=None, max_keypoints=4096, batch_size=8,
        progress=True, strict=False, overwrite=False, scales=(1.0,), scale_budget="score",
        scale_nms=0.0, subpixel=None, rotations=(0.0,)):
    """Returns {"written": [names], "skipped": {name: reason}, "kept": n already done}.
    scales: a multi-scale map (Extractor._multi_scale), e.g. (1, 0.7071, 0.5, 1.4142),
    rotations: in-plane rotations in degrees of every scale, e.g. (0, 90, 180, 270),
    merged by scale_budget / scale_nms (models/multiscale.py); subpixel: None for the
    family's default, True / False to choose."""
    import asymloc_jax
    from asymloc_jax.models import multiscale
    from asymloc_jax.models.extractor import check_rotations, check_scales
    from tqdm import tqdm

    def checked(flag, fn, value):
        try:
            return fn(value)
        except ValueError as e:
            raise BadInput(f"{flag}: {e}") from None

    scales = checked("--scales", check_scales, scales)
    rotations = checked("--rotations", check_rotations, rotations)
    scale_budget = checked("--scale-budget", multiscale.check_budget, scale_budget)
    scale_nms = checked("--scale-nms", multiscale.check_radius, scale_nms)
    names, paths, done, settings = plan(model, images, out, max_keypoints=max_keypoints,
                                        resize_max=resize_max, overwrite=overwrite,
                                        scales=scales, scale_budget=scale_budget,
                                        scale_nms=scale_nms, subpixel=subpixel,
                                        rotations=rotations)
    if batch_size < 1:
        raise BadInput(f"--batch-size must be at least 1, got {batch_size}")
    ext = asymloc_jax.load_extractor(model, max_num_keypoints=max_keypoints,
                                     resize_max=resize_max, scales=scales,
                                     scale_budget=scale_budget, scale_nms=scale_nms,
                                     subpixel=subpixel, rotations=rotations)
    spaced = [n for n in names if any(c.isspace() for c in n)]
    if spaced:
        warnings.warn(f"{len(spaced)} image name(s) hold whitespace, which hloc's pairs "
                      f"files cannot name (first: {spaced[0]!r})", stacklevel=2)
    todo = [(n, p) for n, p in zip(names, paths) if n not in done]
    written, skipped = [], {}
    if not os.path.exists(out) and not overwrite:
        # a complete empty file first, so a run killed before its first batch leaves a
        # valid file to resume into (never a truncated one)
        with outputs.atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            f.attrs[hloc_io.SETTINGS_ATTR] = json.dumps(settings)
    # --overwrite: a new file beside the old one, renamed over it only when complete
    with (outputs.atomic_path(out) if overwrite else contextlib.nullcontext(out)) as target:
        with h5py.File(target, "a") as f, tqdm(total=len(todo), desc=f"extract {model}",
                                                unit="img", disable=not progress) as bar:
            f.attrs[hloc_io.SETTINGS_ATTR] = json.dumps(settings)
            prev = json.loads(f.attrs.get("skipped", "{}"))
            for i in range(0, len(todo), batch_size):
                chunk, imgs = [], []
                for n, p in todo[i:i + batch_size]:
                    try:
                        img = data.read_image(p)
                        ext.check(img)
                    except ValueError as e:
                        if strict:
                            raise BadInput(f"{n}: {e} (--strict)") from None
                        skipped[n] = str(e)
                        warnings.warn(f"skipping {n}: {e}", stacklevel=2)
                        continue
                    chunk.append(n)
                    imgs.append(img)
                for n, feats in zip(chunk, ext.extract_batch(imgs) if imgs else []):
                    hloc_io.write_features(f, n, feats)
                    written.append(n)
                prev.update(skipped)
                for n in written:
                    prev.pop(n, None)
                f.attrs["skipped"] = json.dumps(prev)
                f.flush()
                bar.update(len(todo[i:i + batch_size]))
    return {"written": written, "skipped": skipped, "kept": len(done)}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.extract")
    ap.add_argument("--model", required=True, help="preset, shipped name or workdir")
    ap.add_argument("--images", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--resize-max", type=int, default=None)
    ap.add_argument("--max-keypoints", type=int, default=4096)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--scales", default="1",
                    help="comma-separated image scales for a multi-scale map, e.g. "
                         "1,0.7071,0.5,1.4142 (keypoints in input pixels)")
    ap.add_argument("--rotations", default="0",
                    help="comma-separated in-plane rotations in degrees, one view per "
                         "scale and rotation, e.g. 0,90,180,270 (keypoints in input "
                         "pixels)")
    ap.add_argument("--scale-budget", default="score", choices=("score", "equal"),
                    help="multi-scale keypoint budget: 'score' (every scale competes for "
                         "--max-keypoints by score) or 'equal' (each scale its share)")
    ap.add_argument("--scale-nms", type=float, default=0.0,
                    help="drop a keypoint within this many input pixels of a stronger one "
                         "of another scale (0 keeps duplicates across scales)")
    ap.add_argument("--subpixel", default="default", choices=("default", "on", "off"),
                    help="sub-pixel keypoint refinement (default: the family's default)")
    ap.add_argument("--strict", action="store_true",
                    help="an unreadable or too-small image is an error, not a skip")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an --out written by another model or settings (the "
                         "old file stays until the new one is complete)")
    a = ap.parse_args(argv)
    r = run(a.model, a.images, a.out, resize_max=a.resize_max,
            max_keypoints=a.max_keypoints, batch_size=a.batch_size, strict=a.strict,
            overwrite=a.overwrite, scales=a.scales, scale_budget=a.scale_budget,
            scale_nms=a.scale_nms, rotations=a.rotations,
            subpixel={"default": None, "on": True, "off": False}[a.subpixel])
    sk = r["skipped"]
    print(f"written {len(r['written'])}, skipped {len(sk)}"
          + (": " + ", ".join(f"{n} ({why})" for n, why in sk.items()) if sk else "")
          + (f"; {r['kept']} already in {a.out}" if r["kept"] else "") + f" -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.extract"))
