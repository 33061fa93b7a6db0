"""`python -m asymloc_jax.export`: runs asymloc_jax.deploy.export (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.deploy.export", run_name="__main__", alter_sys=True)
