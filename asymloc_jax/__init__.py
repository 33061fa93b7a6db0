"""AsymLoc in JAX: asymmetric teacher/student local features matched with MNN.

Public API (imports are lazy, so importing the package has no side effects):
    load_extractor(name_or_workdir, **options) -> Extractor with .extract(image)
    match_mnn(desc0, desc1) -> [K, 2] int64 index pairs (NumPy in, NumPy out)
    to_cv2(features) -> (list[cv2.KeyPoint], float32 [N, D])
The jittable matcher returning matches0 [N] is `asymloc_jax.matching.match_mnn`.
"""

__version__ = "0.1.0"


def load_extractor(name_or_workdir, **options):
    from asymloc_jax.models.extractor import load_extractor as _load

    return _load(name_or_workdir, **options)


def match_mnn(desc0, desc1, min_similarity=None):
    """[N, D], [M, D] NumPy -> [K, 2] int64 mutual-nearest-neighbour index pairs."""
    from asymloc_jax.matching import match_mnn_numpy

    return match_mnn_numpy(desc0, desc1, min_similarity=min_similarity)


def to_cv2(features):
    from asymloc_jax.deploy.opencv import to_cv2 as _to_cv2

    return _to_cv2(features)
