"""The training loop: build the model and the synthetic streams, train with Adam, checkpoint, evaluate."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time

import torch

from ..files import atomic_write_bytes
from .checkpoint import load_checkpoint, resume_changes, save_checkpoint
from .config import REFINE_FIELDS, TrainConfig
from .loss import stage_loss
from .optimizer import OptimizerStep, make_optimizer
from .prefetch import make_prefetcher
from .report import Progress, evaluate, save_loss_curve, save_overlays

logger = logging.getLogger("repose_warp.train")

__all__ = ["build", "load_init_weights", "train"]


def build(config: TrainConfig, rank: int = 0, device: str | None = None):
    """(model, training generator, held-out generator) for ``config`` (validated first); ``rank`` picks the
    training stream of a distributed run (seed ``config.seed + RANK_SEED_STRIDE * rank``), ``device`` overrides
    ``config.device`` (a rank's own GPU)."""
    from .distributed import RANK_SEED_STRIDE
    from ..data.linemod import default_models_dir, linemod_meshes
    from ..data.synthetic import SyntheticGenerator
    from ..images import read_image
    from ..models import RePOSE

    config.validate()
    meshes, symmetric = linemod_meshes(config.data or default_models_dir(), config.objects)
    backgrounds = [read_image(config.background)] if config.background else []
    # the default (robust) loop, with the mask head's mask as the target mask
    device = device or config.device
    model = RePOSE(meshes, channels=config.channels, iterations=config.iterations, width=config.width,
                   amp=config.amp, texture_init=config.texture_init, region=config.region).to(device)
    model.input_crop, model.input_image_scale = config.crop, config.image_scale
    if config.encoder_weights:
        ignored = model.load_encoder_weights(config.encoder_weights)
        logger.info("encoder initialised from %s (ignored: %s)", config.encoder_weights, ", ".join(ignored) or "none")
    if config.amp and torch.device(device).type == "cuda":
        model.unet.to(memory_format=torch.channels_last)
    model.unet_train_graph, model.lm_graph = config.unet_graph, config.lm_graph
    train_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop,
                                   config.seed + RANK_SEED_STRIDE * rank, device, config.image_scale,
                                   balanced=config.balanced_batches)
    if config.lm_graph and len(meshes) > 1 and not config.balanced_batches:
        logger.warning("--lm-graph with %d objects: each new mix of objects in a batch builds and captures a new "
                       "refiner; --balanced-batches keeps one layout", len(meshes))
    eval_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop, config.eval_seed,
                                  device, config.image_scale)
    return model, train_gen, eval_gen


