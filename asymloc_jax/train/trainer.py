r"""Training entry point: `python -m asymloc_jax.train --config experiments/silk.py`.

    python -m asymloc_jax.train --config experiments/xfeat.py:smoke --workdir runs/x \
        --config.loss.lambda_kd=1

Stages (config.stages): `teacher` trains a teacher from scratch with the Standard
objective; `student` distils the config's student against the frozen teacher with
`loss.method`. Restarting with the same workdir resumes each stage at its last
checkpoint; a finished stage is skipped. The workdir ends with config.json,
metrics.jsonl, results.json and export/student.{msgpack,json} (`load_extractor(workdir)`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time

import jax
import jax.numpy as jnp

from asymloc_jax import cli, data, outputs
from asymloc_jax.train import checkpointing, config_lib, distributed
from asymloc_jax.models import presets, registry
from asymloc_jax.nets import native
from asymloc_jax.train import sharding
from asymloc_jax.models import shipped
from asymloc_jax.train import train_step as ts
from asymloc_jax.train import validation

log = logging.getLogger("asymloc_jax.train")


class NonFiniteLoss(FloatingPointError):
    pass


class MetricWriter:
    """metrics.jsonl (+ TensorBoard when tensorboardX is installed)."""

    def __init__(self, workdir, prefix, resume_step=0):
        self.path = os.path.join(workdir, "metrics.jsonl")
        self.prefix = prefix
        self._drop_replayed(resume_step)
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(os.path.join(workdir, "tb", prefix))
        except ImportError:
            self.tb = None

    def _drop_replayed(self, resume_step):
        """Removes this stage's lines past `resume_step` (logged after the checkpoint the
        run resumes from, so the replayed steps would repeat them): one line per step."""
        if not os.path.exists(self.path):
            return
        with open(self.path) as f:
            lines = f.readlines()
        keep = []
        for ln in lines:
            try:
                rec = json.loads(ln)
            except json.JSONDecodeError:  # a line cut off by a kill
                continue
            if rec.get("stage") == self.prefix and rec.get("step", 0) > resume_step:
                continue
            keep.append(ln if ln.endswith("\n") else ln + "\n")
        if keep != lines:
            from asymloc_jax import outputs

            with outputs.atomic_path(self.path) as tmp, open(tmp, "w") as f:
                f.writelines(keep)

    def write(self, step, metrics):
        rec = {"stage": self.prefix, "step": int(step), **{k: float(v) for k, v in
                                                            metrics.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.tb:
            for k, v in metrics.items():
                self.tb.add_scalar(f"{self.prefix}/{k}", float(v), step)


def _to_dict(cfg):
    return json.loads(cfg.to_json_best_effort())


def load_teacher(cfg, workdir):
    """Frozen teacher variables (models.registry): a training workdir's export
    (`teacher.checkpoint` a folder, or its `teacher/` stage), an official weights file
    (`teacher.checkpoint` a file), the pretrained XFeat, or this run's own teacher
    stage (`<workdir>/teacher`)."""
    preset = cfg.teacher.preset
    ckpt = cfg.teacher.checkpoint
    if ckpt:
        if os.path.isdir(ckpt):
            for sub in ("", "teacher"):
                p = os.path.join(ckpt, sub)
                if os.path.exists(os.path.join(p, "export", "student.json")):
                    return registry.resolve(p)[1]
            raise FileNotFoundError(f"teacher.checkpoint {ckpt!r} holds no exported model")
        return registry.resolve(preset, weights=ckpt)[1]
    if preset == "xfeat":
        return registry.resolve("xfeat")[1]
    return registry.resolve(os.path.join(workdir, "teacher"))[1]


def export(directory, preset, variables, card):
    shipped_dir = os.path.join(directory, "export")
    shipped.save("student", {"params": variables["params"],
                             "batch_stats": variables.get("batch_stats", {})},
                 {"preset": preset, **card}, directory=shipped_dir)


def data_sources(cfg):
    """(training source, validation source or None, {"train": .., "eval": ..} file-set
    records) of a config; raises naming a missing folder or list, an unknown split or
    missing files, before anything else is done."""
    train_src = data.training_source(cfg.data)
    val_src = validation.validation_source(cfg) if cfg.eval.num_pairs else None
    files = {"train": train_src.record()}
    if val_src is not None:
        files["eval"] = val_src.record()
    return train_src, val_src, files


def run_stage(cfg, stage, workdir, *, mesh=None, stop_after=None, sources=None):
    """Trains one stage; returns the final variables. `stop_after` simulates a crash.
    `sources`: data_sources(cfg), when the caller has it already."""
    is_teacher = stage == "teacher"
    stage_dir = os.path.join(workdir, "teacher") if is_teacher else workdir
    os.makedirs(stage_dir, exist_ok=True)
    preset = cfg.teacher.preset if is_teacher else cfg.student.preset
    scfg = cfg.teacher_train if is_teacher else cfg.train
    card_path = os.path.join(stage_dir, "export", "student.json")
    if os.path.exists(card_path) and stop_after is None:
        with open(card_path) as f:
            finished = json.load(f).get("steps", 0)
        if finished >= scfg.steps:
            log.info("stage %s already finished in %s; skipping", stage, stage_dir)
            from asymloc_jax.models import workdir as workdir_lib

            return workdir_lib.load(stage_dir)[1]
        log.info("stage %s finished %d steps; continuing to %d", stage, finished,
                 scfg.steps)
    loss_cfg = cfg.loss.copy_and_resolve_references()
    if is_teacher:
        with loss_cfg.unlocked():
            loss_cfg.method = "standard"
    net, family = presets.build(preset)
    teacher_net, teacher_vars = None, None
    if loss_cfg.method != "standard":
        teacher_net, tfam = presets.build(cfg.teacher.preset)
        if tfam.name != family.name:
            raise ValueError(f"student {preset} ({family.name}) and teacher "
                             f"{cfg.teacher.preset} ({tfam.name}) are different families")
        if net.desc_dim != teacher_net.desc_dim:
            raise ValueError("student and teacher descriptor dimensions differ")
        teacher_vars = load_teacher(cfg, workdir)
    mesh = mesh or sharding.make_mesh()
    if mesh.devices.size > 1:  # the CPU kernel is a custom call, which GSPMD cannot split
        net, teacher_net = native.without_kernel(net), native.without_kernel(teacher_net)
    main = distributed.is_main()
    rows = sharding.local_rows(mesh, cfg.data.batch_size)
    opt_cfg = cfg.opt if not is_teacher else cfg.teacher_opt
    tx = ts.make_optimizer(opt_cfg, scfg.steps)
    lr_at = ts.make_schedule(opt_cfg, scfg.steps)
    variables = presets.init_variables(preset, seed=cfg.seed, size=tuple(cfg.data.crop))
    if not is_teacher and cfg.student.init:
        variables = init_from(cfg.student.init, preset, variables,
                              partial=cfg.student.init_partial)
    elif not is_teacher and getattr(net, "kpt_frozen", False):
        variables = with_teacher_keypoints(variables, teacher_vars, preset)
    # replicated over every device of every process before the restore, so that Orbax
    # restores into that layout whatever the process count of the run that saved it
    state = sharding.replicate(ts.create_train_state(variables, tx, cfg.seed), mesh)
    ckpt = checkpointing.Checkpointer(os.path.join(stage_dir, "ckpt"), keep=scfg.keep)
    state, start = ckpt.restore_or(state)
    if start and main:  # printed: absl's verbosity (WARNING, for orbax) hides INFO records
        print(f"resumed {stage} at step {start} from {ckpt.directory}", flush=True)
    step_fn, rep = ts.jit_train_step(student_net=net, teacher_net=teacher_net,
                                     family=family, tx=tx, loss_cfg=loss_cfg, mesh=mesh,
                                     data_cfg=cfg.data)
    teacher_host = teacher_vars
    if teacher_vars is not None:
        teacher_vars = sharding.replicate(teacher_vars, mesh)
    source, val_src, files = sources or data_sources(cfg)
    total = scfg.steps
    if stop_after is None and scfg.stop_after:
        stop_after = start + scfg.stop_after
    stop = total if stop_after is None else min(total, stop_after)
    writer = MetricWriter(workdir, stage, resume_step=start) if main else None
    val = (validation.Validator(cfg, preset, teacher_host if not is_teacher else None,
                                source=val_src) if main else None)
    prefetch = data.Prefetcher(source, cfg.seed, cfg.data.batch_size, cfg.data.crop, start,
                               stop, workers=cfg.data.workers, rows=rows)
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc=f"{stage} {preset}", unit="step",
               disable=not (cfg.progress and main), dynamic_ncols=True)
    t0, seen = time.perf_counter(), 0
    last_good = start
    try:
        for step, batch in prefetch:
            state, metrics = step_fn(state, teacher_vars,
                                     sharding.shard_batch(batch, mesh, cfg.data.batch_size))
            seen += cfg.data.batch_size
            done = step + 1
            if done % scfg.log_every == 0 or done == stop:
                m = sharding.to_host(metrics)
                if not all(math.isfinite(float(v)) for v in m.values()):
                    raise NonFiniteLoss(
                        f"non-finite loss at step {done} of stage {stage} "
                        f"({ {k: float(v) for k, v in m.items()} }); last good checkpoint "
                        f"is step {ckpt.latest_step()} in {ckpt.directory}")
                rate = seen / (time.perf_counter() - t0)
                m["pairs_per_s"] = rate
                m["lr"] = float(lr_at(step))  # the rate this step's update used
                if main:
                    writer.write(done, m)
                bar.set_postfix(loss=f"{float(m['loss']):.3f}", pairs_s=f"{rate:.1f}")
            if done % scfg.ckpt_every == 0 or done == stop:
                ckpt.save(done, state)  # every process: Orbax writes cooperatively
                last_good = done
            if scfg.eval_every and done % scfg.eval_every == 0 and done != total and main:
                host = sharding.to_host(state)
                res = val.run(host.replace(params=ts.averaged_params(host)))
                writer.write(done, res)
            bar.update(1)
    finally:
        bar.close()
        prefetch.close()
        ckpt.wait()
    if main:
        log.info("stage %s reached step %d (checkpoint %s)", stage, last_good,
                 ckpt.directory)
    ckpt.close()
    if stop < total:
        return None
    host = sharding.to_host(state)
    final = {"params": ts.averaged_params(host), "batch_stats": host.batch_stats}
    if main:
        results = val.run(host.replace(params=final["params"]))
        writer.write(total, results)
        export(stage_dir, preset, final, {"teacher": cfg.teacher.preset, "stage": stage,
                                          "method": loss_cfg.method, "steps": total,
                                          "metrics": results, "config": _to_dict(cfg),
                                          "data_files": files,
                                          "config_changes": read_config_changes(workdir),
                                          "bad_images_skipped": source.bad})
    distributed.barrier(f"export {stage}")  # the next stage may read this export
    return final


def with_teacher_keypoints(variables, teacher_vars, preset):
    """A fresh student whose preset has the teacher's frozen keypoint branch
    (`kpt_frozen`): its `keypoint_*` variables (params and BatchNorm statistics) replaced
    by the teacher's, which must have the same shapes."""
    if teacher_vars is None:
        raise ValueError(f"{preset} takes its keypoint branch from the teacher; "
                         f"loss.method 'standard' trains without one")
    out = {}
    for col, tree in variables.items():
        tree = dict(tree)
        for name in [k for k in tree if k.startswith("keypoint_")]:
            src = teacher_vars.get(col, {}).get(name)
            if src is None or jax.tree.map(jnp.shape, src) != jax.tree.map(
                    jnp.shape, tree[name]):
                raise ValueError(f"{preset}: the teacher's {col}/{name} does not fit the "
                                 f"student's frozen keypoint branch")
            tree[name] = jax.tree.map(lambda a, b: jnp.asarray(a, b.dtype), src, tree[name])
        out[col] = tree
    log.info("%s: keypoint branch copied from the teacher (frozen)", preset)
    return out


