"""CUDA-only behaviour: graph capture replays the same computation. Skipped without a CUDA device.

CPU/CUDA agreement is checked by ``scripts/cpu_cuda_agreement.py`` (CPU results saved on one machine,
compared on the GPU machine) and the whole suite runs on CUDA with ``REPOSE_WARP_TEST_DEVICE=cuda``.
"""

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import random_poses

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")

SIZE = (96, 128)
K = G.pinhole_intrinsics(*SIZE, 560.0)


def test_graph_replay_equals_direct_launches(duck):
    gen = torch.Generator().manual_seed(2)
    poses_gt = random_poses(5, gen).float().cuda()
    feats = torch.from_numpy(duck.normalized_coordinates()).cuda()
    target = rw.render(duck, feats, poses_gt, K.cuda(), SIZE)
    init = G.perturb_poses(poses_gt, 6.0, 0.01, generator=gen).cuda()
    kw = dict(iterations=5, target_mask=target.mask.cuda())
    direct = rw.refine(target.features.cuda(), duck, feats, init, K.cuda(), use_graph=False, **kw)
    graphed = rw.refine(target.features.cuda(), duck, feats, init, K.cuda(), use_graph=True, **kw)
    init2 = G.perturb_poses(poses_gt, 3.0, 0.005, generator=gen).cuda()
    again = rw.refine(target.features.cuda(), duck, feats, init2, K.cuda(), use_graph=True, **kw)  # new inputs
    direct2 = rw.refine(target.features.cuda(), duck, feats, init2, K.cuda(), use_graph=False, **kw)
    assert (direct.history - graphed.history).abs().max() < 1e-5
    assert (again.history - direct2.history).abs().max() < 1e-5
    assert (again.history - graphed.history).abs().max() > 1e-4  # the replay did read the new initial poses
    gt, init = poses_gt.cpu(), init.cpu()
    rot = G.rotation_error_deg(graphed.poses.cpu()[:, :3, :3], gt[:, :3, :3])
    assert rot.median() < G.rotation_error_deg(init[:, :3, :3], gt[:, :3, :3]).median()


def test_a_refiner_built_for_cuda_takes_tensors_on_cuda_0(duck):
    """Device "cuda" (no index) is the current device: tensors made with .cuda() (on "cuda:0") are accepted, as
    `repose-warp bench --device cuda` needs; a mismatch that is real (the CPU) is still refused."""
    gen = torch.Generator().manual_seed(3)
    poses_gt = random_poses(2, gen).float().cuda()
    feats = torch.from_numpy(duck.normalized_coordinates()).cuda()
    target = rw.render(duck, feats, poses_gt, K.cuda(), SIZE)
    refiner = rw.Refiner([duck, duck], SIZE, 3, rw.LMOptions(iterations=2), device="cuda")
    assert refiner.batch.device == torch.device("cuda", torch.cuda.current_device())
    res = refiner(target.features, [feats, feats], poses_gt, K.cuda().expand(2, 3, 3), target_mask=target.mask)
    assert res.poses.device == target.features.device
    with pytest.raises(ValueError, match="feature_map"):
        refiner(target.features.cpu(), [feats, feats], poses_gt, K.cuda().expand(2, 3, 3))


def test_unet_graph_replays_the_eager_unet():
    """RePOSE.unet_graph: an eval-mode call replays a captured U-Net whose outputs equal the eager ones (bf16
    autocast both ways), follow new inputs, and are fresh tensors (a later call does not overwrite them); both
    run the inference copy, whose outputs equal the U-Net's."""
    from repose_warp.models import RePOSE

    from conftest import ellipsoid_mesh

    model = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=16, amp=True).cuda().eval()
    model.unet.to(memory_format=torch.channels_last)
    gen = torch.Generator().manual_seed(0)
    a, b = (torch.rand(2, 3, 64, 80, generator=gen).cuda() for _ in range(2))
    with torch.no_grad():
        eager_a, eager_b = model.features(a), model.features(b)
        with torch.autocast("cuda", dtype=torch.bfloat16):  # the U-Net itself, not its inference copy
            unfused = model.unet(a.contiguous(memory_format=torch.channels_last))
        model.unet_graph = True
        graph_a = model.features(a)
        graph_b = model.features(b)
    assert len(model._unet_graphs) == 1
    for u, e in zip(unfused, eager_a):  # the inference copy (folded batch norms, merged heads) computes the U-Net
        assert (u.float() - e).abs().max() < 2e-2 * (1 + u.abs().max())
    for eager, graphed in ((eager_a, graph_a), (eager_b, graph_b)):
        for e, g in zip(eager, graphed):
            assert e.shape == g.shape and e.dtype == g.dtype == torch.float32
            assert (e - g).abs().max() < 2e-2 * (1 + e.abs().max())
    assert (graph_a[0] - graph_b[0]).abs().max() > 1e-3  # the replay read the new input; a's output kept
    model.train()
    assert model.features(a)[0].requires_grad  # training calls stay eager (autograd)


