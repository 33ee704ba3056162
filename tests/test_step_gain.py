"""Step gains: fusing the LM's step with the initial pose axis by axis, fitting the gains, the model's use of them."""

import numpy as np
import pytest
import torch

from conftest import TEST_DEVICE, ellipsoid_mesh, linemod_path, train_tiny_checkpoint
from repose_warp import geometry as G
from repose_warp.models import RePOSE
from repose_warp.models.step_gain import apply_step_gain, fit_step_gain


def rotvec_to_matrix(w):
    """(N, 3) rotation vectors -> (N, 3, 3), numpy Rodrigues in float64 (the reference)."""
    w = np.atleast_2d(np.asarray(w, dtype=np.float64))
    out = np.empty((len(w), 3, 3))
    for i, v in enumerate(w):
        theta = np.linalg.norm(v)
        if theta < 1e-15:
            out[i] = np.eye(3)
            continue
        a = v / theta
        A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        out[i] = np.eye(3) + np.sin(theta) * A + (1 - np.cos(theta)) * A @ A
    return out


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    axis = q[:, 1:] / np.linalg.norm(q[:, 1:], axis=1, keepdims=True)
    T[:, :3, :3] = rotvec_to_matrix(axis * 2 * np.arccos(np.abs(q[:, :1])))
    T[:, :3, 3] = rng.uniform(-0.05, 0.05, (n, 3)) + [0, 0, 0.7]
    return torch.from_numpy(T)


def test_gains_interpolate_each_axis_against_numpy():
    """Gain k on an axis moves the initial pose by k times the step on it; 1 returns the LM's pose exactly, 0
    the initial one. Reference: a numpy Rodrigues formula, float64."""
    init = _poses(4, 0)
    rng = np.random.default_rng(1)
    omega = rng.normal(0, 0.05, (4, 3))
    dt = rng.normal(0, 0.01, (4, 3))
    lm = init.clone()
    lm[:, :3, :3] = torch.from_numpy(rotvec_to_matrix(omega)) @ init[:, :3, :3]
    lm[:, :3, 3] += torch.from_numpy(dt)
    gain = torch.tensor([[1.0] * 6, [0.0] * 6, [0.5, 0.2, 1.7, 0.0, 1.3, 0.45], [2.0, 1.0, 0.1, 1.0, 0.3, 1.0]],
                        dtype=torch.float64)
    out = apply_step_gain(init, lm, gain)
    assert torch.equal(out[0], lm[0])
    assert torch.allclose(out[1], init[1], atol=1e-12)
    for b in (2, 3):
        g = gain[b].numpy()
        R_ref = rotvec_to_matrix(omega[b] * g[:3])[0] @ init[b, :3, :3].numpy()
        assert np.allclose(out[b, :3, :3].numpy(), R_ref, atol=1e-10)
        assert np.allclose(out[b, :3, 3].numpy(), init[b, :3, 3].numpy() + g[3:] * dt[b], atol=1e-12)
        assert np.allclose(out[b, 3].numpy(), [0, 0, 0, 1])


def test_gains_are_differentiable_at_a_rejected_step():
    """An unchanged rotation (every LM step rejected) has finite gradients, and autograd matches float64 finite
    differences."""
    init = _poses(2, 3)
    lm = init.clone()
    lm[1, :3, :3] = torch.from_numpy(rotvec_to_matrix([0.02, -0.01, 0.03])[0]) @ init[1, :3, :3]
    lm[:, :3, 3] += 0.004
    gain = torch.tensor([[0.3, 0.3, 0.5, 1.2, 1.2, 0.2]] * 2, dtype=torch.float64)
    x = lm.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: apply_step_gain(init, p, gain), (x,))
    apply_step_gain(init, x, gain).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_fit_recovers_the_gains_that_undo_the_errors():
    """Calibration samples whose LM step is the initial error divided by k per axis: the fitted gains are k."""
    truth = _poses(64, 4)
    rng = np.random.default_rng(5)
    k = np.array([0.45, 1.2, 0.2, 1.0, 1.4, 0.3])
    e_rot, e_t = rng.normal(0, 0.03, (64, 3)), rng.normal(0, 0.01, (64, 3))
    init, lm = truth.clone(), truth.clone()
    init[:, :3, :3] = torch.from_numpy(rotvec_to_matrix(e_rot)) @ truth[:, :3, :3]
    init[:, :3, 3] += torch.from_numpy(e_t)
    lm[:, :3, :3] = torch.from_numpy(rotvec_to_matrix(-e_rot / k[:3])) @ init[:, :3, :3]
    lm[:, :3, 3] = init[:, :3, 3] - torch.from_numpy(e_t / k[3:])
    points = torch.from_numpy(rng.uniform(-0.05, 0.05, (300, 3)))
    gain = fit_step_gain(init, lm, truth, points, symmetric=False, diameter=0.15, sweeps=3)
    assert np.allclose(gain.numpy(), k, atol=1e-6), gain


