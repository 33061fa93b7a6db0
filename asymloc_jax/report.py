"""`python -m asymloc_jax.report`: runs asymloc_jax.reporting.report (where the code lives)."""

import runpy

if __name__ == "__main__":
    runpy.run_module("asymloc_jax.reporting.report", run_name="__main__", alter_sys=True)