def test_unet_upsampling_keeps_the_autocast_dtype():
    """Under CUDA autocast F.interpolate runs in float32; the U-Net's upsample keeps the bf16 activations' dtype
    and gives the float32 interpolation to bf16 rounding."""
    from repose_warp.models.unet import upsample

    y = torch.rand(1, 8, 12, 16, generator=torch.Generator().manual_seed(2)).cuda().bfloat16()
    with torch.autocast("cuda", dtype=torch.bfloat16):
        plain = torch.nn.functional.interpolate(y, size=(24, 32), mode="bilinear", align_corners=False)
        kept = upsample(y, (24, 32))
    assert plain.dtype == torch.float32 and kept.dtype == torch.bfloat16
    assert (kept.float() - plain).abs().max() <= 2 ** -7 * plain.abs().max()


def test_refine_frames_with_the_unet_graph_reads_windows_of_its_outputs():
    """refine_frames with the U-Net graph crops the graph's outputs without copying whole frames: its crops equal
    those of the eager U-Net, and a later call (the graph replayed on other frames) leaves them as they were."""
    from repose_warp.models import RePOSE

    from conftest import ellipsoid_mesh

    model = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=16, amp=True, iterations=2).cuda().eval()
    model.unet.to(memory_format=torch.channels_last)
    gen = torch.Generator().manual_seed(1)
    frames, other = (torch.rand(2, 3, 64, 80, generator=gen).cuda() for _ in range(2))
    K = G.pinhole_intrinsics(64, 80, 90.0).expand(2, 3, 3).cuda()
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, 2, 3] = 0.5
    poses[:, 0, 3] = torch.tensor([-0.05, 0.0, 0.05])
    poses = poses.cuda()
    with torch.no_grad():
        eager = model.refine_frames(frames, [0, 1, 1], ["blob"] * 3, poses, K, crop=32)
        model.unet_graph = True
        graphed = model.refine_frames(frames, [0, 1, 1], ["blob"] * 3, poses, K, crop=32)
        kept = graphed.feature_map.clone()
        model.refine_frames(other, [0, 1, 1], ["blob"] * 3, poses, K, crop=32)
    assert len(model._unet_graphs) == 1
    for e, g in ((eager.feature_map, graphed.feature_map), (eager.mask_logits, graphed.mask_logits)):
        assert e.shape == g.shape and (e - g).abs().max() < 2e-2 * (1 + e.abs().max())
    assert torch.equal(graphed.feature_map, kept)


@pytest.fixture
def no_tf32():
    """True float32 convolutions and matrix products for the test (torch lets cuDNN use TF32 by default, whose
    10-bit mantissa differs between algorithms by more than a float32 tolerance); the settings are restored."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


@pytest.mark.parametrize("amp", [False, True])
def test_unet_train_graph_gives_the_eager_outputs_and_gradients(amp, no_tf32):
    """RePOSE.unet_train_graph: a training-mode call runs the U-Net's forward and backward as CUDA graphs whose
    outputs and parameter gradients equal the eager model's (a copy with the same weights), also after an
    optimiser step changed the weights in place and for a new batch; the state dict is unchanged.

    After the step the eager model's weights are copied into the graphed one, in place: two eager copies of the
    model, each stepped on its own gradients, differ after one step by up to 2% of a gradient (an H200,
    2026-12-21: cuDNN's float32 rounding, amplified by the step), which is no test of the graphs."""
    import copy

    from repose_warp.models import RePOSE

    from conftest import ellipsoid_mesh

    eager = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=16, amp=amp).cuda().train()
    if amp:
        eager.unet.to(memory_format=torch.channels_last)
    graphed = copy.deepcopy(eager)
    graphed.unet_train_graph = True
    keys = list(graphed.state_dict())
    tol = 3e-2 if amp else 2e-3
    opts = [torch.optim.SGD(m.parameters(), lr=0.1) for m in (eager, graphed)]
    names = [n for n, _ in eager.unet.named_parameters()]  # the order of unet.parameters(), for the messages
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):
        images = torch.rand(2, 3, 64, 80, generator=gen).cuda()
        outs = []
        for model, opt in zip((eager, graphed), opts):
            opt.zero_grad(set_to_none=True)
            fmap, logits = model.features(images)
            ((fmap - 0.3) ** 2).mean().add(torch.sigmoid(logits).mean()).backward()
            outs.append((fmap.detach(), logits.detach(),
                         [p.grad.clone() for p in model.unet.parameters()]))
            opt.step()
        with torch.no_grad():  # the same weights for the next batch, written into the graphed model's tensors
            for a, b in zip(eager.state_dict().values(), graphed.state_dict().values()):
                b.copy_(a)
        (fe, le, ge), (fg, lg, gg) = outs
        assert (fe - fg).abs().max() < tol * (1 + fe.abs().max()), f"features differ by {(fe - fg).abs().max()}"
        assert (le - lg).abs().max() < tol * (1 + le.abs().max()), f"mask logits differ by {(le - lg).abs().max()}"
        for name, a, b in zip(names, ge, gg):
            assert (a - b).abs().max() <= tol * (a.abs().max() + 1e-6), (
                f"{name}: gradients differ by {(a - b).abs().max():.3g} (largest {a.abs().max():.3g})")
    assert len(graphed._unet_train_graphs) == 1 and list(graphed.state_dict()) == keys
    graphed.eval()
    with torch.no_grad():  # eval mode is the eager U-Net again
        assert graphed.features(images)[0].shape == fmap.shape


