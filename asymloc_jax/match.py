"""`python -m asymloc_jax.match`: runs asymloc_jax.deploy.match (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.deploy.match", run_name="__main__", alter_sys=True)