def init_from(source, preset, like, partial=False):
    """Student variables from a workdir or shipped student of the same preset.

    partial=True (`student.init_partial`): the source may be another preset of the same
    family (e.g. a new stem on a trained network); every variable whose path and shape
    match is copied, the others keep their fresh values of `like` and are logged.
    """
    from flax.traverse_util import flatten_dict, unflatten_dict

    got, src_vars, _ = registry.resolve(source)
    if partial:
        fam = presets.get_preset(preset).family
        src_fam = presets.get_preset(got).family if got in presets.PRESETS else None
        if src_fam != fam:
            raise ValueError(f"student.init {source!r} is a {got} model, not of the "
                             f"{fam} family of {preset}")
        src = flatten_dict({k: src_vars.get(k, {}) for k in like})
        flat = flatten_dict(like)
        fresh = {k for k, a in flat.items()
                 if k not in src or tuple(src[k].shape) != tuple(a.shape)}
        if len(fresh) == len(flat):
            raise ValueError(f"student.init {source!r}: no variable of {got} fits {preset}")
        v = unflatten_dict({k: (a if k in fresh else src[k]) for k, a in flat.items()})
        log.warning("student initialised from %s (%s); fresh: %s", source, got,
                    ", ".join(sorted("/".join(k) for k in fresh)) or "none")
        return jax.tree.map(lambda a, b: jnp.asarray(a, b.dtype), v, like)
    if got != preset:
        raise ValueError(f"student.init {source!r} is a {got} model, not {preset} "
                         f"(student.init_partial=True copies the variables that fit)")
    v = {k: src_vars[k] for k in like}
    if jax.tree.structure(v) != jax.tree.structure(like):
        raise ValueError(f"student.init {source!r}: variables do not fit {preset}")
    log.info("student initialised from %s", source)
    return jax.tree.map(lambda a, b: jnp.asarray(a, b.dtype), v, like)


