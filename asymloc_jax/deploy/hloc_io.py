"""hloc-compatible HDF5 feature and match files (docs/ecosystem.md 1.1-1.2).

features.h5: one group per image name (path relative to the image root; '/' nests),
    keypoints [N, 2] float32 (x, y), original resolution, pixel-centre convention
    (centre of the top-left pixel = (0, 0), hloc's), descriptors [D, N] (D first),
    keypoint_scores and scores [N] float32, image_size [2] int64 (w, h).
matches.h5: group names_to_pair(name0, name1) = name0.replace('/', '-') + '/' +
    name1.replace('/', '-'), with matches0 [N0] int16 (int32 past 32767 keypoints, -1
    unmatched) and matching_scores0 [N0] float16 (hloc reads it unconditionally).
"""

from __future__ import annotations

import h5py
import numpy as np


def names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def list_names(path):
    """Image names stored in a features file (parents of any dataset)."""
    names = set()
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, obj: names.add(n.rsplit("/", 1)[0])
                     if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def write_features(f, name, feats):
    if name in f:
        del f[name]
    g = f.create_group(name)
    g.create_dataset("keypoints", data=np.asarray(feats["keypoints"], np.float32))
    g.create_dataset("descriptors", data=np.asarray(feats["descriptors"], np.float32).T)
    s = np.asarray(feats["keypoint_scores"], np.float32)
    g.create_dataset("keypoint_scores", data=s)
    g.create_dataset("scores", data=s)
    g.create_dataset("image_size", data=np.asarray(feats["image_size"], np.int64))


def read_features(path, name):
    with h5py.File(path, "r") as f:
        g = f[name]
        return {"keypoints": g["keypoints"][()], "descriptors": g["descriptors"][()].T,
                "keypoint_scores": g["keypoint_scores"][()],
                "image_size": g["image_size"][()]}


def write_matches(f, name0, name1, matches0, scores0, n1):
    key = names_to_pair(name0, name1)
    if key in f:
        del f[key]
    g = f.create_group(key)
    dtype = np.int16 if n1 <= np.iinfo(np.int16).max else np.int32
    g.create_dataset("matches0", data=np.asarray(matches0).astype(dtype))
    g.create_dataset("matching_scores0", data=np.asarray(scores0).astype(np.float16))
