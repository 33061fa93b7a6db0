"""hloc-compatible HDF5 feature and match files (docs/ecosystem.md 1.1-1.2).

features.h5: one group per image name (path relative to the image root; '/' nests),
    keypoints [N, 2] float32 (x, y), original resolution, pixel-centre convention
    (centre of the top-left pixel = (0, 0), hloc's), descriptors [D, N] (D first),
    keypoint_scores and scores [N] float32, image_size [2] int64 (w, h); the group's
    attribute `complete` is set last (a group without it was cut off mid-write). The
    file's attribute `asymloc_settings` records the model and settings that wrote it,
    `skipped` the images it could not read (JSON).
matches.h5: group names_to_pair(name0, name1) = name0.replace('/', '-') + '/' +
    name1.replace('/', '-'), with matches0 [N0] int16 (int32 past 32767 keypoints, -1
    unmatched) and matching_scores0 [N0] float16 (hloc reads it unconditionally).
"""

from __future__ import annotations

import h5py
import numpy as np


def names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


SETTINGS_ATTR = "asymloc_settings"  # file attribute: JSON of the model and settings
COMPLETE_ATTR = "complete"  # group attribute, set after every dataset of the group


def list_names(path, complete_only=True):
    """Image names stored in a features file. A group written by this package counts
    only once marked complete (write_features marks it last); files from elsewhere
    (no group carries the mark) count every group holding keypoints and descriptors."""
    groups = {}
    with h5py.File(path, "r") as f:
        def visit(n, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj:
                groups[n] = (bool(obj.attrs.get(COMPLETE_ATTR, False)),
                             "descriptors" in obj)
        f.visititems(visit)
    marked = any(c for c, _ in groups.values())
    if complete_only and marked:
        return sorted(n for n, (c, _) in groups.items() if c)
    return sorted(n for n, (_, has_d) in groups.items() if has_d or not complete_only)


def write_features(f, name, feats):
    """One image's group; marked complete only after its last dataset is written."""
    if name in f:
        del f[name]
    g = f.create_group(name)
    g.create_dataset("keypoints", data=np.asarray(feats["keypoints"], np.float32))
    g.create_dataset("descriptors", data=np.asarray(feats["descriptors"], np.float32).T)
    s = np.asarray(feats["keypoint_scores"], np.float32)
    g.create_dataset("keypoint_scores", data=s)
    g.create_dataset("scores", data=s)
    g.create_dataset("image_size", data=np.asarray(feats["image_size"], np.int64))
    g.attrs[COMPLETE_ATTR] = True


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
    g.attrs[COMPLETE_ATTR] = True