CHANGES_FILE = "config_changes.jsonl"
# settings that change how a run is shown or fed, not what it computes
_NOT_RECIPE = ("progress", "data.workers", "data.cache_mb", "train.stop_after",
               "eval.report_val_pairs",
               "teacher_train.stop_after", "dist.coordinator", "dist.num_processes",
               "dist.process_id", "dist.auto", "dist.timeout_s")


def config_changes(old, new, prefix=""):
    """{dotted key: [old, new]} of the settings that differ between two config dicts
    (a key on one side only has None on the other), leaving out _NOT_RECIPE."""
    out = {}
    for k in sorted(set(old) | set(new)):
        key = f"{prefix}{k}"
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out.update(config_changes(a, b, key + "."))
        elif a != b and key not in _NOT_RECIPE:
            out[key] = [a, b]
    return out


def _latest_steps(workdir):
    """{stage: last checkpointed step} of the stages with checkpoints in `workdir`."""
    out = {}
    for stage, d in (("teacher", os.path.join(workdir, "teacher", "ckpt")),
                     ("student", os.path.join(workdir, "ckpt"))):
        steps = [int(n) for n in os.listdir(d) if n.isdigit()] if os.path.isdir(d) else []
        if steps:
            out[stage] = max(steps)
    return out


def record_config_changes(cfg, workdir):
    """When `workdir` already holds checkpoints of a run whose config.json differs from
    `cfg` (a ConfigDict or the config_record dict; a resume or extension with other settings), logs the differences as a
    warning and appends them, with the steps they take effect at, to
    config_changes.jsonl: the exported card's `config` is the last config, so this
    file is what tells that a student was trained under more than one. Returns the
    changes ({} when none)."""
    path = os.path.join(workdir, "config.json")
    steps = _latest_steps(workdir)
    if not (os.path.exists(path) and steps):
        return {}
    with open(path) as f:
        old = json.load(f)
    new = cfg if isinstance(cfg, dict) else _to_dict(cfg)
    changes = config_changes(old, new)
    if changes:
        log.warning("resuming %s (checkpoints at %s) with changed settings: %s", workdir,
                    steps, "; ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items()))
        with open(os.path.join(workdir, CHANGES_FILE), "a") as f:
            f.write(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                "from_steps": steps, "changes": changes}) + "\n")
    return changes


