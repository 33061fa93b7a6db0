r"""SiLK family: train a VGGnp-4 teacher from scratch (no SiLK weights can be had here),
then distil the 0.13M student with AsymLoc, on the built-in photos.

    python -m asymloc_jax.train --config experiments/silk.py            # ~15 min, 2 CPUs
    python -m asymloc_jax.train --config experiments/silk.py:smoke --workdir runs/silk_smoke
    python -m asymloc_jax.train --config experiments/silk.py:student=silk-s40k,method=csd
    # official weights instead of the teacher stage:
    python -m asymloc_jax.train --config experiments/silk.py:stages=student \
        --config.teacher.checkpoint=path/to/pvgg-4.ckpt
"""

from asymloc_jax.train import config_lib


def get_config(arg=None):
    a = config_lib.parse_arg(arg, smoke=False, student="silk-s130k", method="asymloc",
                             stages="teacher,student", steps=0, teacher_steps=0)
    c = config_lib.base_config(name="silk", teacher="silk", student=a.student,
                               method=a.method, crop=(64, 64), batch_size=2, steps=150,
                               stages=a.stages)
    c.teacher_train.steps = 150
    c.eval.size = (160, 208)
    c.eval.num_pairs = 8
    c.eval.max_keypoints = 1000
    return config_lib.apply_variant(c, a, smoke_crop=(48, 48))


def sweep():
    return [{"loss.tau_s": t, "loss.tau_t": t} for t in (1.0, 0.5, 0.1)]