@pytest.mark.parametrize("use_mask", [False, True])
def test_graph_tape_gives_the_eager_gradients(duck, use_mask):
    """Refiner(graph_tape=True): the first differentiable call runs eagerly, the second captures the taped loop
    (and, at its backward, the tape's backward) as CUDA graphs, later calls replay them. Poses and gradients
    (feature map, textures, initial poses) equal those of a refiner without graphs, call after call, for new
    inputs each time."""
    gen = torch.Generator().manual_seed(4)
    poses_gt = random_poses(3, gen).float().cuda()
    feats0 = torch.from_numpy(duck.normalized_coordinates()).cuda()
    target = rw.render(duck, feats0, poses_gt, K.cuda(), SIZE)
    options = rw.LMOptions(iterations=4)
    eager = rw.Refiner([duck] * 3, SIZE, 3, options, device="cuda", differentiable=True)
    graphed = rw.Refiner([duck] * 3, SIZE, 3, options, device="cuda", differentiable=True, graph_tape=True)
    weights = torch.randn(3, 4, 4, generator=gen).cuda()
    for call in range(4):
        init = G.perturb_poses(poses_gt, 3.0, 0.005, generator=gen).cuda()
        noise = 0.02 * torch.randn(target.features.shape, generator=gen).cuda()
        outs = []
        for refiner in (eager, graphed):
            fmap, feats, poses = (t.detach().clone().requires_grad_(True)
                                  for t in (target.features.cuda() + noise, feats0, init))
            r = refiner(fmap, feats, poses, K.cuda(), target_mask=target.mask.cuda() if use_mask else None)
            (r.poses * weights).sum().backward()
            outs.append([r.history.detach()] + [t.grad for t in (fmap, feats, poses)])
        for want, got in zip(*outs):
            assert torch.allclose(got, want, rtol=1e-3, atol=1e-5 * float(want.abs().max()) + 1e-8), call
        assert float(outs[0][1].abs().max()) > 0
    assert (1 if use_mask else 0) in {int(k) for k in graphed._tape_graphs}
    assert graphed._tape_graphs[bool(use_mask)][2] is not None  # the backward was captured and replayed


def test_device_validation_in_the_captured_graph(duck):
    """validate="device" replays the graph with the checks inside it: on valid inputs the poses of a
    validate=True call; a NaN in one object's feature map, written into the same buffers on the next replay, flags
    that object alone, which keeps its initial pose. validate=True without autograd is decided by the same device
    checks (read after the loop), so both calls replay one graph; an unchecked call captures one without them."""
    gen = torch.Generator().manual_seed(3)
    poses_gt = random_poses(3, gen).float().cuda()
    feats = torch.from_numpy(duck.normalized_coordinates()).cuda()
    target = rw.render(duck, feats, poses_gt, K.cuda(), SIZE)
    init = G.perturb_poses(poses_gt, 4.0, 0.008, generator=gen).cuda()
    refiner = rw.Refiner([duck] * 3, SIZE, 3, rw.LMOptions(iterations=4), device="cuda")
    checked = refiner(target.features, feats, init, K.cuda(), target_mask=target.mask)
    fine = refiner(target.features, feats, init, K.cuda(), target_mask=target.mask, validate="device")
    assert (fine.poses - checked.poses).abs().max() < 1e-6 and fine.input_errors.tolist() == [0, 0, 0]
    bad = target.features.clone()
    bad[1, 10, 10, 2] = float("nan")
    out = refiner(bad, feats, init, K.cuda(), target_mask=target.mask, validate="device")
    assert out.input_errors.tolist() == [0, 8, 0]
    assert torch.equal(out.poses[1], init[1]) and (out.poses[[0, 2]] - checked.poses[[0, 2]]).abs().max() < 1e-6
    with pytest.raises(ValueError, match="NaN or infinite"):  # validate=True: the same flag, the host's message
        refiner(bad, feats, init, K.cuda(), target_mask=target.mask)
    assert list(refiner._graphs) == [(True, True)]  # one graph, captured once, for both kinds of checked call
    unchecked = refiner(target.features, feats, init, K.cuda(), target_mask=target.mask, validate=False)
    assert (unchecked.poses - checked.poses).abs().max() < 1e-6
    assert set(refiner._graphs) == {(True, True), (True, False)}


