"""Model shapes and end-to-end gradient flow through RePOSE."""

import torch

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp.models import RePOSE, TextureNet, UNet

from conftest import TEST_DEVICE, ellipsoid_mesh


def test_unet_shapes_and_errors():
    net = UNet(out_channels=5, width=8, decoder_width=16)
    y = net(torch.rand(2, 3, 32, 40))
    assert y.shape == (2, 32, 40, 5) and y.is_contiguous()
    import pytest

    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.rand(1, 3, 30, 40))


def test_texture_net():
    t = TextureNet(7, out_channels=4)
    assert t().shape == (7, 4)


def test_repose_gradients_reach_every_learned_part(rwd):
    blob = ellipsoid_mesh(rings=8, segments=12)
    dev = torch.device(TEST_DEVICE)
    model = RePOSE({"blob": blob}, channels=3, iterations=2, width=8).to(dev)
    size = (32, 40)
    K = G.pinhole_intrinsics(*size, 200.0).to(dev)
    pose = torch.eye(4)[None].clone()
    pose[0, 2, 3] = 0.5
    init = G.perturb_poses(pose, 3.0, 0.003, generator=torch.Generator().manual_seed(0)).to(dev)
    pose = pose.to(dev)
    out = model(torch.rand(1, 3, *size, device=dev), ["blob"], init, K[None])
    gt = rwd.render(blob, out.vertex_features[0].detach(), pose, K, size)
    gt = type(gt)(**{k: getattr(gt, k).to(dev) for k in gt.__dataclass_fields__})
    f_rend = rw.interpolate_features(gt, blob, out.vertex_features[0])
    loss = (out.poses - pose).square().sum() + (out.feature_map - f_rend).square().mean()
    loss.backward()
    assert model.textures["blob"].latent.grad.abs().sum() > 0
    assert model.unet.head.weight.grad.abs().sum() > 0
    assert model.damping.raw.grad is not None and torch.isfinite(model.damping.raw.grad)
