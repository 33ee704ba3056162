"""The robust loop: LM step acceptance, adaptive damping, honest failure, coarse-to-fine levels."""

import numpy as np
import pytest
import torch
import warp as wp

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp.kernels import normal_eqs as NE
from repose_warp.kernels import solve
from repose_warp.refiner import pool_level, scale_intrinsics

from conftest import TEST_DEVICE, ellipsoid_mesh, random_poses

SIZE = (96, 128)
K = G.pinhole_intrinsics(*SIZE, 560.0)


def case(rwd, mesh, n, seed, rot_deg=3.0, trans=0.01):
    gen = torch.Generator().manual_seed(seed)
    gt = random_poses(n, gen, dist=(0.45, 0.7)).float()
    feats = torch.from_numpy(mesh.normalized_coordinates())
    target = rwd.render(mesh, feats, gt, K, SIZE)
    init = G.perturb_poses(gt, rot_deg, trans, generator=gen, exact=True)
    return feats, target, gt, init


def _vectors(costs):
    """(normal equations with ``count`` selected pixels, float64 image costs (sum, pixels) of mean ``cost``)."""
    out = np.zeros((len(costs), NE.NORMAL_EQ_SIZE), np.float32)
    image = np.zeros((len(costs), NE.IMAGE_COST_SIZE), np.float64)
    for b, (cost, count) in enumerate(costs):
        image[b] = cost * 100, 100
        out[b, int(NE.COUNT_INDEX)] = count
    return out, image


def test_accept_kernel_keeps_or_takes_and_passes_gradients_to_the_branch_taken():
    dev = TEST_DEVICE  # the kernel on the device under test (CPU by default, CUDA with REPOSE_WARP_TEST_DEVICE)
    # objects: lower cost (taken), higher cost (rejected), candidate off screen (rejected), singular (kept)
    current_neq, current_cost = _vectors([(1.0, 500), (1.0, 500), (1.0, 500), (1.0, 500)])
    candidate_neq, candidate_cost = _vectors([(0.5, 500), (2.0, 500), (0.1, 3), (0.5, 500)])
    current = wp.array(current_neq, dtype=NE.neq_vector, device=dev, requires_grad=True)
    candidate = wp.array(candidate_neq, dtype=NE.neq_vector, device=dev, requires_grad=True)
    current_cost = wp.array(current_cost, dtype=wp.float64, device=dev)
    candidate_cost = wp.array(candidate_cost, dtype=wp.float64, device=dev)
    cost_out = wp.zeros((4, NE.IMAGE_COST_SIZE), dtype=wp.float64, device=dev)
    eye = np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))
    moved = eye.copy()
    moved[:, 0, 3] = 0.01
    poses_in = wp.array(eye, dtype=wp.mat44, device=dev, requires_grad=True)
    candidates = wp.array(moved, dtype=wp.mat44, device=dev, requires_grad=True)
    damping = wp.array(np.full(4, 0.1, np.float32), dtype=float, device=dev, requires_grad=True)
    status = wp.array(np.array([0, 3, 0, 2], np.int32), dtype=wp.int32, device=dev)
    poses_out = wp.zeros(4, dtype=wp.mat44, device=dev, requires_grad=True)
    current_out = wp.zeros(4, dtype=NE.neq_vector, device=dev, requires_grad=True)
    damping_out = wp.zeros(4, dtype=float, device=dev, requires_grad=True)
    accepted = wp.zeros(4, dtype=wp.int32, device=dev)
    tape = wp.Tape()
    with tape:
        wp.launch(solve.accept_step, dim=4, device=dev,
                  inputs=[current, candidate, current_cost, candidate_cost, poses_in, candidates, damping, status, 1,
                          16.0, 10.0, 1e-6, 1e6],
                  outputs=[poses_out, current_out, cost_out, damping_out, accepted])
    assert accepted.numpy().tolist() == [1, 0, 0, 0]
    out = poses_out.numpy()
    assert out[0, 0, 3] == pytest.approx(0.01) and (out[1:, 0, 3] == 0).all()
    assert np.allclose(damping_out.numpy(), [0.01, 1.0, 1.0, 0.1])  # taken /10, rejected x10, singular kept
    assert np.allclose(current_out.numpy()[0], candidate.numpy()[0]) and np.allclose(current_out.numpy()[1],
                                                                                        current.numpy()[1])
    assert np.array_equal(cost_out.numpy()[0], candidate_cost.numpy()[0])  # the image cost goes with its pose
    assert np.array_equal(cost_out.numpy()[1:], current_cost.numpy()[1:])
    poses_out.grad = wp.array(np.ones((4, 4, 4), np.float32), dtype=wp.mat44, device=dev)
    damping_out.grad = wp.array(np.ones(4, np.float32), dtype=float, device=dev)
    tape.backward()
    g_cand, g_in = candidates.grad.numpy(), poses_in.grad.numpy()
    assert (g_cand[0] == 1).all() and (g_in[0] == 0).all()  # accepted: through the candidate
    assert (g_cand[1:] == 0).all() and (g_in[1:] == 1).all()  # rejected / kept: through the current pose
    assert np.allclose(damping.grad.numpy(), [0.1, 10.0, 10.0, 1.0])  # d(lambda')/d(lambda)