def load_init_weights(model, source: str, models_dir: str | None = None) -> None:
    """Copy every weight of a whole model into ``model`` (``TrainConfig.init_weights``): a shipped model's name or a
    ``repose-warp train`` checkpoint. The step gains are left out (training runs with gains of 1 and refits them),
    and so is a depth head.
    ``models_dir``: the LineMOD models folder the source's meshes are read from (default: the data folder).

    Raises:
        ValueError: the source's objects (names and vertex counts), width, channels or texture initialisation
        differ from ``model``'s (the weights would not be the same tensors), or its file is not a model.
    """
    from .. import pretrained

    if not os.path.isfile(source) and source not in pretrained.available():
        raise ValueError(f"init_weights: {source!r} is neither a file nor a shipped model "
                         f"(available: {', '.join(pretrained.available())})")
    src = pretrained.load(source, device="cpu", models_dir=models_dir)
    mine, theirs = model.architecture(), src.architecture()
    differ = [k for k in ("objects", "channels", "width", "texture_init") if mine[k] != theirs[k]]
    if differ:
        raise ValueError("init_weights: " + source + " differs from this run's model in " + ", ".join(
            f"{k} ({theirs[k]!r} there, {mine[k]!r} here)" for k in differ))
    # the depth head is left out too: it reads the outputs of the weights about to be trained (train-depth refits it)
    state = {k: v for k, v in src.state_dict().items() if k != "step_gain" and not k.startswith("depth_head.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if k != "step_gain"]
    if missing or unexpected:  # the same architecture fields with other tensors: a damaged or foreign file
        raise ValueError(f"init_weights: {source} does not fit this run's model (missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]})")
    logger.info("weights initialised from %s", source)


def _apply_schedule(opt, sched, config: TrainConfig, step: int):
    """Make a restored optimiser and scheduler follow ``config``'s lr and halving period from ``step`` on."""
    sched.step_size = config.lr_halve_every
    lr = config.lr * 0.5 ** (step // config.lr_halve_every)
    sched.base_lrs = [config.lr for _ in opt.param_groups]
    for group in opt.param_groups:
        group["initial_lr"], group["lr"] = config.lr, lr
    sched._last_lr = [lr for _ in opt.param_groups]


def train(config: TrainConfig, resume: str | None = None, progress: bool = True) -> dict:
    """Train and return a summary (losses, evaluation). Writes checkpoints, ``config.json`` and
    ``loss_curve.png`` into ``config.out``; ``resume`` continues from a checkpoint (see
    :func:`~repose_warp.training.checkpoint.resume_changes` for which options may differ).

    Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank trains on its own stream through DistributedDataParallel
    and rank 0 writes the outputs (see :mod:`.distributed`)."""
    from .distributed import setup, wrap

    ctx = setup(config.device)
    torch.manual_seed(config.seed)
    model, train_gen, eval_gen = build(config, ctx.rank, ctx.device)
    if config.init_weights and not resume:
        load_init_weights(model, config.init_weights, config.data or None)
    progress = progress and ctx.is_main
    opt = make_optimizer(model, config.lr, ctx.device)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_halve_every, gamma=0.5)
    step, losses = 0, []
    if resume:
        state = load_checkpoint(resume, map_location=ctx.device)
        if "optimizer" not in state:
            raise ValueError(f"resume: {resume} holds no optimiser state (a repose-warp train-depth or calibrate "
                             "output?); start a new run from its weights with --init-weights instead")
        changes = resume_changes(state.get("config", {}), dataclasses.asdict(config), state.get("stage", "refine"))
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        for group in opt.param_groups:  # the implementation follows this run's device, not the checkpoint's
            group["fused"], group["capturable"] = opt.defaults["fused"], opt.defaults["capturable"]
        sched.load_state_dict(state["scheduler"])
        step, losses = int(state["step"]), list(state["losses"])
        if changes:
            _apply_schedule(opt, sched, config, step)
            logger.info("resume: honouring %s; learning rate now %.3g", ", ".join(
                f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items()), opt.param_groups[0]["lr"])
        chosen = {k: (state.get("config", {}).get(k), v) for k, v in dataclasses.asdict(config).items()
                  if k in REFINE_FIELDS and k in state.get("config", {}) and state["config"][k] != v}
        if chosen:
            logger.info("resume: the end-to-end stage uses %s", ", ".join(
                f"{k} {b!r} (the dense-stage checkpoint had {a!r})" for k, (a, b) in chosen.items()))
        logger.info("resumed from %s at step %d (%s stage)", resume, step, state.get("stage", "refine"))
    with torch.no_grad():  # the step gains are refitted at the end; the losses see the LM's own poses
        model.step_gain.fill_(1.0)
    if ctx.is_main:
        os.makedirs(config.out, exist_ok=True)
        atomic_write_bytes(os.path.join(config.out, "config.json"),
                           json.dumps(dataclasses.asdict(config), indent=1).encode(), overwrite=True)
    net = wrap(model, ctx)  # what the losses call: DDP over the model when distributed
    graph_step = config.optimizer_graph and torch.device(ctx.device).type == "cuda" and ctx.world_size == 1
    if config.optimizer_graph and not graph_step:
        logger.info("--optimizer-graph: only for one CUDA process; the optimiser steps eagerly")
    stepper = OptimizerStep(model, opt, graph=graph_step)
    # written with each checkpoint: False while the gains are ones awaiting the end-of-call fit, None without one
    gains_fitted = False if config.calibration_samples > 0 else None

    def save(tag):
        if not ctx.is_main:
            return
        save_checkpoint({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                         "step": step, "losses": losses, "config": dataclasses.asdict(config),
                         "stage": config.stage_at(max(step - 1, 0)), "architecture": model.architecture(),
                         "step_gain_fitted": gains_fitted},
                        os.path.join(config.out, f"{tag}.pt"))
        save_loss_curve(losses, os.path.join(config.out, "loss_curve.png"))

    bar = Progress(config.steps, step) if progress else None
    model.train()
    started = time.time()
    pending = []  # per-step stats as device tensors, read back in groups (no host synchronisation per step)

    def drain():
        if pending:
            keys = list(pending[0][1])
            rows = torch.stack([torch.stack([st[k].float() for k in keys]) for _, st in pending]).cpu().tolist()
            for (stage, _), row in zip(pending, rows):
                losses.append(row[0])
                if bar:
                    bar.update(stage=stage, **dict(zip(keys, row)))
            pending.clear()

    stage = None
    # the next batch is made while this step runs: by a thread on a side stream (CUDA; in line on the CPU), by a
    # worker process (--prefetch-process), or in line (--no-prefetch)
    batches = make_prefetcher(train_gen, config.batch_size, start=step, mode=config.prefetch_mode())
    try:
        while step < config.steps:
            if config.max_minutes > 0 and ctx.any(time.time() - started > 60 * config.max_minutes):
                drain()
                logger.info("stopping at step %d: --max-minutes %.1f reached", step, config.max_minutes)
                save("last")
                break
            if config.stage_at(step) != stage:
                drain()
                stage = config.stage_at(step)
                logger.info("step %d: %s stage", step, stage)
            batch = batches.get(step)
            loss, stats = stage_loss(net, batch, config, stage)
            stepper.zero_grad()
            if loss.requires_grad:
                loss.backward()
                stepper.step()
            sched.step()
            step += 1
            pending.append((stage, stats))
            if len(pending) >= 20:
                drain()
            if step % config.checkpoint_every == 0 or step == config.steps:
                drain()
                save("last")
    finally:
        batches.close()
    drain()
    if bar:
        bar.close()
    summary = {"steps": step, "losses": losses}
    if config.calibration_samples > 0 and ctx.is_main:
        from .calibrate import calibrate

        summary["step_gain"] = calibrate(model, None, config.preset, config.calibration_samples, crop=config.crop,
                                         background=config.background, image_scale=config.image_scale,
                                         batch_size=config.batch_size, progress=progress)
        gains_fitted = True
        save("last")
        model.train()
    if config.eval_samples > 0 and ctx.is_main:
        summary["eval"] = evaluate(model, eval_gen, config.eval_samples, config.batch_size, config.iterations)
        atomic_write_bytes(os.path.join(config.out, "eval.json"), json.dumps(summary["eval"], indent=1).encode(),
                           overwrite=True)
        logger.info("held-out: %s", json.dumps(summary["eval"]))
        save_overlays(model, eval_gen, os.path.join(config.out, "eval_overlays.png"), min(6, config.eval_samples),
                      config.iterations)
    summary["model"] = model
    return summary
