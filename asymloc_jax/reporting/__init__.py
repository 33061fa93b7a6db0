"""Reporting: records of evaluation/ rendered as the paper's tables and figures, the
learning curves and RESULTS.md's tables (`python -m asymloc_jax.reporting.results`)."""
