"""Thin Orbax CheckpointManager wrapper: atomic saves, last-k kept, exact resume.

A checkpoint holds the student TrainState (params, BatchNorm stats, optimiser state,
base RNG and step); the data iterator's state is the step itself (data.py). Orbax
writes to a temporary directory and renames it when complete, so a crash mid-save
never leaves a half checkpoint as "latest".
"""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    def __init__(self, directory, keep=3):
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep,
                                                                 create=True))

    def latest_step(self):
        return self.manager.latest_step()

    def save(self, step, state, force=False):
        self.manager.save(int(step), args=ocp.args.StandardSave(state), force=force)

    def restore(self, target, step=None):
        step = self.latest_step() if step is None else step
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        try:
            return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except ValueError as e:
            raise ValueError(
                f"checkpoint step {step} in {self.directory} does not fit this run's "
                "training state: the student preset or the optimiser (opt.name, "
                "opt.schedule, opt.warmup_steps, opt.clip_norm, opt.ema_decay) differs "
                "from the run that wrote it. Resume with that run's config, or start a "
                "new workdir with student.init pointing at this one to keep only its "
                "weights") from e

    def restore_or(self, target):
        """(state, step): the latest checkpoint if there is one, else `target`."""
        step = self.latest_step()
        if step is None:
            return target, 0
        return self.restore(target, step), int(step)

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()
