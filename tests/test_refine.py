"""LM refinement: convergence on the geometric case, batching, failure reporting."""

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import ellipsoid_mesh, random_poses

SIZE = (96, 128)
K = G.pinhole_intrinsics(*SIZE, 560.0)


def geometric_case(rwd, mesh, n, seed, rot_deg=8.0, trans=0.015):
    gen = torch.Generator().manual_seed(seed)
    poses_gt = random_poses(n, gen).float()
    feats = torch.from_numpy(mesh.normalized_coordinates())
    target = rwd.render(mesh, feats, poses_gt, K, SIZE)
    poses_init = G.perturb_poses(poses_gt, rot_deg, trans, generator=gen)
    return feats, target, poses_gt, poses_init


def errors(poses, poses_gt):
    return G.rotation_error_deg(poses[..., :3, :3], poses_gt[..., :3, :3]), G.translation_error(poses, poses_gt)


def test_converges_on_linemod_geometric_case(rwd, duck):
    feats, target, poses_gt, poses_init = geometric_case(rwd, duck, 20, seed=0)
    res = rwd.refine(target.features, duck, feats, poses_init, K, iterations=10, target_mask=target.mask)
    rot0, trans0 = errors(poses_init, poses_gt)
    rot, trans = errors(res.poses, poses_gt)
    assert rot0.max() > 4.0 and trans0.max() > 0.01, "the initial errors should span the tested range"
    assert rot.median() < 0.2, f"median rotation error {rot.median():.3f} deg"
    assert trans.median() < 1e-3, f"median translation error {trans.median() * 1e3:.3f} mm"
    assert (rot < rot0).all() and (trans < trans0).all(), "an object diverged"
    assert res.history.shape == (11, 20, 4, 4) and torch.equal(res.history[0], poses_init)
    assert torch.equal(res.history[-1], res.poses)
    assert res.residuals[-1].mean() < res.residuals[0].mean()
    assert (res.status != rw.STEP_EMPTY).all() and (res.status != rw.STEP_SINGULAR).all()


def test_converges_quadratically_on_a_smooth_blob(rwd):
    blob = ellipsoid_mesh(rings=32, segments=48)
    feats, target, poses_gt, poses_init = geometric_case(rwd, blob, 6, seed=1, rot_deg=6.0, trans=0.01)
    res = rwd.refine(target.features, blob, feats, poses_init, K, iterations=6, target_mask=target.mask)
    rot, trans = errors(res.poses, poses_gt)
    assert rot.max() < 0.05 and trans.max() < 2e-4, (rot, trans)


def test_batched_call_equals_single_calls(rwd, duck, ape):
    meshes = [duck, ape, duck, ape, duck]
    gen = torch.Generator().manual_seed(2)
    poses_gt = random_poses(5, gen).float()
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    target = rwd.render(meshes, feats, poses_gt, K, SIZE)
    poses_init = G.perturb_poses(poses_gt, 5.0, 0.01, generator=gen)
    batched = rwd.refine(target.features, meshes, feats, poses_init, K, iterations=5, target_mask=target.mask)
    # on CUDA the normal equations are summed by float32 atomics in no fixed order, so the two calls' poses agree
    # to rounding only
    atol = 1e-6 if rwd.device.type == "cpu" else 1e-4
    for b in range(5):
        single = rwd.refine(target.features[b : b + 1], meshes[b], feats[b], poses_init[b : b + 1], K, iterations=5,
                           target_mask=target.mask[b : b + 1])
        assert torch.allclose(single.history[:, 0], batched.history[:, b], atol=atol), \
            (b, float((single.history[:, 0] - batched.history[:, b]).abs().max()))
        assert torch.equal(single.status[:, 0], batched.status[:, b])


def test_off_screen_and_behind_camera_objects_keep_their_pose(rwd, duck):
    feats, target, poses_gt, poses_init = geometric_case(rwd, duck, 3, seed=3)
    poses_init = poses_init.clone()
    poses_init[1, :3, 3] = torch.tensor([3.0, 0.0, 0.6])  # far off screen
    poses_init[2, 2, 3] = -0.6  # behind the camera
    res = rwd.refine(target.features, duck, feats, poses_init, K, iterations=3, target_mask=target.mask)
    assert (res.status[:, 1:] == rw.STEP_EMPTY).all()
    assert torch.equal(res.poses[1:], poses_init[1:])
    assert res.failed.tolist() == [False, True, True]
    assert (res.pixels[:, 1:] == 0).all()
    # the visible object is refined exactly as it would be alone
    alone = rwd.refine(target.features[:1], duck, feats, poses_init[:1], K, iterations=3, target_mask=target.mask[:1])
    assert not torch.equal(alone.poses, poses_init[:1])
    assert torch.allclose(res.history[:, 0], alone.history[:, 0], atol=1e-6)


