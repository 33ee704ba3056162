"""CPU and CUDA agree; graph capture replays the same computation. Skipped without a CUDA device."""

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import random_poses

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")

SIZE = (96, 128)
K = G.intrinsics_from_fov(*SIZE, 560.0)


def test_render_cpu_and_cuda_agree(duck, ape):
    gen = torch.Generator().manual_seed(0)
    poses = random_poses(4, gen).float()
    meshes = [duck, ape, duck, ape]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    cpu = rw.render(meshes, feats, poses, K, SIZE)
    gpu = rw.render(meshes, [f.cuda() for f in feats], poses.cuda(), K.cuda(), SIZE)
    assert (cpu.face_id == gpu.face_id.cpu()).float().mean() > 0.999
    same = cpu.face_id == gpu.face_id.cpu()
    assert (cpu.features - gpu.features.cpu())[same].abs().max() < 1e-4
    assert (cpu.depth - gpu.depth.cpu())[same].abs().max() < 1e-4


def test_lm_step_cpu_and_cuda_agree(duck):
    gen = torch.Generator().manual_seed(1)
    poses_gt = random_poses(5, gen).float()
    feats = torch.from_numpy(duck.normalized_coordinates())
    target = rw.render(duck, feats, poses_gt, K, SIZE)
    init = G.perturb_poses(poses_gt, 5.0, 0.01, generator=gen)
    cpu = rw.refine(target.features, duck, feats, init, K, iterations=1, target_mask=target.mask)
    gpu = rw.refine(target.features.cuda(), duck, feats.cuda(), init.cuda(), K.cuda(), iterations=1,
                    target_mask=target.mask.cuda())
    assert (cpu.poses - gpu.poses.cpu()).abs().max() < 1e-4
    lin_c = rw.linearize(target.features, duck, feats, init, K, target_mask=target.mask)
    lin_g = rw.linearize(target.features.cuda(), duck, feats.cuda(), init.cuda(), K.cuda(),
                         target_mask=target.mask.cuda())
    rel = (lin_c.H - lin_g.H.cpu()).abs().amax((1, 2)) / lin_c.H.abs().amax((1, 2))
    assert rel.max() < 1e-4


def test_graph_replay_equals_direct_launches(duck):
    gen = torch.Generator().manual_seed(2)
    poses_gt = random_poses(5, gen).float().cuda()
    feats = torch.from_numpy(duck.normalized_coordinates()).cuda()
    target = rw.render(duck, feats, poses_gt, K.cuda(), SIZE)
    init = G.perturb_poses(poses_gt, 6.0, 0.01, generator=gen)
    direct = rw.refine(target.features, duck, feats, init, K.cuda(), iterations=5, target_mask=target.mask,
                       use_graph=False)
    graphed = rw.refine(target.features, duck, feats, init, K.cuda(), iterations=5, target_mask=target.mask,
                        use_graph=True)
    again = rw.refine(target.features, duck, feats, G.perturb_poses(init, 0.0, 0.0), K.cuda(), iterations=5,
                      target_mask=target.mask, use_graph=True)  # replay with new input values
    assert (direct.history - graphed.history).abs().max() < 1e-5
    assert (again.history - graphed.history).abs().max() < 1e-5
    rot = G.rotation_error_deg(graphed.poses[:, :3, :3], poses_gt[:, :3, :3])
    assert rot.median() < G.rotation_error_deg(init[:, :3, :3], poses_gt[:, :3, :3]).median()
