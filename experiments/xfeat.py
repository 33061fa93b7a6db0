r"""XFeat family: the official pretrained XFeat is the frozen teacher; distil a 0.17M
student with AsymLoc (or any baseline) on the built-in photos.

    python -m asymloc_jax.train --config experiments/xfeat.py
    python -m asymloc_jax.train --config experiments/xfeat.py:student=xfeat-s50k,method=csd
    python -m asymloc_jax.sweep --config experiments/xfeat.py \
        --grid loss.tau_s=1,0.5,0.1 loss.tau_t=1,0.5,0.1 loss.lambda_kd=0,1,2,4

Variants (`:a=b,c`): `student=PRESET`, `method=NAME`, `steps=N`, `smoke` (tiny sizes),
`chain=1|2`: the Table-1 chain's phases (experiments/chain_xfeat.py): no validation while
training and, for AsymLoc, every descriptor supervised by L_match (tau_desc = 0); phase 2
at 256x256, batch 2, 1,024 positions, started from phase 1's student (`student.init`).
`anneal` (phase 2 only): its learning rate decays to 0 on a cosine over its steps.
"""

from asymloc_jax.train import config_lib


def get_config(arg=None):
    a = config_lib.parse_arg(arg, smoke=False, student="xfeat-s170k", method="asymloc",
                             steps=0, chain=0, anneal=False)
    c = config_lib.base_config(name="xfeat", teacher="xfeat", student=a.student,
                               method=a.method, crop=(128, 128), batch_size=4, steps=300,
                               stages="student")
    # XFeat's confidence w = (1 - dustbin) x reliability has median ~0.12 and 75th
    # percentile ~0.27 on real photos; the paper's tau_d = 0.65 (set for SiLK's sigmoid)
    # would select almost nothing, so we keep roughly the top quarter.
    c.loss.tau_d = 0.25
    c.loss.temperature = 0.1
    # XFeat's w is per 8x8 cell; the 65-way cell distribution (which pixel of the cell)
    # and the reliability head are distilled by an extra SoftBCE-style term.
    c.loss.cell_detector_weight = 1.0
    c.eval.size = (384, 512)
    if a.chain not in (0, 1, 2):
        raise ValueError(f"chain={a.chain}: the chain has phases 1 and 2")
    if a.chain:
        c.train.eval_every = 0
        c.eval.num_pairs = 0
        if a.method == "asymloc":
            c.loss.tau_desc = 0.0
    if a.anneal and a.chain != 2:
        raise ValueError("anneal decays phase 2's learning rate; it needs chain=2")
    if a.chain == 2:
        c.data.crop = (256, 256)
        c.data.batch_size = 2
        c.loss.num_positions = 1024
        if a.anneal:
            c.opt.schedule = "cosine"
            c.opt.end_lr_frac = 0.0
    return config_lib.apply_variant(c, a, smoke_crop=(64, 64))


def sweep():
    return [{"loss.lambda_kd": lam} for lam in (0.0, 1.0, 2.0, 4.0)]
