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
from .config import TrainConfig
from .loss import compute_loss
from .report import Progress, evaluate, save_loss_curve, save_overlays

logger = logging.getLogger("repose_warp.train")

__all__ = ["build", "train"]


def build(config: TrainConfig):
    """(model, training generator, held-out generator) for ``config`` (validated first)."""
    from ..data.linemod import default_models_dir, linemod_meshes
    from ..data.synthetic import SyntheticGenerator
    from ..images import read_image
    from ..models import RePOSE

    config.validate()
    meshes, symmetric = linemod_meshes(config.data or default_models_dir(), config.objects)
    backgrounds = [read_image(config.background)] if config.background else []
    # the loop the training evidence was measured with: damped Gauss-Newton steps at full resolution, zero-padded
    # gradient, no information checks (the robust loop is not yet measured in training)
    model = RePOSE(meshes, channels=config.channels, iterations=config.iterations, width=config.width,
                   region=config.region, step_control=False, pyramid=(1,), robust="none", border="zero",
                   min_gradient=0.0, min_rcond=0.0).to(config.device)
    train_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop, config.seed,
                                   config.device, config.image_scale)
    eval_gen = SyntheticGenerator(meshes, config.preset, backgrounds, symmetric, config.crop, config.eval_seed,
                                  config.device, config.image_scale)
    return model, train_gen, eval_gen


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
    :func:`~repose_warp.training.checkpoint.resume_changes` for which options may differ)."""
    torch.manual_seed(config.seed)
    model, train_gen, eval_gen = build(config)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_halve_every, gamma=0.5)
    step, losses = 0, []
    if resume:
        state = load_checkpoint(resume, map_location=config.device)
        changes = resume_changes(state.get("config", {}), dataclasses.asdict(config))
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, losses = int(state["step"]), list(state["losses"])
        if changes:
            _apply_schedule(opt, sched, config, step)
            logger.info("resume: honouring %s; learning rate now %.3g", ", ".join(
                f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items()), opt.param_groups[0]["lr"])
        logger.info("resumed from %s at step %d", resume, step)
    os.makedirs(config.out, exist_ok=True)
    atomic_write_bytes(os.path.join(config.out, "config.json"),
                       json.dumps(dataclasses.asdict(config), indent=1).encode(), overwrite=True)

    def save(tag):
        save_checkpoint({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                         "step": step, "losses": losses, "config": dataclasses.asdict(config)},
                        os.path.join(config.out, f"{tag}.pt"))
        save_loss_curve(losses, os.path.join(config.out, "loss_curve.png"))

    bar = Progress(config.steps, step) if progress else None
    model.train()
    started = time.time()
    while step < config.steps:
        if config.max_minutes > 0 and time.time() - started > 60 * config.max_minutes:
            logger.info("stopping at step %d: --max-minutes %.1f reached", step, config.max_minutes)
            save("last")
            break
        batch = train_gen.batch(step, config.batch_size)
        loss, stats, _ = compute_loss(model, batch, config.alpha, config.iterations, config.diff_region,
                                      config.add_loss)
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss) and loss.requires_grad:
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
        sched.step()
        step += 1
        losses.append(stats["loss"])
        if bar:
            bar.update(loss=stats["loss"], add_mm=stats["add_mm"], init_mm=stats["add0_mm"])
        if step % config.checkpoint_every == 0 or step == config.steps:
            save("last")
    if bar:
        bar.close()
    summary = {"steps": step, "losses": losses}
    if config.eval_samples > 0:
        summary["eval"] = evaluate(model, eval_gen, config.eval_samples, config.batch_size, config.iterations)
        atomic_write_bytes(os.path.join(config.out, "eval.json"), json.dumps(summary["eval"], indent=1).encode(),
                           overwrite=True)
        logger.info("held-out: %s", json.dumps(summary["eval"]))
        save_overlays(model, eval_gen, os.path.join(config.out, "eval_overlays.png"), min(6, config.eval_samples),
                      config.iterations)
    summary["model"] = model
    return summary
