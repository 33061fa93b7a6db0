"""`python -m asymloc_jax.extract`: runs asymloc_jax.deploy.extract (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.deploy.extract", run_name="__main__", alter_sys=True)