def read_config_changes(workdir):
    """The records of config_changes.jsonl, oldest first ([] when none)."""
    path = os.path.join(workdir, CHANGES_FILE)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def config_record(cfg, files):
    """What config.json holds: the config and the file-set records of its data."""
    return {**_to_dict(cfg), "data_files": files}


def check_loop(cfg):
    """Raises naming the key when a stage's loop counts (config.train and
    config.teacher_train) cannot run: steps, log_every, ckpt_every and keep >= 1,
    eval_every and stop_after >= 0; also eval.ransac_orders >= 1, so that a bad value
    fails before training rather than at the first validation."""
    checks = [(name, key, least) for name in ("train", "teacher_train")
              for key, least in (("steps", 1), ("log_every", 1), ("ckpt_every", 1),
                                 ("keep", 1), ("eval_every", 0), ("stop_after", 0))]
    for name, key, least in checks + [("eval", "ransac_orders", 1)]:
        v = cfg[name][key]
        if not isinstance(v, int) or isinstance(v, bool) or v < least:
            raise ValueError(f"{name}.{key} must be an integer >= {least}, got {v!r}")


def train_and_evaluate(cfg, workdir, *, stop_after=None):
    check_loop(cfg)
    sources = data_sources(cfg)  # bad data keys fail here, before the workdir exists
    record = config_record(cfg, sources[2])
    distributed.check_agreement(record)
    if distributed.is_main():
        os.makedirs(workdir, exist_ok=True)
        record_config_changes(record, workdir)
        outputs.write_json(os.path.join(workdir, "config.json"), record)
    distributed.barrier("config.json")
    stages = [s.strip() for s in cfg.stages.split(",") if s.strip()]
    for s in stages:
        if s not in ("teacher", "student"):
            raise ValueError(f"unknown stage {s!r} in config.stages (teacher, student)")
    out = None
    for s in stages:
        out = run_stage(cfg, s, workdir, stop_after=stop_after, sources=sources)
        if out is None:
            return None
    if not distributed.is_main():
        return out, ""
    summary = validation.summary_table(workdir)
    if cfg.eval.reference and "student" in stages and cfg.eval.num_pairs:
        summary += "\n" + reference_rows(cfg, workdir, sources[1])
    if cfg.eval.figure and "student" in stages and cfg.eval.num_pairs:
        summary += f"\n\nmatch figure (tt / st / ss on validation pair 0): " \
                   f"{match_figure(cfg, workdir, sources[1])}"
    if cfg.eval.report_val_pairs and "student" in stages:
        summary += "\n\n" + pipeline_report(cfg, workdir)
    return out, summary