def test_empty_target_mask_is_reported(rwd, duck):
    feats, target, _, poses_init = geometric_case(rwd, duck, 2, seed=4)
    mask = target.mask.clone()
    mask[0] = False
    res = rwd.refine(target.features, duck, feats, poses_init, K, iterations=2, target_mask=mask)
    assert (res.status[:, 0] == rw.STEP_EMPTY).all() and torch.equal(res.poses[0], poses_init[0])
    assert (res.status[:, 1] != rw.STEP_EMPTY).all()


def test_trust_region_limits_each_step(rwd, duck):
    feats, target, _, poses_init = geometric_case(rwd, duck, 4, seed=5, rot_deg=8.0, trans=0.015)
    res = rwd.refine(target.features, duck, feats, poses_init, K, iterations=3, target_mask=target.mask,
                    max_rotation=0.01, max_translation=0.002)
    rot_step = res.steps[..., :3].norm(dim=-1)
    trans_step = res.steps[..., 3:].norm(dim=-1)
    depth = res.history[:-1, :, 2, 3].abs()
    assert (rot_step <= 0.01 * (1 + 1e-4)).all()
    assert (trans_step <= 0.002 * depth * (1 + 1e-4)).all()
    assert (res.status == rw.STEP_CLIPPED).any()
    # the accepted increments are what moved the poses: R_{i+1} = exp(omega) R_i, t_{i+1} = t_i + tau; a rejected
    # step (step control) leaves the pose as it was
    h = res.history.double()
    acc = res.accepted
    assert acc.any()
    R_next = G.so3_exp(res.steps[..., :3].double()) @ h[:-1, :, :3, :3]
    assert torch.allclose(R_next[acc], h[1:, :, :3, :3][acc], atol=1e-5)
    assert torch.allclose((h[:-1, :, :3, 3] + res.steps[..., 3:].double())[acc], h[1:, :, :3, 3][acc], atol=1e-6)
    assert torch.equal(h[1:][~acc], h[:-1][~acc])


@pytest.mark.parametrize("region", ["mask", "mask_ring", "interior"])
def test_every_region_rule_runs(rwd, duck, region):
    feats, target, _, poses_init = geometric_case(rwd, duck, 2, seed=6, rot_deg=2.0, trans=0.003)
    res = rwd.refine(target.features, duck, feats, poses_init, K, iterations=2, region=region)
    assert torch.isfinite(res.poses).all() and (res.pixels > 0).all()
    lin = rwd.linearize(target.features, duck, feats, poses_init, K, region=region)
    mask = rwd.render(duck, feats, poses_init, K, SIZE).mask
    if region == "mask":
        assert torch.equal(lin.selected, mask)
    elif region == "interior":
        assert (lin.selected <= mask).all() and lin.selected.sum() < mask.sum()
    else:
        assert (lin.selected >= mask).all() and lin.selected.sum() > mask.sum()


