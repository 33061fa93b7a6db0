r"""MNN-match image pairs from hloc feature files into an hloc matches file.

    python -m asymloc_jax.match --pairs pairs.txt --features query.h5 \
        [--features-ref db.h5] --out matches.h5

pairs.txt holds `name0 name1` per line; name0 is read from --features (the query, e.g.
student features) and name1 from --features-ref (the map, e.g. teacher features; defaults
to --features). Pairs already in the output are skipped.
"""

from __future__ import annotations

import argparse
import sys

import h5py
import numpy as np

from asymloc_jax import matching
from asymloc_jax.deploy import hloc_io


def read_pairs(path):
    pairs = []
    for i, line in enumerate(open(path)):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise ValueError(f"{path}:{i + 1}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def run(pairs_path, features, out, features_ref=None, progress=True):
    from tqdm import tqdm

    features_ref = features_ref or features
    pairs = read_pairs(pairs_path)
    with h5py.File(out, "a") as fo, h5py.File(features, "r") as fq, \
            h5py.File(features_ref, "r") as fr:
        for n0, n1 in tqdm(pairs, desc="match", unit="pair", disable=not progress):
            if hloc_io.names_to_pair(n0, n1) in fo:
                continue
            for n, f, src in ((n0, fq, features), (n1, fr, features_ref)):
                if n not in f:
                    raise KeyError(f"image {n!r} is not in {src}")
            d0 = fq[n0]["descriptors"][()].T
            d1 = fr[n1]["descriptors"][()].T
            pairs_idx, sims = matching.match_mnn_numpy(d0, d1, return_scores=True)
            m0 = np.full(len(d0), -1, np.int64)
            s0 = np.zeros(len(d0), np.float32)
            m0[pairs_idx[:, 0]] = pairs_idx[:, 1]
            s0[pairs_idx[:, 0]] = sims
            hloc_io.write_matches(fo, n0, n1, m0, s0, len(d1))
    return len(pairs)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m asymloc_jax.match")
    ap.add_argument("--pairs", required=True)
    ap.add_argument("--features", required=True)
    ap.add_argument("--features-ref", default=None)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    n = run(a.pairs, a.features, a.out, a.features_ref)
    print(f"matched {n} pairs into {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