@pytest.mark.parametrize("pass_pixels", [None, 512])
def test_steps_in_the_reductions_equal_the_step_kernels(rwd, duck, ape, monkeypatch, pass_pixels):
    """A refiner without the tape runs each solve and accept as the tail of the reduction before it (its last
    block per object: kernels/reduce_step.py). Its records equal those of the same loop with the step kernels of
    kernels/solve.py, over two calls (the block counts start from zero again), for objects that take and reject
    steps and one off screen (only its first block runs: the step still happens, EMPTY); ``pass_pixels`` 512:
    each object's threads are one block, which goes over the rectangle in passes."""
    from repose_warp.kernels import rasterize

    if pass_pixels is not None:
        monkeypatch.setattr(rasterize, "PASS_PIXELS", pass_pixels)
    dev = torch.device(TEST_DEVICE)
    meshes = [duck, ape, duck]
    gen = torch.Generator().manual_seed(11)
    gt = random_poses(3, gen, dist=(0.45, 0.7)).float()
    gt[2, 0, 3] = 2.0  # far to the side: off screen
    feats = [torch.from_numpy(m.normalized_coordinates()).float().to(dev) for m in meshes]
    target = rwd.render(meshes, feats, gt, K, SIZE)
    # a noisy target, so that steps near the optimum get rejected
    noise = 0.1 * torch.randn(target.features.shape, generator=torch.Generator().manual_seed(0))
    fmap, mask, Kd = (target.features + noise).to(dev), target.mask.to(dev), K.to(dev)
    options = rw.LMOptions(iterations=5)
    fused = rw.Refiner(meshes, SIZE, 3, options, device=dev)
    kernels = rw.Refiner(meshes, SIZE, 3, options, device=dev)
    assert fused._steps_in_reduction
    kernels._steps_in_reduction = False
    exact = dev.type == "cpu"  # CUDA float atomics add in any order
    for seed in (1, 2):
        init = G.perturb_poses(gt, 4.0, 0.01, generator=torch.Generator().manual_seed(seed), exact=True).to(dev)
        one, two = (r(fmap, feats, init, Kd, target_mask=mask) for r in (fused, kernels))
        assert torch.equal(one.status, two.status) and torch.equal(one.accepted, two.accepted), seed
        for name in ("history", "steps", "damping", "costs", "residuals", "pixels"):
            a, b = getattr(one, name), getattr(two, name)
            tol = dict(rtol=0.0, atol=0.0) if exact else dict(rtol=1e-4, atol=1e-6)
            assert torch.equal(a, b) or (a.is_floating_point() and torch.allclose(a, b, equal_nan=True, **tol)), \
                (seed, name)
        assert torch.count_nonzero(fused.arrivals) == 0
        status = one.status.cpu()
        assert (status[:, 2] == solve.STEP_EMPTY).all() and (status[:, :2] != solve.STEP_EMPTY).all(), status
        assert 0 < int(one.accepted[:, :2].sum()) < 10, one.accepted  # steps taken and steps rejected
        err = G.rotation_error_deg(one.poses[:2, :3, :3].cpu(), gt[:2, :3, :3])
        assert (err < G.rotation_error_deg(init[:2, :3, :3].cpu(), gt[:2, :3, :3])).all(), err


