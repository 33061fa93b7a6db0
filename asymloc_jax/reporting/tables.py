"""Result tables: one CSV + Markdown writer shared by the sweep and report CLIs."""

from __future__ import annotations

import csv
import os

from asymloc_jax import outputs


def write_csv_and_markdown(rows, csv_path, md_path, columns=None, fmt=None):
    """rows: list of dicts. CSV gets every key; Markdown the `columns` (default: all),
    each cell through fmt[column] when given (floats default to 3 decimals).
    Returns the Markdown text."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    os.makedirs(os.path.dirname(os.path.abspath(csv_path)), exist_ok=True)
    with outputs.atomic_path(csv_path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    show = columns or cols
    fmt = fmt or {}

    def cell(r, c):
        if c not in r:
            return ""
        v = r[c]
        if c in fmt:
            return fmt[c](v)
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(show) + " |", "|" + "---|" * len(show)]
    lines += ["| " + " | ".join(cell(r, c) for c in show) + " |" for r in rows]
    md = "\n".join(lines) + "\n"
    with outputs.atomic_path(md_path) as tmp, open(tmp, "w") as f:
        f.write(md)
    return md