@pytest.mark.parametrize("with_mask", [True, False])
def test_a_window_that_holds_the_objects_refines_as_the_whole_frame(rwd, duck, with_mask):
    """refine(window=...) on full frames: each object refined on its window (aligned to the pyramid's coarsest
    factor, K shifted) ends where the whole-frame refinement ends; "auto" picks a multiple of 32 that holds the
    objects; a window that cuts an object refines on that window's pixels alone (the test would notice the window
    being ignored; its poses may still reach the truth, the target being exact)."""
    size = (240, 320)
    Kf = G.pinhole_intrinsics(*size, 560.0)
    gen = torch.Generator().manual_seed(3)
    # objects away from the centre (the window moves), far enough to fit in 96 px
    poses_gt = torch.stack([G.look_at_pose([0.35 * (k - 1.5) / 1.5, 0.2 * (-1) ** k, 0.75], up=(0, 1, 0))
                            for k in range(4)])
    poses_gt[:, 0, 3] += torch.tensor([-0.08, -0.03, 0.03, 0.08])
    feats = torch.from_numpy(duck.normalized_coordinates())
    target = rwd.render(duck, feats, poses_gt, Kf, size)
    init = G.perturb_poses(poses_gt, 4.0, 0.008, generator=gen)
    mask = target.mask if with_mask else None
    full = rwd.refine(target.features, duck, feats, init, Kf, target_mask=mask)
    win = rwd.refine(target.features, duck, feats, init, Kf, target_mask=mask, window=96)
    auto = rwd.refine(target.features, duck, feats, init, Kf, target_mask=mask, window="auto")
    assert (full.poses - win.poses).abs().max() < 1e-5
    assert (full.poses - auto.poses).abs().max() < 1e-5
    assert torch.equal(full.accepted, win.accepted)
    cut = rwd.refine(target.features, duck, feats, init, Kf, target_mask=mask, window=24)
    assert (full.pixels[-1] > 24 * 24).all(), "each object should cover more than the cutting window"
    assert (cut.pixels <= 24 * 24).all()
    for bad in (0, 2.5, True, "big"):
        with pytest.raises(ValueError, match="window"):
            rw.refine(target.features, duck, feats, init, Kf, window=bad)


def five_objects_on_a_frame(duck, ape, dev):
    """Two meshes, 5 objects on a full 120x160 frame (a few percent of it each), the fourth cut by the frame's
    edge: (size, batch, inputs, ground-truth poses, the target render)."""
    size = (120, 160)
    K = G.pinhole_intrinsics(*size, 240.0)
    meshes = [duck, ape, duck, ape, duck]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    gen = torch.Generator().manual_seed(11)
    gt = random_poses(5, gen, dist=(0.5, 0.7)).float()
    gt[:, 0, 3] += torch.tensor([0.0, 0.05, -0.05, 0.2, 0.0])  # the fourth object is cut by the frame's edge
    # rendered on the test device: a CUDA machine may have no CPU compiler for Warp
    target = rw.render(meshes, [f.float().to(dev) for f in feats], gt.to(dev), K.to(dev), size)
    init = G.perturb_poses(gt, 3.0, 0.01, generator=gen, exact=True)
    inputs = (target.features.to(dev), [f.float().to(dev) for f in feats], init.to(dev), K.expand(5, 3, 3).to(dev))
    return size, rw.MeshBatch(meshes, dev), inputs, gt, target


@pytest.mark.parametrize("with_mask", [False, True])
def test_pixel_rectangles_do_not_change_the_loop(duck, ape, monkeypatch, with_mask):
    """The loop's per-pixel stages visit each object's pixel rectangle; with every rectangle forced to the whole
    image (the loop before rectangles) the default loop takes the same steps to the same poses and costs, up to
    the float rounding of sums taken in another order. Two meshes, 5 objects, full 120x160 frames (the objects
    cover a few percent of them), one object partly off the frame."""
    from repose_warp import refiner as refiner_module
    from repose_warp.render import RenderBuffers

    from conftest import TEST_DEVICE

    class WholeImage(RenderBuffers):
        def launch(self, *args, **kwargs):
            super().launch(*args, **kwargs)
            self.rects.t[:, 0:2] = 0
            self.rects.t[:, 2] = self.width - 1
            self.rects.t[:, 3] = self.height - 1

    dev = torch.device(TEST_DEVICE)
    size, batch, inputs, gt, target = five_objects_on_a_frame(duck, ape, dev)
    options = rw.LMOptions(iterations=6)
    mask = target.mask.to(dev) if with_mask else None
    refiner = rw.Refiner(batch, size, 3, options, use_graph=False)
    bounded = refiner(*inputs, target_mask=mask)
    rects = refiner.levels[-1].initial_work.rects.t.cpu()
    assert ((rects[:, 2] - rects[:, 0] + 1) * (rects[:, 3] - rects[:, 1] + 1)).max() < 0.2 * size[0] * size[1]
    monkeypatch.setattr(refiner_module, "RenderBuffers", WholeImage)
    whole_refiner = rw.Refiner(batch, size, 3, options, use_graph=False)
    assert isinstance(whole_refiner.levels[-1].initial_work, WholeImage)
    whole = whole_refiner(*inputs, target_mask=mask)
    assert torch.equal(bounded.accepted, whole.accepted) and torch.equal(bounded.status, whole.status)
    # sums in another order round differently, and six iterations amplify it (measured on the CPU: up to 9e-6 in the
    # poses; CUDA's float32 atomics add in no fixed order even between two runs of one loop)
    assert torch.allclose(bounded.poses, whole.poses, atol=3e-5 if dev.type == "cpu" else 1e-4)
    # near convergence the cost is about quadratic in the pose error, so poses that differ by that rounding
    # (~1e-5 of an error of ~1e-3) change it by up to ~1e-2 relative (measured: 3e-3)
    assert torch.allclose(bounded.costs, whole.costs, rtol=1e-2, atol=1e-9)
    # the loop did refine (from 3 degrees). Known failure: with the target mask, the object cut by the frame's edge
    # ends at 5.0 deg (BENCHMARKS.md, "The target pyramid inside the mask": its 60x80 level, 68 pixels, takes it
    # from 3 to 13.6 deg, and the finest level's last two steps are rejected)
    error = G.rotation_error_deg(bounded.poses.cpu()[:, :3, :3], gt[:, :3, :3])
    assert (error[[0, 1, 2, 4]] < 1.0).all(), error
    assert with_mask or error[3] < 1.0, error


