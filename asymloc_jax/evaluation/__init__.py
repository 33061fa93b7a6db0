"""Evaluation: metrics (corner error, AUC, MMA), the benchmarks (HPatches-format,
relative pose, IMC, localisation), the `evaluate` CLI and the report / tables."""