def test_plain_loop_takes_every_step(rwd, duck):
    feats, target, gt, init = case(rwd, duck, 4, seed=1)
    res = rwd.refine(target.features, duck, feats, init, K, iterations=4, step_control=False, robust="none",
                     damping=1e-3, target_mask=target.mask)
    taken = (res.status == rw.STEP_OK) | (res.status == rw.STEP_CLIPPED)
    assert torch.equal(res.accepted, taken) and (res.damping == 1e-3).all()
    h = res.history.double()
    R_next = G.so3_exp(res.steps[..., :3].double()) @ h[:-1, :, :3, :3]
    assert torch.allclose(R_next, h[1:, :, :3, :3], atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cost_never_increases_from_one_accepted_pose_to_the_next(rwd, duck, ape, seed):
    """Default options, no target mask, harder initial errors: on every pyramid level the objective is
    monotone, a rejected step leaves the pose as it was and raises the damping."""
    for mesh in (duck, ape, ellipsoid_mesh()):
        feats, target, gt, init = case(rwd, mesh, 6, seed, rot_deg=6.0, trans=0.02)
        res = rwd.refine(target.features, mesh, feats, init, K, iterations=9, pyramid=(4, 2, 1))
        assert res.level.tolist() == [4] * 2 + [2] * 2 + [1] * 5  # the finest level gets half
        for k in range(9):
            if k + 1 < 9 and res.level[k + 1] != res.level[k]:
                continue  # the next cost is on another level
            same_level = res.costs[k + 1] <= res.costs[k] * (1 + 1e-6)
            assert same_level.all(), (mesh.name, k, res.costs[k], res.costs[k + 1])
            kept = ~res.accepted[k]
            assert torch.equal(res.history[k + 1][kept], res.history[k][kept])
            taken = (res.status[k] == rw.STEP_OK) | (res.status[k] == rw.STEP_CLIPPED)
            if k + 1 < 9 and res.level[k + 1] == res.level[k]:
                grew = kept & taken
                assert (res.damping[k + 1][grew] > res.damping[k][grew]).all()
        rot = rw.geometry.rotation_error_deg(res.poses[:, :3, :3], gt[:, :3, :3])
        assert rot.median() < rw.geometry.rotation_error_deg(init[:, :3, :3], gt[:, :3, :3]).median()


def test_featureless_texture_is_singular_and_keeps_the_pose(rwd, duck):
    feats, target, gt, init = case(rwd, duck, 5, seed=3)
    flat = torch.full_like(feats, 0.5)
    fmap = rwd.render(duck, flat, gt, K, SIZE).features
    for options in (dict(), dict(pyramid=(4, 2, 1))):
        res = rwd.refine(fmap, duck, flat, init, K, iterations=4, **options)
        assert (res.status == rw.STEP_SINGULAR).all(), res.status
        assert torch.equal(res.poses, init) and res.failed.all() and not res.converged.any()


def test_converged_tells_a_good_refinement_from_a_lost_object(rwd, duck):
    feats, target, gt, init = case(rwd, duck, 4, seed=4, rot_deg=2.0, trans=0.004)
    lost = init.clone()
    lost[3, :3, 3] += torch.tensor([0.0, 0.0, 2.0])  # far behind the observed object: a few pixels, wrong place
    lost[2, 0, 3] = 5.0  # off screen
    res = rwd.refine(target.features, duck, feats, lost, K, iterations=12)
    assert res.converged[:2].all() and not res.converged[2] and res.failed[2]
    rot = G.rotation_error_deg(res.poses[:2, :3, :3], gt[:2, :3, :3])
    assert (rot < 0.5).all()


@pytest.mark.parametrize("iterations,pyramid,at_truth", [(1, (1,), False), (3, (1,), False), (6, (4, 2, 1), False),
                                                       (10, (8, 4, 2, 1), False), (6, (1,), True)])
def test_convergence_kernel_follows_its_rule(rwd, duck, iterations, pyramid, at_truth):
    """RefineResult.converged (the in-loop kernel) against the rule recomputed in torch from the result's own
    records: the last step taken and small, or accepted with a small cost change, or the last two rejected
    (``at_truth``: noisy features from the true pose with tiny thresholds, where steps get rejected)."""
    feats, target, gt, init = case(rwd, duck, 8, seed=6, rot_deg=6.0, trans=0.02)
    fmap = target.features
    opt = rw.LMOptions(iterations=iterations, pyramid=pyramid, converge_cost=1e-3)
    if at_truth:
        fmap = fmap + 0.05 * torch.randn(fmap.shape, generator=torch.Generator().manual_seed(0))
        opt = opt.replace(converge_cost=1e-6, converge_rotation=1e-6, converge_translation=1e-6)
        init = gt
    res = rwd.refine(fmap, duck, feats, init, K, options=opt)
    T = iterations
    step, depth = res.steps[T - 1], res.history[T - 1][:, 2, 3].abs()
    small_step = (step[:, :3].norm(dim=1) < opt.converge_rotation) & (step[:, 3:].norm(dim=1)
                                                                      < opt.converge_translation * depth)
    before, after = res.costs[T - 1], res.costs[T]
    small_change = res.accepted[T - 1] & ((before - after).abs() / before.abs().clamp(min=1e-30) < opt.converge_cost)
    finest = int((res.level == 1).sum())
    stuck = (~res.accepted[T - 2:]).all(0) if finest >= 2 else torch.zeros(8, dtype=torch.bool)
    taken = (res.status[T - 1] == rw.STEP_OK) | (res.status[T - 1] == rw.STEP_CLIPPED)
    expected = taken & (small_step | small_change | stuck)
    assert torch.equal(res.converged, expected)
    if iterations == 10 or at_truth:  # both outcomes occur, so a constant flag would fail
        assert expected.any() and not expected.all()
    if at_truth:
        assert (stuck & taken).any()


def test_pyramid_level_is_a_render_at_scaled_intrinsics(rwd, duck):
    feats, target, gt, init = case(rwd, duck, 3, seed=5)
    for f in (2, 4):
        Kf = scale_intrinsics(K, f)
        small = rwd.render(duck, feats, gt, Kf, (SIZE[0] // f, SIZE[1] // f))
        pooled, pooled_mask = pool_level(target.features, target.mask, f)
        # the pooled image and the scaled render see the object in the same place and at the same size
        ys, xs = torch.meshgrid(torch.arange(SIZE[0] // f).float(), torch.arange(SIZE[1] // f).float(),
                                indexing="ij")
        for b in range(3):
            m1, m2 = small.mask[b].float(), pooled_mask[b].float()
            c1 = torch.stack([(xs * m1).sum(), (ys * m1).sum()]) / m1.sum()
            c2 = torch.stack([(xs * m2).sum(), (ys * m2).sum()]) / m2.sum()
            assert (c1 - c2).abs().max() < 0.3, (f, b, c1, c2)
            assert abs(float(m1.sum() - m2.sum())) < 0.1 * float(m1.sum())
        inside = small.mask & pooled_mask
        assert (small.features - pooled)[inside].abs().mean() < 0.02
    # and the level's own render is exactly that render (a differentiable refiner keeps every render apart)
    refiner = rw.Refiner([duck] * 3, SIZE, 3, rw.LMOptions(iterations=2, pyramid=(4, 1)), device=TEST_DEVICE,
                         differentiable=True)
    refiner(target.features.to(TEST_DEVICE), feats.to(TEST_DEVICE), gt.to(TEST_DEVICE), K.to(TEST_DEVICE))
    level = refiner.levels[0]
    ours = level.initial_work.features.t.view(3, SIZE[0] // 4, SIZE[1] // 4, 3).cpu()
    assert torch.allclose(ours, rwd.render(duck, feats, gt, scale_intrinsics(K, 4), (SIZE[0] // 4, SIZE[1] // 4)).features,
                          atol=1e-6)


@pytest.mark.parametrize("factor,size", [(2, (17, 23)), (4, (32, 40)), (3, (20, 16))])
def test_pool_kernel_matches_torch_avg_pool(factor, size):
    """The in-loop pooling kernel against torch's avg_pool2d (values averaged inside the mask, the more-than-half-
    inside mask rule, a remainder dropped), and its adjoint under Warp's tape against torch autograd; without a mask, the
    plain block average."""
    import warp as wp

    from repose_warp._warp import on_stream, warp_session, wp_view
    from repose_warp.kernels.pyramid import make_pool_kernel

    gen = torch.Generator().manual_seed(factor)
    B, (H, W), d = 2, size, 3
    feats = torch.rand(B, H, W, d, generator=gen, dtype=torch.float32).to(TEST_DEVICE)
    mask = (torch.rand(B, H, W, generator=gen) > 0.4).to(TEST_DEVICE)
    mask[0, :factor, :factor] = False  # a block with no pixel inside the mask: its plain average
    mask[1, :factor, :factor] = False
    mask[1, :factor // 2, :factor] = True  # a tie (even factors: half inside), left out of the pooled mask
    h, w = H // factor, W // factor
    ref_f, ref_m = pool_level(feats, mask, factor)
    # the reference itself, by brute force over the blocks
    for b, y, x in [(0, 0, 0), (1, 0, 0), (1, h - 1, w - 1), (0, h // 2, w // 2)]:
        block_f = feats[b, y * factor:(y + 1) * factor, x * factor:(x + 1) * factor].reshape(-1, d)
        block_m = mask[b, y * factor:(y + 1) * factor, x * factor:(x + 1) * factor].reshape(-1)
        expected = block_f[block_m].mean(0) if block_m.any() else block_f.mean(0)
        assert torch.allclose(ref_f[b, y, x], expected, atol=1e-6)
        assert bool(ref_m[b, y, x]) == (2 * int(block_m.sum()) > factor * factor)
    out_f = torch.zeros(B * h * w, d, device=TEST_DEVICE)
    out_m = torch.zeros(B * h * w, dtype=torch.uint8, device=TEST_DEVICE)
    grad_in, grad_out = torch.zeros_like(feats), torch.zeros_like(out_f)
    src = wp_view(feats.reshape(-1, d), None, grad_in.reshape(-1, d))
    dst = wp_view(out_f, None, grad_out)
    with warp_session(), on_stream(feats.device):
        tape = wp.Tape()
        with tape:
            wp.launch(make_pool_kernel(factor, d), dim=B * h * w, device=str(feats.device),
                      inputs=[src, wp_view(mask.to(torch.uint8).reshape(-1)), 1, H, W, dst, wp_view(out_m)])
        upstream = torch.rand(B * h * w, d, generator=gen).to(TEST_DEVICE)
        grad_out.copy_(upstream)
        tape.backward()
    assert torch.allclose(out_f.view(B, h, w, d), ref_f, atol=1e-6)
    assert torch.equal(out_m.view(B, h, w).bool(), ref_m)
    x = feats.clone().requires_grad_(True)
    (pool_level(x, mask, factor)[0] * upstream.view(B, h, w, d)).sum().backward()
    assert torch.allclose(grad_in, x.grad, atol=1e-6)
    assert float(x.grad[:, h * factor:].abs().sum() + x.grad[:, :, w * factor:].abs().sum()) == 0.0
    # without a mask: the plain average
    out_plain = torch.zeros_like(out_f)
    with warp_session(), on_stream(feats.device):
        wp.launch(make_pool_kernel(factor, d), dim=B * h * w, device=str(feats.device),
                  inputs=[wp_view(feats.reshape(-1, d)), wp_view(mask.to(torch.uint8).reshape(-1)), 0, H, W,
                          wp_view(out_plain), wp_view(out_m)])
    plain = torch.nn.functional.avg_pool2d(feats.permute(0, 3, 1, 2), factor).permute(0, 2, 3, 1)
    assert torch.allclose(out_plain.view(B, h, w, d), plain, atol=1e-6)
    assert not torch.allclose(plain, ref_f, atol=1e-3)  # the mask did change the values


def test_pyramid_splits_share_out_every_iteration():
    from repose_warp.lm import pyramid_levels

    assert pyramid_levels(10, (8, 4, 2, 1)) == [(8, 1), (4, 2), (2, 2), (1, 5)]
    assert pyramid_levels(10, (8, 4, 2, 1), "even") == [(8, 2), (4, 2), (2, 3), (1, 3)]
    assert pyramid_levels(10, (8, 4, 2, 1), "finest_double") == [(8, 2), (4, 2), (2, 2), (1, 4)]
    assert pyramid_levels(5, (8, 4, 2, 1), "finest_double") == [(8, 1), (4, 1), (2, 1), (1, 2)]
    assert pyramid_levels(2, (8, 4, 2, 1), "even") == [(2, 1), (1, 1)]  # coarsest levels dropped first
    for split in ("finest_half", "finest_double", "even"):
        for n in range(1, 25):
            levels = pyramid_levels(n, (8, 4, 2, 1), split)
            assert sum(t for _, t in levels) == n and levels[-1][0] == 1
            counts = [t for _, t in levels]
            assert counts == sorted(counts)  # finer levels never get fewer
    with pytest.raises(ValueError, match="split"):
        pyramid_levels(4, (2, 1), "odd")
    for bad in (dict(coarse_gain=0.0), dict(coarse_gain=float("nan")), dict(coarse_gain_depth=-1.0),
                dict(coarse_gain_depth=float("inf")), dict(pyramid_split="odd"), dict(max_stencil_gap=0.0),
                dict(max_stencil_gap=-2.0), dict(max_stencil_gap=float("nan"))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            rw.LMOptions(**bad)
    with pytest.raises(TypeError, match="max_stencil_gap"):
        rw.LMOptions(max_stencil_gap="3")
    assert rw.LMOptions(max_stencil_gap=float("inf")).max_stencil_gap == float("inf")  # inf: the test is off
    assert rw.LMOptions().parse_overrides(["max_stencil_gap=inf"]) == {"max_stencil_gap": float("inf")}


def lengthened(steps, positions, gain, gain_depth):
    """(B, 6) float64 steps with the rotation and the translation across the line of sight to ``positions``
    (B, 3) multiplied by ``gain``, the translation along it by ``gain_depth``."""
    ray = positions / positions.norm(dim=-1, keepdim=True)
    tau = steps[:, 3:]
    along = (tau * ray).sum(-1, keepdim=True) * ray
    return torch.cat([gain * steps[:, :3], gain_depth * along + gain * (tau - along)], dim=-1)


def test_coarse_gain_lengthens_the_coarse_steps_only(rwd, duck):
    """With one iteration per level, the coarse level's step under ``coarse_gain`` g is exactly g times the plain
    step from the same pose (where the trust region leaves both alone); the interior rule and a single level do
    not use it."""
    feats, target, gt, init = case(rwd, duck, 4, seed=6, rot_deg=2.0, trans=0.004)
    plain = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=1.0)
    gained = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=2.5,
                        coarse_gain_depth=2.5)
    assert plain.level.tolist() == [2, 1]
    # coarse_gain=1 is the plain step: the depth factor (default 2) is capped at it
    assert rw.LMOptions(coarse_gain=1.0).depth_gain == 1.0 and not plain.gained.any()
    free = (plain.status[0] == rw.STEP_OK) & (gained.status[0] == rw.STEP_OK)
    assert free.sum() >= 2
    assert torch.allclose(gained.steps[0][free], 2.5 * plain.steps[0][free], rtol=1e-5, atol=1e-8)
    # the part of the translation along the line of sight to the object takes its own factor
    split = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=2.5,
                       coarse_gain_depth=0.5)
    free = (plain.status[0] == rw.STEP_OK) & (split.status[0] == rw.STEP_OK)
    assert free.sum() >= 2
    expected = lengthened(plain.steps[0].double(), init[:, :3, 3].double(), 2.5, 0.5)
    assert torch.allclose(split.steps[0][free].double(), expected[free], rtol=1e-5, atol=1e-8)
    along = (expected[:, 3:] * torch.nn.functional.normalize(init[:, :3, 3].double(), dim=-1)).sum(-1)
    assert (along[free].abs() > 1e-5).all()  # the case has steps in depth for the factor to act on
    a = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=1.0,
                   region="interior")  # no silhouette pixels: the plain step
    b = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=2.5,
                   region="interior")
    # equal up to the order of CUDA's atomic sums (a gain of 2.5 would move the poses by ~1e-3)
    assert torch.allclose(a.history, b.history, rtol=0, atol=1e-5) and not b.gained.any()
    # "auto" matches the silhouette on the coarse level with a target mask too, so its steps are lengthened
    masked = rwd.refine(target.features, duck, feats, init, K, iterations=2, pyramid=(2, 1), coarse_gain=2.5,
                        target_mask=target.mask)
    assert masked.gained[0].any() and not masked.gained[1].any()
    one = rwd.refine(target.features, duck, feats, init, K, iterations=3, pyramid=(1,), coarse_gain=1.0)
    one_gained = rwd.refine(target.features, duck, feats, init, K, iterations=3, pyramid=(1,), coarse_gain=2.5)
    assert torch.allclose(one.history, one_gained.history, rtol=0, atol=1e-5)


def test_a_rejection_turns_the_gain_off_for_the_rest_of_the_level(rwd, duck):
    """On a coarse level each step is ``coarse_gain`` times the Marquardt step of the float64 normal equations
    from ``linearize`` (pooled map, scaled K) until the level's first rejection, and the plain step from then
    on; the finest level's steps are never lengthened."""
    from repose_warp.lm import pyramid_levels

    feats, target, gt, init = case(rwd, duck, 4, seed=7, rot_deg=6.0, trans=0.02)
    gain, gain_depth = 3.0, 1.5
    res = rwd.refine(target.features, duck, feats, init, K, iterations=12, pyramid=(2, 1), coarse_gain=gain,
                     coarse_gain_depth=gain_depth, damping=1e-3, max_rotation=10.0, max_translation=10.0)
    coarse = dict(pyramid_levels(12, (2, 1), rw.LMOptions().pyramid_split))[2]
    assert not res.gained[coarse:].any()
    pooled, _ = pool_level(target.features, None, 2)
    seen = set()
    for k in range(coarse):
        lin = rwd.linearize(pooled, duck, feats, res.history[k], scale_intrinsics(K, 2))
        for b in range(4):
            was_lengthened = bool(res.accepted[:k, b].all())  # no rejection yet on this level
            assert bool(res.gained[k, b]) == was_lengthened
            if res.status[k, b] != rw.STEP_OK:
                continue
            D = torch.diag(torch.diagonal(lin.H[b]))
            plain = torch.linalg.solve(lin.H[b] + float(res.damping[k, b]) * D, lin.g[b])
            expected = plain
            if was_lengthened:
                expected = lengthened(plain[None], res.history[k, b, :3, 3][None].double(), gain, gain_depth)[0]
            seen.add(was_lengthened)
            assert torch.allclose(res.steps[k, b].double(), expected, rtol=2e-3, atol=1e-6), (k, b)
    assert seen == {True, False}, "the case should see both a lengthened step and a plain one after a rejection"


def test_level_rule_resolution():
    """Which pixels and which M-estimator each level uses (LMOptions.level_rule)."""
    default = rw.LMOptions()
    for mask in (False, True):
        assert default.level_rule(mask, "coarse") == ("mask_ring", "none", 0.1)  # the silhouette
        assert default.level_rule(mask, "finest") == ("interior", "tukey", 0.3)  # then the texture
    assert default.level_rule(False, "single") == ("mask_ring", "none", 0.1)
    assert default.level_rule(True, "single") == ("interior", "none", 0.1)
    assert default.level_rule(False, "finest").silhouette is False and default.level_rule(False, "coarse").silhouette
    same = rw.LMOptions(finest_region="same", finest_robust="same")
    assert same.level_rule(False, "finest") == ("mask_ring", "none", 0.1)
    assert same.level_rule(True, "finest") == ("interior", "none", 0.1)
    ring = rw.LMOptions(region="mask_ring")  # an explicit region is not switched by "auto"
    assert ring.level_rule(True, "finest") == ring.level_rule(True, "coarse") == ("mask_ring", "none", 0.1)
    forced = rw.LMOptions(region="mask_ring", finest_region="mask", finest_robust="cauchy", finest_robust_scale=0.2)
    assert forced.level_rule(True, "finest") == ("mask", "cauchy", 0.2)
    assert forced.level_rule(True, "single") == ("mask_ring", "none", 0.1)
    published = rw.LMOptions.published()
    assert {published.level_rule(False, p) for p in ("single", "coarse", "finest")} == {("mask_ring", "none", 0.1)}
    with pytest.raises(ValueError, match="position"):
        default.level_rule(False, "middle")
    for bad in (dict(finest_region="everything"), dict(finest_region="auto "), dict(finest_robust="l1"),
                dict(finest_robust_scale=0.0), dict(finest_robust_scale=float("inf"))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            rw.LMOptions(**bad)


@pytest.mark.parametrize("finest", [dict(), dict(finest_region="same", finest_robust="same"),
                                    dict(finest_region="mask", finest_robust="huber", finest_robust_scale=0.05)])
def test_finest_level_steps_follow_its_rule(rwd, duck, finest):
    """Each finest-level step of a pyramid is the Marquardt step of the float64 normal equations from
    ``linearize`` with that level's rule (default without a target mask: interior pixels, Tukey 0.3), and the
    recorded cost at the final pose is that rule's image cost; the coarse level keeps ``region`` / ``robust``."""
    feats, target, gt, init = case(rwd, duck, 4, seed=8, rot_deg=3.0, trans=0.01)
    opts = rw.LMOptions(iterations=5, pyramid=(2, 1), coarse_gain=1.0, **finest)
    res = rwd.refine(target.features, duck, feats, init, K, options=opts)
    rule, coarse_rule = opts.level_rule(False, "finest"), opts.level_rule(False, "coarse")
    checked = 0
    for k, factor in enumerate(res.level.tolist()):
        r = rule if factor == 1 else coarse_rule
        fmap, Kk = (target.features, K) if factor == 1 else (pool_level(target.features, None, factor)[0],
                                                             scale_intrinsics(K, factor))
        lin = rwd.linearize(fmap, duck, feats, res.history[k], Kk, region=r.region, robust=r.robust,
                            robust_scale=r.robust_scale)
        for b in range(4):
            if res.status[k, b] != rw.STEP_OK:
                continue
            D = torch.diag(torch.diagonal(lin.H[b]))
            step = torch.linalg.solve(lin.H[b] + float(res.damping[k, b]) * D, lin.g[b])
            assert torch.allclose(res.steps[k, b].double(), step, rtol=2e-3, atol=1e-6), (k, b, r)
            checked += factor == 1
    assert checked >= 4
    final = rwd.linearize(target.features, duck, feats, res.poses, K, region=rule.region, robust=rule.robust,
                          robust_scale=rule.robust_scale)
    assert torch.allclose(res.costs[-1].double(), final.image_cost, rtol=1e-4, atol=1e-9)


def test_option_overrides_are_read_as_the_fields_types():
    from repose_warp import LMOptions

    base = LMOptions()
    got = base.parse_overrides(["region=mask_ring", "pyramid=4,2,1", "step_control=no", "coarse_gain=1.5",
                                "iterations=7"])
    assert got == {"region": "mask_ring", "pyramid": (4, 2, 1), "step_control": False, "coarse_gain": 1.5,
                   "iterations": 7}
    assert base.replace(**got).pyramid == (4, 2, 1)
    for bad, match in (("regoin=auto", "FIELD one of"), ("region", "FIELD=VALUE"), ("iterations=five", "not a valid int"),
                       ("step_control=maybe", "not a valid bool")):
        with pytest.raises(ValueError, match=match):
            base.parse_overrides([bad])


@pytest.mark.parametrize("pyramid,with_mask", [((1,), False), ((4, 2, 1), True)])
def test_result_records_are_the_loop_buffers_read_in_torch(duck, ape, pyramid, with_mask):
    """The result's records, gathered by one kernel at the end of the loop (kernels.records), equal the torch
    reading of the loop's buffers they replace: rows picked by the row plan, mean costs, counts, dtypes, flags."""
    from repose_warp.lm import mean_image_cost, residual_and_count

    gen = torch.Generator().manual_seed(21)
    gt = random_poses(4, gen, dist=(0.45, 0.7)).float()
    meshes = [duck, ape, duck, ape]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    dev = torch.device(TEST_DEVICE)
    # rendered on the test device: a GPU machine's Warp may have no CPU compiler
    target = rw.render(meshes, [f.to(dev) for f in feats], gt.to(dev), K.to(dev), SIZE)
    init = G.perturb_poses(gt, 4.0, 0.02, generator=gen, exact=True)
    init[3, 0, 3] = 5.0  # off screen: empty steps
    refiner = rw.Refiner(meshes, SIZE, 3, rw.LMOptions(iterations=6, pyramid=pyramid), device=dev)
    res = refiner(target.features.to(dev), [f.to(dev) for f in feats], init.to(dev), K.to(dev),
                  target_mask=target.mask.to(dev) if with_mask else None)
    rows = refiner.neq.index_select(0, refiner._result_rows)
    residuals, pixels = residual_and_count(rows[:-1])
    costs = mean_image_cost(refiner.image_costs.index_select(0, refiner._result_rows)).float()
    expected = dict(residuals=residuals, pixels=pixels, status=refiner.status.to(torch.int64), costs=costs,
                    damping=refiner.damping_rows.index_select(0, refiner._damping_used),
                    accepted=refiner.accepted.bool(), gained=refiner.gained.bool(), converged=refiner.converged.bool())
    for name, value in expected.items():
        got = getattr(res, name)
        assert got.dtype == value.dtype and got.shape == value.shape and torch.equal(got, value), name
    assert res.status[:, 3].eq(rw.STEP_EMPTY).all() and res.accepted[:, :3].any() and (res.pixels[:, 3] == 0).all()
    assert len(set(res.damping[:, 0].tolist())) > 1  # the damping adapted: not one constant row
    # fresh tensors: a second call does not change the first result
    before = {name: getattr(res, name).clone() for name in expected}
    refiner(target.features.to(dev), [f.to(dev) for f in feats], gt.to(dev), K.to(dev))
    assert all(torch.equal(getattr(res, name), value) for name, value in before.items())
