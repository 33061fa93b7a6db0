"""`python -m asymloc_jax.evaluate`: runs asymloc_jax.evaluation.cli (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.evaluation.cli", run_name="__main__", alter_sys=True)
