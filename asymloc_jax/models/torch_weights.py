"""Torch-free reader for `torch.save` zip archives (state dicts, Lightning .ckpt).

The archive holds `<prefix>/data.pkl` (a pickle naming storages by key) and raw
little-endian storages `<prefix>/data/<key>`. A restricted unpickler maps the few torch
globals such files use onto NumPy stand-ins and refuses every other global, so loading a
file never executes code it names.
"""

from __future__ import annotations

import collections
import pickle
import zipfile

import numpy as np

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
    "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
    "BFloat16Storage": None,
}


class _StorageType:
    def __init__(self, name):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


def _rebuild_tensor_v2(storage, offset, size, stride, *args):
    if len(size) == 0:
        return np.array(storage[offset])
    itemsize = storage.dtype.itemsize
    arr = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride))
    return np.array(arr, order="C")


def _rebuild_parameter(data, requires_grad=None, backward_hooks=None, *args):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh, zf, prefix):
        super().__init__(fh)
        self._zf, self._prefix = zf, prefix

    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES and _STORAGE_DTYPES[name]:
            return _StorageType(name)
        raise pickle.UnpicklingError(
            f"refusing to load global {module}.{name} (only plain tensors are allowed)")

    def persistent_load(self, pid):
        kind, stype, key = pid[0], pid[1], pid[2]
        if kind != "storage":
            raise pickle.UnpicklingError(f"unsupported persistent id {kind!r}")
        raw = self._zf.read(f"{self._prefix}data/{key}")
        return np.frombuffer(raw, dtype=np.dtype(stype.dtype).newbyteorder("<"))


def load_state_dict(path):
    """Reads a torch zip checkpoint into {key: np.ndarray} (nested dicts are kept).

    Raises a ValueError naming the file when it is not a torch zip archive.
    """
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise ValueError(f"{path}: not a readable torch zip checkpoint ({e})") from e
    with zf:
        pkl = [n for n in zf.namelist() if n.endswith("data.pkl")]
        if not pkl:
            raise ValueError(f"{path}: no data.pkl inside; not a torch.save archive")
        prefix = pkl[0][: -len("data.pkl")]
        with zf.open(pkl[0]) as fh:
            return _Unpickler(fh, zf, prefix).load()


class _StorageClass:
    """Stand-in for a torch storage class while writing (pickled as torch.<name>)."""

    def __init__(self, name):
        self.name = name


class _Writer(pickle._Pickler):  # the pure-Python pickler lets us choose global names
    def persistent_id(self, obj):
        if isinstance(obj, _StorageRecord):
            return ("storage", obj.cls, obj.key, "cpu", obj.numel)
        return None

    def save_global(self, obj, name=None):
        if isinstance(obj, _StorageClass):
            mod, nm = "torch", obj.name
        elif obj is _rebuild_tensor_v2:
            mod, nm = "torch._utils", "_rebuild_tensor_v2"
        elif obj is collections.OrderedDict:
            mod, nm = "collections", "OrderedDict"
        else:
            raise pickle.PicklingError(f"cannot write global {obj!r}")
        self.write(pickle.GLOBAL + f"{mod}\n{nm}\n".encode())
        self.memoize(obj)

    dispatch = dict(pickle._Pickler.dispatch)
    dispatch[_StorageClass] = save_global
    dispatch[type(_rebuild_tensor_v2)] = save_global
    dispatch[type] = save_global


class _StorageRecord:
    def __init__(self, cls, key, numel):
        self.cls, self.key, self.numel = cls, key, numel


class _TensorRecord:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape

    def __reduce__(self):
        stride, acc = [], 1
        for s in reversed(self.shape):
            stride.insert(0, acc)
            acc *= s
        return (_rebuild_tensor_v2, (self.storage, 0, tuple(self.shape), tuple(stride),
                                      False, collections.OrderedDict()))


def save_state_dict(path, state):
    """Writes {key: np.ndarray} (nested dicts allowed) in torch's zip+pickle layout.

    Used by tests and by users converting weights; `load_state_dict` reads it back, and
    so does `torch.load(weights_only=True)`.
    """
    import io

    names = {v: k for k, v in _STORAGE_DTYPES.items() if v is not None}
    blobs = {}

    def wrap(obj):
        if isinstance(obj, dict):
            return collections.OrderedDict((k, wrap(v)) for k, v in obj.items())
        arr = np.array(obj, order="C")  # ascontiguousarray would make 0-d arrays 1-d
        key = str(len(blobs))
        blobs[key] = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
        cls = _StorageClass(names[arr.dtype.type])
        return _TensorRecord(_StorageRecord(cls, key, arr.size), arr.shape)

    buf = io.BytesIO()
    _Writer(buf, protocol=2).dump(wrap(state))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        zf.writestr("archive/version", "3\n")
        for k, b in blobs.items():
            zf.writestr(f"archive/data/{k}", b)
