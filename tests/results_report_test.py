"""reporting/results.py: RESULTS.md's tables come from the committed records."""

import json

import pytest

from asymloc_jax.reporting import results


def _record():
    """Two planar pairs; tt errors 0 and 2.5 px (per-pair AUC@5 1 and 0.5), model a's
    2.5 and 5 (0.5 and 0): st - tt = -0.5 on both pairs (s.e. 0); summary values as a
    compare summary reports them."""
    def recs(errors):
        return [{"seq": "s", "k": k, "db_image": 1, "errors": [e], "error": e,
                 "matches": 10, "correct": 5} for k, e in zip((2, 3), errors)]
    return {"sets": {"s": {"kind": "planar", "pairs": 2}},
            "records": {"tt": {"s": recs([0.0, 2.5])},
                        "a": {"st": {"s": recs([2.5, 5.0])}, "ss": {"s": recs([5.0, 5.0])}}},
            "summary": {"s": {"teacher": {"tt": {"auc@5": 0.8}},
                              "a": {"st": {"auc@5": 0.2}, "ss": {"auc@5": 0.1}}}}}


def test_cells_hand_computed():
    r = _record()
    assert results.cell(r, "s", "auc@5", "value", "tt") == "0.800"
    assert results.cell(r, "s", "auc@5", "share", "a") == "0.200 (25%)"
    assert results.cell(r, "s", "auc@5", "pct", "a") == "25%"
    assert results.cell(r, "s", "auc@5", "ss_share", "a") == "0.100 (12%)"
    assert results.cell(r, "s", "auc@5", "d:tt", "a") == "-0.500 +- 0.000"
    with pytest.raises(KeyError, match="group 'x'"):
        results.cell(r, "x", "auc@5", "d:tt", "a")


def test_a_marker_without_a_spec_is_refused_and_literal_rows_stay():
    spec = {"head": ["row", "a"], "cells": [], "rows": [{"name": "kept", "text": ["1"]}]}
    text = "x\n<!-- table:t -->\nold\n<!-- /table -->\ny\n"
    assert results.render(text, {"t": spec}) == \
        "x\n<!-- table:t -->\n| row | a |\n|---|---|\n| kept | 1 |\n<!-- /table -->\ny\n"
    with pytest.raises(KeyError, match="'t' has no spec"):
        results.render(text, {})


def test_results_md_tables_are_the_committed_records(capsys):
    # every marked table of RESULTS.md regenerates, unchanged, from results/*.json
    assert results.main(["--check"]) == 0, capsys.readouterr().out
    specs = json.load(open(results.os.path.join(results.ROOT, "results", "tables.json")))
    text = open(results.os.path.join(results.ROOT, "RESULTS.md")).read()
    assert {m.group(2) for m in results.BLOCK.finditer(text)} == set(specs)
