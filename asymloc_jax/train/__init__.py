"""Training: configs (config_lib), the jitted step, checkpoints, sharding, validation,
the stage runner (trainer) and sweeps. `python -m asymloc_jax.train` runs trainer."""
