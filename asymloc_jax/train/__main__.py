from asymloc_jax.train.trainer import _run

_run()