def test_add_errors_from_names_does_not_synchronise():
    """The training loss's ADD(-S), with the batch's ADD-S objects as host names: no host synchronisation (torch's
    sync debug mode raises on one)."""
    from conftest import LINEMOD, linemod_path
    from repose_warp import training as T
    from repose_warp.data.linemod import linemod_meshes

    linemod_path(1), linemod_path(10)
    meshes, _ = linemod_meshes(LINEMOD, ["ape", "eggbox"])
    names = ["eggbox", "ape", "ape", "eggbox"]
    gt = torch.eye(4, device="cuda").repeat(4, 1, 1)
    gt[:, 2, 3] = 0.8
    pred = gt.clone()
    pred[:, 0, 3] += 0.01
    T.add_errors(meshes, names, pred, gt, frozenset({"eggbox"}))  # warm-up: device copies of the meshes
    torch.cuda.set_sync_debug_mode("error")
    try:
        err = T.add_errors(meshes, names, pred, gt, frozenset({"eggbox"}))
    finally:
        torch.cuda.set_sync_debug_mode("default")
    reference = T.add_errors(meshes, names, pred.cpu(), gt.cpu(), frozenset({"eggbox"}))
    assert torch.allclose(err.cpu(), reference, atol=1e-6) and torch.allclose(err[1:3].cpu(), torch.full((2,), 0.01))


def test_optimizer_graph_takes_the_eager_steps():
    """OptimizerStep(graph=True) replays the clipped, guarded fused Adam step as a CUDA graph: over ten steps the
    weights and Adam's step counts equal the eager stepper's after every step, through a parameter that starts
    receiving gradients at step 3, a halved learning rate at step 6 and a NaN gradient at step 8 (skipped by both);
    each change makes one eager step and one new capture (3 in all), and the gradients stay allocated."""
    from repose_warp import training as T

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(8, 4)
            self.scale = torch.nn.Parameter(torch.ones(4))

        def forward(self, x, use_scale):
            y = torch.tanh(self.lin(x))
            return y * self.scale if use_scale else y

    def make(graph):
        torch.manual_seed(0)
        net = Net().cuda()
        opt = T.make_optimizer(net, 0.05, "cuda")
        return net, opt, T.OptimizerStep(net, opt, graph=graph)

    runs = [make(False), make(True)]
    gen = torch.Generator().manual_seed(1)
    for step in range(10):
        x = torch.randn(16, 8, generator=gen).cuda()
        for net, opt, stepper in runs:
            if step == 6:
                for group in opt.param_groups:
                    group["lr"] *= 0.5
            stepper.zero_grad()
            loss = (net(x, use_scale=step >= 3) - 0.5).pow(2).mean() * 100.0
            (loss * float("nan") if step == 8 else loss).backward()
            stepper.step()
        (eager, e_opt, _), (graphed, g_opt, g_step) = runs
        for (name, a), b in zip(eager.named_parameters(), graphed.parameters()):
            assert torch.allclose(a, b, rtol=1e-6, atol=1e-7), f"step {step}: {name} differs by {(a - b).abs().max()}"
        assert [float(e_opt.state[p]["step"]) for p in eager.parameters() if p in e_opt.state] == \
               [float(g_opt.state[p]["step"]) for p in graphed.parameters() if p in g_opt.state], f"step {step}"
    assert g_step.captures == 3
    assert float(g_opt.state[graphed.lin.weight]["step"]) == 9.0 and float(g_opt.state[graphed.scale]["step"]) == 6.0
    assert all(p.grad is not None and not p.grad.any() for p in graphed.parameters())
