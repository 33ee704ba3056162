"""Bad input to render/refine gives a ValueError that names the argument."""

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import TEST_DEVICE, ellipsoid_mesh

SIZE = (24, 32)
K = G.pinhole_intrinsics(*SIZE, 150.0)


@pytest.fixture(scope="module")
def case(rwd):
    mesh = ellipsoid_mesh(rings=8, segments=12)
    feats = torch.from_numpy(mesh.normalized_coordinates())
    pose = torch.eye(4)[None].clone()
    pose[0, 2, 3] = 0.5
    fmap = rwd.render(mesh, feats, pose, K, SIZE).features.clone()
    return mesh, feats, pose, fmap


def call(rwd, case, **over):
    mesh, feats, pose, fmap = case
    args = dict(feature_map=fmap, meshes=mesh, vertex_features=feats, poses_init=pose, K=K, iterations=1)
    args.update(over)
    return rwd.refine(**args)


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(feature_map=torch.zeros(24, 32, 3)), "feature_map"),
        (dict(feature_map=torch.zeros(1, 24, 32, 3, dtype=torch.float64)), "feature_map: expected dtype"),
        (dict(feature_map=torch.full((1, 24, 32, 3), float("nan"))), "feature_map: contains NaN"),
        (dict(feature_map=torch.zeros(1, 24, 32, 4)), "does not match feature_map's d"),
        (dict(vertex_features=torch.zeros(5, 3)), "vertex_features: 5 rows"),
        (dict(vertex_features=torch.zeros(1, 3).expand(98, 3).clone().double()), "vertex_features: expected dtype"),
        (dict(vertex_features="abc"), "vertex_features"),
        (dict(poses_init=torch.eye(4)), "poses_init"),
        (dict(poses_init=torch.eye(4)[None] * 2), "poses_init\\[0\\]: not a rigid"),
        (dict(poses_init=torch.eye(4).expand(2, 4, 4).clone()), "poses_init: 2 poses"),
        (dict(poses_init=torch.full((1, 4, 4), float("inf"))), "poses_init: contains NaN"),
        (dict(K=torch.eye(4)), "K: expected shape"),
        (dict(K=torch.zeros(3, 3)), "K: expected"),
        (dict(meshes=[]), "meshes: empty"),
        (dict(meshes="mesh.ply"), "meshes: expected a Mesh"),
        (dict(iterations=0), "iterations"),
        (dict(region="everything"), "region"),
        (dict(damping=-1.0), "damping"),
        (dict(damping=torch.ones(3)), "damping"),
        (dict(max_rotation=0.0), "max_rotation"),
        (dict(target_mask=torch.ones(1, 24, 32)), "target_mask: expected dtype"),
        (dict(target_mask=torch.ones(1, 20, 32, dtype=torch.bool)), "target_mask: expected shape"),
    ],
)
def test_refine_rejects_bad_input(rwd, case, over, match):
    with pytest.raises(ValueError, match=match):
        call(rwd, case, **over)


def test_render_rejects_bad_input(rwd, case):
    mesh, feats, pose, _ = case
    with pytest.raises(ValueError, match="image_size"):
        rwd.render(mesh, feats, pose, K, (0, 32))
    with pytest.raises(ValueError, match="image_size"):
        rwd.render(mesh, feats, pose, K, "big")
    with pytest.raises(ValueError, match="poses"):
        rwd.render(mesh, feats, pose[0], K, SIZE)
    with pytest.raises(ValueError, match=r"vertex_features\[1\]: feature width"):
        rwd.render([mesh, mesh], [feats, feats[:, :2].contiguous()], pose.expand(2, 4, 4).clone(), K, SIZE)
    with pytest.raises(ValueError, match="meshes: 3 meshes for a batch of 1"):
        rwd.render([mesh] * 3, feats, pose, K, SIZE)
    with pytest.raises(ValueError, match="near"):
        rwd.render(mesh, feats, pose, K, SIZE, near=0.0)


@pytest.mark.skipif(not torch.cuda.is_available() or TEST_DEVICE != "cpu", reason="needs CUDA, inputs on the CPU")
def test_mixed_devices_rejected(rwd, case):
    with pytest.raises(ValueError, match="is on"):
        call(rwd, case, K=K.cuda())


def test_noncontiguous_and_broadcast_inputs_work(rwd, case):
    mesh, feats, pose, fmap = case
    fm = fmap.permute(0, 2, 1, 3).contiguous().permute(0, 2, 1, 3)  # same values, non-contiguous
    res = call(rwd, case, feature_map=fm, K=K[None])
    assert torch.isfinite(res.poses).all()


def test_cuda_without_an_index_means_the_current_cuda_device(monkeypatch):
    """"cuda" and "cuda:0" name one device when device 0 is current (torch.device compares them unequal)."""
    from repose_warp import _checks

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    assert _checks.resolve_device("cuda") == torch.device("cuda:0")
    assert _checks.resolve_device("cuda:1") == torch.device("cuda:1")
    assert _checks.resolve_device(torch.device("cpu")) == torch.device("cpu")