def test_passes_over_large_rectangles_do_not_change_the_loop(duck, ape, monkeypatch):
    """A refiner without the tape has its per-pixel stages go over rectangles larger than
    ``rasterize.PASS_PIXELS`` in passes (fewer threads for full frames with small objects). With a pass of 64
    pixels, so that every object's rectangle takes several (several passes of the reduction's block too), the
    loop takes the same steps to the same poses as with one pass, up to the rounding of sums in another order."""
    from repose_warp.kernels import rasterize

    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    size, batch, inputs, gt, target = five_objects_on_a_frame(duck, ape, dev)
    options = rw.LMOptions(iterations=6)
    mask = target.mask.to(dev)
    one_pass = rw.Refiner(batch, size, 3, options, use_graph=False)
    single = one_pass(*inputs, target_mask=mask)
    monkeypatch.setattr(rasterize, "PASS_PIXELS", 64)
    passes = rw.Refiner(batch, size, 3, options, use_graph=False)
    finest = passes.levels[-1]
    assert finest.initial_work.threads_per_object == 16 and finest.reduce_threads == 256
    assert one_pass.levels[-1].reduce_threads > finest.reduce_threads
    split = passes(*inputs, target_mask=mask)
    rects = finest.initial_work.rects.t.cpu()
    areas = (rects[:, 2] - rects[:, 0] + 1) * (rects[:, 3] - rects[:, 1] + 1)
    assert (areas > 2 * 256 * 2).sum() >= 3, areas  # several passes of the reduction's one block
    assert torch.equal(single.accepted, split.accepted) and torch.equal(single.status, split.status)
    assert torch.equal(single.pixels, split.pixels)
    assert torch.allclose(single.poses, split.poses, atol=3e-5 if dev.type == "cpu" else 1e-4)
    assert torch.allclose(single.costs, split.costs, rtol=1e-2, atol=1e-9)
    error = G.rotation_error_deg(split.poses.cpu()[:, :3, :3], gt[:, :3, :3])
    assert (error[[0, 1, 2, 4]] < 1.0).all(), error


