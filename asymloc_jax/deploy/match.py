r"""MNN-match image pairs from hloc feature files into an hloc matches file.

    python -m asymloc_jax.match --pairs pairs.txt --features query.h5 \
        [--features-ref db.h5] --out matches.h5

pairs.txt holds `name0 name1` per line; name0 is read from --features (the query, e.g.
student features) and name1 from --features-ref (the map, e.g. teacher features; defaults
to --features). Pairs already in the output are skipped (resume). Every pair is checked
against the features before matching: missing images are refused, listed, or with
`--skip-missing` their pairs are skipped and listed.
"""

from __future__ import annotations

import argparse
import os
import sys

import h5py
import numpy as np

from asymloc_jax import cli, matching, outputs
from asymloc_jax.cli import BadInput
from asymloc_jax.deploy import hloc_io


def read_pairs(path):
    """[(name0, name1)] of an hloc pairs file; a line with other than two names (after
    blank lines and `#` comments are dropped) is refused naming the line."""
    if not os.path.isfile(path):
        raise BadInput(f"--pairs {path} does not exist")
    pairs = []
    with open(path) as f:
        for i, line in enumerate(f):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 2:
                raise BadInput(f"{path}:{i + 1}: expected 'name0 name1', got {len(parts)} "
                               f"name(s) in {line!r} (hloc pairs files cannot hold names "
                               "with spaces)")
            pairs.append((parts[0], parts[1]))
    if not pairs:
        raise BadInput(f"--pairs {path} holds no pairs")
    return pairs


def check_pairs(pairs, features, features_ref, skip_missing=False):
    """The pairs whose images are all in the feature files. Missing images are refused,
    listed (or, with skip_missing, their pairs dropped and returned as the second
    value)."""
    for p in dict.fromkeys((features, features_ref)):
        if not os.path.isfile(p):
            raise BadInput(f"features file {p} does not exist")
    have_q, have_r = set(hloc_io.list_names(features)), set(hloc_io.list_names(features_ref))
    missing = sorted({f"{n0} (in {features})" for n0, _ in pairs if n0 not in have_q}
                     | {f"{n1} (in {features_ref})" for _, n1 in pairs if n1 not in have_r})
    keep = [(a, b) for a, b in pairs if a in have_q and b in have_r]
    if missing and not skip_missing:
        raise BadInput(f"{len(missing)} image(s) of the pairs are not in the features: "
                       f"{', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''} "
                       "(--skip-missing matches the other pairs)")
    return keep, [p for p in pairs if p not in set(keep)], missing


def run(pairs_path, features, out, features_ref=None, progress=True, skip_missing=False):
    """Returns {"matched": n new, "kept": n already in out, "skipped": [pairs]}."""
    from tqdm import tqdm

    features_ref = features_ref or features
    if os.path.isdir(out):
        raise BadInput(f"--out {out} is a folder; give an .h5 file path")
    pairs = read_pairs(pairs_path)
    pairs, skipped, missing = check_pairs(pairs, features, features_ref, skip_missing)
    for m in missing:
        print(f"missing {m}", file=sys.stderr)
    if not os.path.exists(out):  # a valid empty file first (a kill leaves it readable)
        with outputs.atomic_path(out) as tmp, h5py.File(tmp, "w"):
            pass
    new = kept = 0
    with h5py.File(out, "a") as fo, h5py.File(features, "r") as fq, \
            h5py.File(features_ref, "r") as fr:
        for n0, n1 in tqdm(pairs, desc="match", unit="pair", disable=not progress):
            key = hloc_io.names_to_pair(n0, n1)
            if key in fo and fo[key].attrs.get(hloc_io.COMPLETE_ATTR, False):
                kept += 1
                continue
            d0 = fq[n0]["descriptors"][()].T
            d1 = fr[n1]["descriptors"][()].T
            try:
                pairs_idx, sims = matching.match_mnn_numpy(d0, d1, return_scores=True)
            except ValueError as e:
                raise BadInput(f"pair {n0} {n1}: {e}") from None
            m0 = np.full(len(d0), -1, np.int64)
            s0 = np.zeros(len(d0), np.float32)
            m0[pairs_idx[:, 0]] = pairs_idx[:, 1]
            s0[pairs_idx[:, 0]] = sims
            hloc_io.write_matches(fo, n0, n1, m0, s0, len(d1))
            new += 1
    return {"matched": new, "kept": kept, "skipped": skipped}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.match")
    ap.add_argument("--pairs", required=True)
    ap.add_argument("--features", required=True)
    ap.add_argument("--features-ref", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--skip-missing", action="store_true",
                    help="match the pairs whose images are in the features; list the rest")
    a = ap.parse_args(argv)
    r = run(a.pairs, a.features, a.out, a.features_ref, skip_missing=a.skip_missing)
    print(f"matched {r['matched']} pairs" + (f", {r['kept']} already there" if r["kept"]
                                              else "")
          + (f", skipped {len(r['skipped'])} with missing images" if r["skipped"] else "")
          + f" -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m asymloc_jax.match"))
