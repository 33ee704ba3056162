"""Distributed training on the CPU: ``torchrun --nproc_per_node 2`` with gloo runs ``repose-warp train``, and its
averaged gradient equals the mean of the two ranks' gradients computed here in one process."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from repose_warp import training as T

from conftest import LINEMOD, linemod_path

ROOT = Path(__file__).resolve().parents[1]


def config(out, stage):
    return T.TrainConfig(objects=["ape"], data=str(LINEMOD), steps=1, feature_steps=1 if stage == "features" else 0,
                         stage=stage, batch_size=2, crop=64, image_scale=0.5, width=8, iterations=2, eval_samples=0,
                         checkpoint_every=1, device="cpu", out=str(out), lr=1e-3)


def reference_first_moment(cfg):
    """Adam's first moment after one step, 0.1 * the clipped mean of rank 0's and rank 1's gradients."""
    torch.manual_seed(cfg.seed)
    model, gen0, _ = T.build(cfg, rank=0)
    _, gen1, _ = T.build(cfg, rank=1)
    model.train()
    grads = []
    for gen in (gen0, gen1):
        model.zero_grad(set_to_none=True)
        batch = gen.batch(0, cfg.batch_size)
        loss, _ = T.stage_loss(model, batch, cfg, cfg.stage)
        loss.backward()
        grads.append([None if p.grad is None else p.grad.clone() for p in model.parameters()])
    for p, g0, g1 in zip(model.parameters(), *grads):
        p.grad = None if g0 is None and g1 is None else (
            (g0 if g0 is not None else 0) + (g1 if g1 is not None else 0)) / 2
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    return [None if p.grad is None else 0.1 * p.grad for p in model.parameters()]


@pytest.mark.parametrize("stage", ["features", "refine"])
def test_two_rank_step_averages_the_ranks_gradients(tmp_path, stage):
    linemod_path(1)
    out = tmp_path / "run"
    cfg = config(out, stage)
    args = ["--objects", "ape", "--data", str(LINEMOD), "--steps", "1", "--feature-steps", str(cfg.feature_steps),
            "--stage", stage, "--batch-size", "2", "--crop", "64", "--image-scale", "0.5", "--width", "8",
            "--iterations", "2", "--eval-samples", "0", "--checkpoint-every", "1", "--device", "cpu",
            "--out", str(out), "--lr", "1e-3"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(29400 + (os.getpid() % 500)), "-m", "repose_warp.cli", "train", *args],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    state = torch.load(out / "last.pt", weights_only=True)
    assert state["step"] == 1 and state["stage"] == stage
    moments = state["optimizer"]["state"]
    expected = reference_first_moment(cfg)
    compared = 0
    for index, ref in enumerate(expected):
        if ref is None:
            assert index not in moments or not moments[index]["exp_avg"].abs().sum() > 0
            continue
        got = moments[index]["exp_avg"]
        # float32 sums in another order (gloo's all-reduce): relative error of the whole tensor
        rel = float((got - ref).norm() / ref.norm().clamp(min=1e-30))
        assert rel < 1e-4, (index, rel)
        compared += 1
    assert compared > 50  # the U-Net's parameters, at least
    assert not (out / "rank1").exists() and sorted(p.name for p in out.iterdir()) == [
        "config.json", "last.pt", "loss_curve.png"]  # rank 0 alone wrote the outputs
