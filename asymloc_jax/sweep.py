"""`python -m asymloc_jax.sweep`: runs asymloc_jax.train.sweep (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.train.sweep", run_name="__main__", alter_sys=True)
