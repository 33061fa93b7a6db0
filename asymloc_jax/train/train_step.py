"""TrainState and the pure train step (jit, donation and sharding are the caller's).

The teacher is data: its variables are an argument, run in inference mode under
`stop_gradient`, never in the state, never optimised or checkpointed.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from asymloc_jax import objectives, pairs
from asymloc_jax.extraction import split_dense  # noqa: F401 (re-used by experiments)


@struct.dataclass
class TrainState:
    step: jax.Array
    params: dict
    batch_stats: dict
    opt_state: optax.OptState
    rng: jax.Array  # base key; per-step keys come from fold_in(rng, step)


def create_train_state(variables, tx, seed):
    params = variables["params"]
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      batch_stats=variables.get("batch_stats", {}),
                      opt_state=tx.init(params), rng=jax.random.key_data(
                          jax.random.key(seed)))


SCHEDULES = ("constant", "cosine", "linear")


def make_schedule(opt_cfg, steps=None):
    """The learning rate as a function of the optimiser step: opt.lr held (`constant`),
    or, after opt.warmup_steps of linear warm-up from 0, decayed to
    opt.lr * opt.end_lr_frac along a half cosine (`cosine`) or a line (`linear`) by step
    opt.decay_steps (0 = `steps`, the stage's train.steps), then held there.

    The count is the optimiser's own (kept in its state and checkpoint), so a resumed
    run continues the schedule, and a run started from `student.init` starts it afresh.
    """
    kind, lr = opt_cfg.schedule, opt_cfg.lr
    if kind not in SCHEDULES:
        raise ValueError(f"unknown opt.schedule {kind!r} ({', '.join(SCHEDULES)})")
    warm = int(opt_cfg.warmup_steps)
    if kind == "constant":
        if warm <= 0:
            return optax.constant_schedule(lr)
        return optax.linear_schedule(0.0, lr, warm)
    total = int(opt_cfg.decay_steps) or int(steps or 0)
    if total <= warm:
        raise ValueError(f"opt.schedule={kind!r} needs decay_steps (or the stage's steps, "
                         f"{steps}) greater than warmup_steps ({warm})")
    end = lr * float(opt_cfg.end_lr_frac)
    if kind == "cosine":
        return optax.warmup_cosine_decay_schedule(0.0, lr, warm, total, end)
    decay = optax.linear_schedule(lr, end, total - warm)
    if warm <= 0:
        return decay
    return optax.join_schedules([optax.linear_schedule(0.0, lr, warm), decay], [warm])


class EmaState(NamedTuple):
    count: jax.Array  # updates seen
    ema: dict  # the moving average of the parameters after each update


def ema_decay_at(decay, count):
    """The decay used for update number `count` (0-based): min(decay, (1 + count) /
    (10 + count)), so that early updates, when the average would still be mostly the
    initial weights, are weighted more (the warm-up of TensorFlow's
    ExponentialMovingAverage with num_updates)."""
    return jnp.minimum(decay, (1.0 + count) / (10.0 + count))


def track_ema(decay):
    """An Optax transformation, last in a chain, that leaves the updates as they are and
    keeps in its state the moving average of the parameters they produce:
    ema <- d * ema + (1 - d) * (params + updates), d = ema_decay_at(decay, count),
    starting from the initial parameters. Living in the optimiser state, the average is
    checkpointed and resumed with it."""
    if not 0.0 < decay < 1.0:
        raise ValueError(f"opt.ema_decay must be in (0, 1) (0 switches it off), got {decay}")

    def init(params):
        # a copy: the same buffers in params and the EMA would be donated twice by a
        # jitted step that donates its state
        return EmaState(jnp.zeros((), jnp.int32),
                        jax.tree.map(lambda p: jnp.array(p, copy=True), params))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("track_ema needs the parameters (tx.update(g, s, params))")
        d = ema_decay_at(decay, state.count)
        ema = jax.tree.map(lambda e, p, u: d * e + (1.0 - d) * (p + u), state.ema, params,
                           updates)
        return updates, EmaState(state.count + 1, ema)

    return optax.GradientTransformation(init, update)


def averaged_params(state):
    """The parameters to validate and export: the moving average of track_ema when the
    optimiser keeps one, else the current parameters."""
    found = [s for s in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(
        x, EmaState)) if isinstance(s, EmaState)]
    return found[0].ema if found else state.params


def make_optimizer(opt_cfg, steps=None):
    """The Optax transformation of opt_cfg (adam / sgd, optional global-norm clipping),
    with make_schedule(opt_cfg, steps) as its learning rate, and track_ema last when
    opt.ema_decay > 0."""
    lr = opt_cfg.lr  # a plain float keeps the optimiser state of constant-rate checkpoints
    if opt_cfg.schedule != "constant" or opt_cfg.warmup_steps:
        lr = make_schedule(opt_cfg, steps)
    if opt_cfg.name == "adam":
        tx = optax.adam(lr, b1=opt_cfg.b1, b2=opt_cfg.b2)
    elif opt_cfg.name == "sgd":
        tx = optax.sgd(lr, momentum=opt_cfg.b1 or None)
    else:
        raise ValueError(f"unknown opt.name {opt_cfg.name!r} (adam, sgd)")
    if opt_cfg.clip_norm and opt_cfg.clip_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(opt_cfg.clip_norm), tx)
    decay = float(opt_cfg.ema_decay)
    if decay:
        tx = optax.chain(tx, track_ema(decay))
    return tx




def _split_ab(tree, b):
    return jax.tree.map(lambda x: x[:b], tree), jax.tree.map(lambda x: x[b:], tree)


def train_step(state, teacher_vars, batch, *, student_net, teacher_net, family, tx,
               loss_cfg, data_cfg=None):
    """One optimisation step over a batch of pairs.

    Args:
      state: TrainState of the student.
      teacher_vars: frozen teacher variables (or None for method 'standard').
      batch: the host's crops {"crop": uint8 [B, h, w]} (data.make_crops), from which
        the pairs of step state.step are made here (pairs.make_batch with data_cfg, the
        config's data block); or ready pairs {image_a/image_b [B, h, w, 1], H_ab
        [B, 3, 3], valid_b [B, h, w]} (notebooks, diagnostics).
    Returns:
      (new_state, metrics dict of scalars).
    """
    if "crop" in batch:
        if data_cfg is None:
            raise ValueError("a batch of crops needs data_cfg (config.data) to make pairs")
        batch = pairs.make_batch(jax.random.wrap_key_data(state.rng), state.step,
                                 batch["crop"], data_cfg)
    b = batch["image_a"].shape[0]
    images = jnp.concatenate([batch["image_a"], batch["image_b"]], axis=0)
    key = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
    keys = jax.random.split(key, b)
    if teacher_vars is not None and loss_cfg.method != "standard":
        t_out = teacher_net.apply(teacher_vars, images, train=False)
        t_arr, tconsts = split_dense(family.dense(teacher_net, t_out))
        t_a, t_b = _split_ab(jax.lax.stop_gradient(t_arr), b)
    else:
        tconsts, t_a, t_b = {}, None, None

    def loss_fn(params):
        s_out, new_vars = student_net.apply(
            {"params": params, "batch_stats": state.batch_stats}, images, train=True,
            mutable=["batch_stats"])
        s_arr, consts = split_dense(family.dense(student_net, s_out))
        s_a, s_b = _split_ab(s_arr, b)

        def one(k, ta, tb, sa, sb, H, vb):
            ta = None if ta is None else {**ta, **tconsts}
            tb = None if tb is None else {**tb, **tconsts}
            return objectives.pair_loss(k, ta, tb, {**sa, **consts}, {**sb, **consts}, H,
                                        vb, cfg=loss_cfg)

        per = jax.vmap(one)(keys, t_a, t_b, s_a, s_b, batch["H_ab"], batch["valid_b"])
        metrics = jax.tree.map(jnp.mean, per)
        return metrics["total"], (metrics, new_vars["batch_stats"])

    (loss, (metrics, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new_state = state.replace(step=state.step + 1, params=params, batch_stats=new_stats,
                              opt_state=opt_state)
    metrics = {**metrics, "loss": loss, "grad_norm": optax.tree.norm(grads)}
    return new_state, metrics


def jit_train_step(*, student_net, teacher_net, family, tx, loss_cfg, mesh, data_cfg=None):
    """(jitted step, replicated sharding): the step as training runs it. State and
    teacher variables are to be placed replicated on `mesh` (`jax.device_put(x, rep)`),
    the batch (crops, with data_cfg = config.data) sharded over its data axis; outputs
    come back replicated and the state is
    donated, so every call after the first reuses one compiled program. The trainer
    and benchmarks/train_step.py both build their step here."""
    from asymloc_jax.train import sharding

    rep = sharding.replicated(mesh)
    fn = jax.jit(functools.partial(train_step, student_net=student_net,
                                   teacher_net=teacher_net, family=family, tx=tx,
                                   loss_cfg=loss_cfg, data_cfg=data_cfg),
                 donate_argnames=("state",), out_shardings=(rep, rep))
    return fn, rep
