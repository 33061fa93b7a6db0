r"""XFeat family: the official pretrained XFeat is the frozen teacher; distil a 0.17M
student with AsymLoc (or any baseline) on the built-in photos.

    python -m asymloc_jax.train --config experiments/xfeat.py
    python -m asymloc_jax.train --config experiments/xfeat.py:student=xfeat-s50k,method=csd
    python -m asymloc_jax.sweep --config experiments/xfeat.py \
        --grid loss.tau_s=1,0.5,0.1 loss.tau_t=1,0.5,0.1 loss.lambda_kd=0,1,2,4
"""

from asymloc_jax.train import config_lib


def get_config(arg=None):
    return config_lib.xfeat_recipe(arg)


def sweep():
    return [{"loss.lambda_kd": lam} for lam in (0.0, 1.0, 2.0, 4.0)]