def pipeline_report(cfg, workdir):
    """The closing table of eval.report_val_pairs (evaluation/compare.share_report), or
    a line saying why it is missing (no ../shared beside the repository)."""
    from asymloc_jax.evaluation import sets as eval_sets
    from asymloc_jax.evaluation import compare

    shared = eval_sets.default_shared()
    if not os.path.isdir(os.path.join(shared, "data", "photos")):
        return (f"(no benchmark report: the real pairs and the val photos are not at "
                f"{shared})")
    models = {"trained": workdir}
    if cfg.eval.reference:
        models["reference " + cfg.eval.reference] = cfg.eval.reference
    md = compare.share_report(models, shared=shared, val_pairs=cfg.eval.report_val_pairs)
    return ("Benchmark protocol (evaluate compare: 2,048 sub-pixel keypoints, each image "
            "at its own size, RANSAC 3 px over 16 orders): the real planar pairs and the "
            f"first {cfg.eval.report_val_pairs} val pairs; st and ss as shares of tt, "
            "+- the paired s.e.\n\n" + md)


def reference_rows(cfg, workdir, val_source):
    """Table rows (st, ss) of cfg.eval.reference on this run's validation pairs."""
    import asymloc_jax

    ref = cfg.eval.reference
    v = validation.Validator(cfg, None, load_teacher(cfg, workdir), source=val_source)
    ext = asymloc_jax.load_extractor(ref, max_num_keypoints=cfg.eval.max_keypoints)
    m = v.evaluate(ext, v._extractor(cfg.teacher.preset, v.teacher_vars))
    steps = ext.info.get("total_steps", ext.info.get("steps", "?"))
    lines = []
    for combo, label in (("st", "student query, teacher map (st)"),
                         ("ss", "student-student (ss)")):
        cells = [f"{m[f'val_{combo}_acc@{t}']:.3f}" for t in (1, 3, 5)] + [
            f"{m[f'val_{combo}_mma@3']:.3f}", f"{m[f'val_{combo}_matches']:.0f}"]
        lines.append(f"| reference {ref} ({steps} steps) | {label} | " + " | ".join(cells)
                     + " |")
    return "\n".join(lines)


