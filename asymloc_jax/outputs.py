"""Outputs that are never half-written: every file a CLI produces goes through here.

`atomic_path(target)` yields a temporary path beside `target` (same folder, so the final
rename is atomic on POSIX); the temporary file replaces `target` only when the block
finishes without an exception, so an existing good output survives a failed or killed
run, and a killed run leaves at most a `.<name>.tmp-*` file behind, never a truncated
target.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile


@contextlib.contextmanager
def atomic_path(target):
    """Yields a temp path in target's folder; renamed onto target on success, removed on
    failure. The temp path does not exist when yielded (writers create it)."""
    target = os.fspath(target)
    folder = os.path.dirname(os.path.abspath(target))
    os.makedirs(folder, exist_ok=True)
    base = os.path.basename(target)
    fd, tmp = tempfile.mkstemp(prefix=f".{base}.tmp-", dir=folder,
                               suffix=os.path.splitext(base)[1])
    os.close(fd)
    os.remove(tmp)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def write_json(target, obj, **kw):
    """json.dump(obj) to target atomically (indent 1 unless given)."""
    kw.setdefault("indent", 1)
    with atomic_path(target) as tmp, open(tmp, "w") as f:
        json.dump(obj, f, **kw)


def write_bytes(target, blob):
    with atomic_path(target) as tmp, open(tmp, "wb") as f:
        f.write(blob)


def savefig(fig, target, **kw):
    """matplotlib Figure.savefig through a temp file (format from target's suffix)."""
    kw.setdefault("format", os.path.splitext(target)[1].lstrip(".") or "png")
    with atomic_path(target) as tmp:
        fig.savefig(tmp, **kw)
