r"""SuperPoint family: teacher trained from scratch with the Standard objective (or
imported with --config.teacher.checkpoint=superpoint_v1.pth and stages=student), then
the 0.08M student distilled with AsymLoc.

    python -m asymloc_jax.train --config experiments/superpoint.py
    python -m asymloc_jax.train --config experiments/superpoint.py:smoke --workdir runs/sp_smoke
"""

from asymloc_jax.train import config_lib


def get_config(arg=None):
    a = config_lib.parse_arg(arg, smoke=False, student="superpoint-s80k", method="asymloc",
                             stages="teacher,student", steps=0)
    c = config_lib.base_config(name="superpoint", teacher="superpoint", student=a.student,
                               method=a.method, crop=(128, 128), batch_size=4, steps=200,
                               stages=a.stages)
    c.teacher_train.steps = 200
    c.loss.cell_detector_weight = 1.0  # see experiments/xfeat.py
    return config_lib.apply_variant(c, a, smoke_crop=(64, 64))