def test_fit_rejects_mismatched_inputs():
    p = _poses(3, 0)
    with pytest.raises(ValueError, match="one shape"):
        fit_step_gain(p, p[:2], p, torch.zeros(10, 3), False, 0.1)


def test_model_applies_its_gains_and_old_checkpoints_load_with_ones():
    blob = ellipsoid_mesh(rings=8, segments=12)
    dev = torch.device(TEST_DEVICE)
    torch.manual_seed(0)
    model = RePOSE({"blob": blob, "other": blob}, channels=3, iterations=2, width=8).to(dev).eval()
    size = (32, 40)
    K = G.pinhole_intrinsics(*size, 200.0).to(dev)[None].expand(2, 3, 3)
    pose = torch.eye(4).repeat(2, 1, 1)
    pose[:, 2, 3] = 0.5
    init = G.perturb_poses(pose, 3.0, 0.003, generator=torch.Generator().manual_seed(0)).to(dev)
    images = torch.rand(2, 3, *size, device=dev)
    with torch.no_grad():
        plain = model(images, ["blob", "other"], init, K)
        assert torch.equal(plain.poses, plain.lm_poses)
        model.set_step_gain("other", [0.5, 0.5, 0.5, 1.0, 1.0, 0.0])
        fused = model(images, ["blob", "other"], init, K)
    assert torch.equal(fused.poses[0], fused.lm_poses[0])  # gains of 1: the LM's pose
    expected = apply_step_gain(init[1:].double(), fused.lm_poses[1:].double(),
                               torch.tensor([[0.5, 0.5, 0.5, 1.0, 1.0, 0.0]], dtype=torch.float64, device=dev))
    assert torch.allclose(fused.poses[1:].double(), expected, atol=1e-6)
    assert torch.allclose(fused.poses[1, 2, 3], init[1, 2, 3])  # depth gain 0: the initial depth
    assert model.step_gains()["other"] == [[0.5, 0.5, 0.5, 1.0, 1.0, 0.0]] * 2
    with torch.no_grad():  # gains of their own for one iteration: the two-iteration call is unchanged
        model.set_step_gain("other", [0.0] * 6, iterations=1)
        one = model(images, ["blob", "other"], init, K, iterations=1)
        two = model(images, ["blob", "other"], init, K)
    assert torch.equal(one.poses[1], init[1]) and torch.allclose(two.poses, fused.poses)
    state = {k: v for k, v in model.state_dict().items() if k != "step_gain"}  # written before the gains existed
    again = RePOSE({"blob": blob, "other": blob}, channels=3, iterations=2, width=8)
    again.load_state_dict(state)
    assert torch.equal(again.step_gain, torch.ones(2, 2, 6))
    with pytest.raises(ValueError, match="gain"):
        model.set_step_gain("blob", [1.0] * 5)
    with pytest.raises(ValueError, match="iterations"):
        model.set_step_gain("blob", [1.0] * 6, iterations=3)
    with pytest.raises(ValueError, match="unknown"):
        model.set_step_gain("nope", [1.0] * 6)


def test_training_fits_gains_and_calibrate_writes_a_new_checkpoint(tmp_path):
    """A tiny run ends with fitted gains in its checkpoint; ``repose-warp calibrate`` refits them into a new file
    and refuses to overwrite."""
    from repose_warp import pretrained
    from repose_warp.training.calibrate import main as calibrate_main

    linemod_path(1)
    ckpt = train_tiny_checkpoint(tmp_path / "run")
    model = pretrained.from_checkpoint(str(ckpt), TEST_DEVICE)
    gains = model.step_gains()["ape"]  # one row per iteration count (the tiny run unrolls 2)
    assert len(gains) == 2 and all(len(row) == 6 and all(0.0 <= g <= 2.0 for g in row) for row in gains)
    out = tmp_path / "calibrated.pt"
    before = ckpt.read_bytes()
    assert calibrate_main([str(ckpt), "--out", str(out), "--samples", "8", "--batch-size", "4",
                           "--device", TEST_DEVICE, "--set", "region=auto"]) == 0
    assert ckpt.read_bytes() == before
    again = pretrained.from_checkpoint(str(out), TEST_DEVICE)
    assert again.refine_options["region"] == "auto"
    assert len(again.step_gains()["ape"]) == 2
    with pytest.raises(SystemExit):
        calibrate_main([str(ckpt), "--out", str(out), "--device", TEST_DEVICE])