def match_figure(cfg, workdir, val_source):
    """<workdir>/matches.png: teacher-teacher, student-teacher and student-student MNN
    matches of validation pair 0, correct ones (<= 3 px under its H) in green."""
    import asymloc_jax
    from asymloc_jax.reporting import report

    pair = validation.validation_pairs(cfg, val_source)[0]
    from asymloc_jax.models.extractor import Extractor

    teacher = Extractor(cfg.teacher.preset, load_teacher(cfg, workdir))
    student = asymloc_jax.load_extractor(workdir)
    return report.match_figure(pair["image_a"][..., 0], pair["image_b"][..., 0],
                               pair["H_ab"], teacher, student,
                               os.path.join(workdir, "matches.png"),
                               max_keypoints=cfg.eval.max_keypoints)


def main(argv):
    from absl import flags

    cfg = flags.FLAGS.config
    workdir = flags.FLAGS.workdir or os.path.join("runs", cfg.name)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax is chatty at INFO
    distributed.initialize(cfg.dist)  # before anything touches a device
    main_process = distributed.is_main()
    if main_process:
        print(f"workdir: {os.path.abspath(workdir)}", flush=True)
    try:
        res = train_and_evaluate(cfg, workdir)
    except NonFiniteLoss as e:
        print(f"ERROR: {e}", file=sys.stderr)
        return 3
    distributed.finish(cfg.dist)
    if not main_process:
        return 0
    if res is None:
        print("stopped after a checkpoint (train.stop_after); run the same command to "
              "resume")
        return 0
    print(res[1])
    print(f"done; student in {os.path.abspath(workdir)} "
          f"(asymloc_jax.load_extractor({workdir!r}))")
    return 0


def _run(argv=None):
    """`python -m asymloc_jax.train`: flags and config checked in one line (exit 2) before
    anything else; `--debug` keeps tracebacks."""
    from absl import flags
    from ml_collections import config_flags

    argv = list(sys.argv if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    config_flags.DEFINE_config_file("config", None, "experiment config file",
                                    lock_config=True)
    flags.DEFINE_string("workdir", None, "output folder (default runs/<config.name>)")
    flags.mark_flags_as_required(["config"])
    prog = "python -m asymloc_jax.train"
    try:
        rest = flags.FLAGS(argv)
        flags.FLAGS.config.name  # noqa: B018 - a config file is loaded lazily: load it now
    except Exception as e:  # noqa: BLE001 - every failure here is the command line's
        if debug:
            raise
        cause = e.__cause__ or e.__context__
        msg = config_lib.flag_error(e)
        if cause is not None and "Did you mean" in str(cause) and "Did you mean" not in msg:
            msg += "; " + config_lib.flag_error(cause)
        if "Did you mean" in msg and msg.startswith("'"):
            msg = f"unknown config key {msg}"
        print(f"{prog}: error: {msg}", file=sys.stderr)
        sys.exit(2)
    sys.exit(cli.run(main, rest[1:] + (["--debug"] if debug else []), prog=prog))


if __name__ == "__main__":
    _run()