def test_a_refiner_reuses_textures_only_while_they_are_unchanged(rwd, duck, ape):
    """A Refiner call skips copying the textures when it is given the same tensors as last time, unmodified. An
    in-place change, other tensors with the same values changed, or a float damping against a tensor one must
    each give the result of a fresh refiner called with those inputs: the copy is only saved, never stale."""
    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    meshes = [duck, ape]
    gen = torch.Generator().manual_seed(3)
    poses_gt = random_poses(2, gen).float()
    feats = [torch.from_numpy(m.normalized_coordinates()).float() for m in meshes]
    target = rwd.render(meshes, feats, poses_gt, K, SIZE)  # the test device: a GPU machine may lack a CPU compiler
    init = G.perturb_poses(poses_gt, 6.0, 0.01, generator=gen).to(dev)
    fmap, mask = target.features.to(dev), target.mask.to(dev)
    Kd = K.to(dev)
    opts = rw.LMOptions(iterations=3)

    def fresh(textures, damping=1e-3):
        return rw.Refiner(meshes, SIZE, 3, opts, device=dev)(fmap, textures, init, Kd, damping=damping,
                                                             target_mask=mask).poses

    textures = [f.to(dev).clone() for f in feats]  # clones: on the CPU .to() would share feats' storage
    refiner = rw.Refiner(meshes, SIZE, 3, opts, device=dev)
    first = refiner(fmap, textures, init, Kd, target_mask=mask).poses
    atol = 1e-5 if dev.type == "cpu" else 1e-4  # CUDA: float32 atomics in no fixed order
    assert torch.allclose(first, fresh(textures), atol=atol)
    assert refiner._held_textures is not None  # the next call with these tensors skips their copy
    again = refiner(fmap, textures, init, Kd, target_mask=mask).poses
    assert torch.allclose(again, first, atol=atol)
    # an in-place change of one texture (its version counter moves): the call must see the new values
    textures[1].mul_(-1.0).add_(1.0)
    changed = refiner(fmap, textures, init, Kd, target_mask=mask).poses
    want = fresh(textures)
    assert torch.allclose(changed, want, atol=atol)
    assert (changed - first).abs().max() > 1e-4, "the changed texture should move the refined pose"
    # new tensors holding the original values: the original result again
    restored = refiner(fmap, [f.to(dev).clone() for f in feats], init, Kd, target_mask=mask).poses
    assert torch.allclose(restored, first, atol=atol)
    # a tensor damping, then a float one again: each call's damping is the one used
    heavy = torch.full((2,), 1e3, device=dev)
    damped = refiner(fmap, textures, init, Kd, damping=heavy, target_mask=mask)
    assert torch.allclose(damped.poses, fresh(textures, heavy), atol=atol)
    assert torch.allclose(damped.damping[0], heavy)
    light = refiner(fmap, textures, init, Kd, damping=1e-3, target_mask=mask)
    assert torch.allclose(light.damping[0], torch.full((2,), 1e-3, device=dev))
    # a float damping is filled in only when it changes: another float, then the first again
    for value in (0.5, 0.5, 1e-3):
        again = refiner(fmap, textures, init, Kd, damping=value, target_mask=mask)
        assert torch.allclose(again.damping[0], torch.full((2,), value, device=dev))
    assert torch.allclose(again.poses, light.poses, atol=atol)
    assert torch.allclose(light.poses, want, atol=atol)


def test_a_result_is_its_own_copy_of_the_records(rwd, duck, ape):
    """Every tensor of a result is a copy: a later call of the same refiner (other inputs, validate="device")
    leaves the first result as it was, and its records agree with each other (the history's last pose is
    ``poses``, its first the initial pose; one level per iteration; flags read as bools)."""
    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    meshes = [duck, ape]
    gen = torch.Generator().manual_seed(4)
    poses_gt = random_poses(2, gen).float()
    feats = [torch.from_numpy(m.normalized_coordinates()).float().to(dev) for m in meshes]
    target = rwd.render(meshes, feats, poses_gt, K, SIZE)
    init = G.perturb_poses(poses_gt, 6.0, 0.01, generator=gen).to(dev)
    fmap, mask, Kd = target.features.to(dev), target.mask.to(dev), K.to(dev)
    refiner = rw.Refiner(meshes, SIZE, 3, rw.LMOptions(iterations=4), device=dev)
    first = refiner(fmap, feats, init, Kd, target_mask=mask, validate="device")
    fields = {k: v for k, v in vars(first).items() if isinstance(v, torch.Tensor)}
    assert set(fields) >= {"poses", "history", "residuals", "pixels", "status", "steps", "accepted", "damping",
                           "costs", "converged", "level", "gained", "input_errors"}
    kept = {k: v.clone() for k, v in fields.items()}
    assert torch.equal(first.history[0], init) and torch.equal(first.history[-1], first.poses)
    assert first.accepted.dtype == torch.bool and first.converged.shape == (2,) and first.level.shape == (4,)
    assert first.input_errors.tolist() == [0, 0]
    moved = init.clone()
    moved[:, 0, 3] += 0.01
    moved[1, 2, 3] = float("nan")
    second = refiner(fmap * 0.5, feats, moved, Kd, target_mask=mask, validate="device")
    assert second.input_errors[1] != 0 and not torch.equal(second.history, first.history)
    for k, v in fields.items():
        assert torch.equal(v, kept[k]) or (v.is_floating_point() and torch.allclose(v, kept[k], equal_nan=True)), k
