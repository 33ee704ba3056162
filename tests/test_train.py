"""Training: config validation, a tiny CPU run whose loss falls, atomic checkpoints and resuming."""

import json

import numpy as np
import pytest
import torch

from repose_warp import train as T

from conftest import LINEMOD, TEST_DEVICE, linemod_path


def tiny(tmp_path, **over):
    linemod_path(1)
    cfg = dict(objects=["ape"], data=str(LINEMOD), steps=120, batch_size=2, crop=96, width=8, iterations=3,
               eval_samples=8, checkpoint_every=60, device=TEST_DEVICE, out=str(tmp_path / "run"), lr=3e-3)
    cfg.update(over)
    return T.TrainConfig(**cfg)


def test_bad_configs_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        tiny(tmp_path, preset="nope").validate()
    with pytest.raises(ValueError, match="crop"):
        tiny(tmp_path, crop=100).validate()
    with pytest.raises(ValueError, match="steps"):
        tiny(tmp_path, steps=0).validate()
    with pytest.raises(ValueError, match="unknown LineMOD object"):
        T.build(tiny(tmp_path, objects=["teapot"]))
    with pytest.raises(FileNotFoundError):
        T.build(tiny(tmp_path, data=str(tmp_path / "nowhere" / "models")))


def test_tiny_training_loss_falls_and_resumes(tmp_path):
    cfg = tiny(tmp_path)
    summary = T.train(cfg, progress=False)
    losses = np.asarray(summary["losses"])
    assert len(losses) == 120 and np.isfinite(losses).all()
    assert losses[-30:].mean() < 0.8 * losses[:30].mean(), (losses[:30].mean(), losses[-30:].mean())
    run = tmp_path / "run"
    assert (run / "last.pt").is_file() and (run / "loss_curve.png").read_bytes().startswith(b"\x89PNG")
    assert json.loads((run / "config.json").read_text())["objects"] == ["ape"]
    ev = json.loads((run / "eval.json").read_text())
    assert ev["samples"] == 8 and 0 <= ev["acc_refined"] <= 1
    # resume: continues at the saved step with the saved optimiser state
    state = torch.load(run / "last.pt", weights_only=False)
    assert state["step"] == 120
    more = T.train(tiny(tmp_path, steps=130, eval_samples=0), resume=str(run / "last.pt"), progress=False)
    assert more["steps"] == 130 and len(more["losses"]) == 130 and more["losses"][:120] == summary["losses"]
