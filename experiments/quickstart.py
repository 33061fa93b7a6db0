r"""The README's main job: distil a 0.17M student from the pretrained XFeat teacher on
the built-in photos in a few minutes of CPU, then print teacher-teacher (tt), student
query against the teacher's map (st) and student-student (ss) accuracy on held-out
pairs, and draw their matches.

    python -m asymloc_jax.train --config experiments/quickstart.py

A short run (1,200 steps, about 5k training pairs): the student is far from converged;
the first table's last rows are the shipped `asymloc-xfeat-s170k` (the corpus) on the same
12 held-out pairs, for scale. It closes with the benchmark's protocol (`evaluate
compare`) on the 31 real planar pairs and 64 val pairs of ../shared: tt, and st / ss as
shares of tt with the paired s.e., the trained student beside the shipped one. `experiments/xfeat.py` is the full recipe,
`experiments/silk.py` the SiLK-family entry point (a SiLK teacher must be trained from
scratch first: no SiLK weights can be had without torch, see docs/training.md).
"""

import os

from asymloc_jax.train import config_lib


def get_config(arg=None):
    c = config_lib.recipe(os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                       "xfeat.py"), arg)
    c.name = "quickstart"
    c.train.steps = 1200
    c.train.log_every = 50
    c.train.ckpt_every = 300
    c.loss.tau_desc = 0.0  # every descriptor supervised by L_match (RESULTS.md, Findings)
    c.train.eval_every = 0  # one validation, at the end
    c.eval.size = (240, 320)
    c.eval.num_pairs = 12
    c.eval.max_keypoints = 1024
    c.eval.figure = True
    c.eval.reference = "asymloc-xfeat-s170k"  # the shipped student, for scale
    c.eval.report_val_pairs = 64  # then the benchmark: real planar + 64 val pairs
    return c
