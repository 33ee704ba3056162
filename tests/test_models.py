"""Model shapes and end-to-end gradient flow through RePOSE."""

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp.models import RePOSE, TextureNet, UNet
from repose_warp.models.repose import OBJECT_LEVEL

from conftest import TEST_DEVICE, ellipsoid_mesh


def test_unet_shapes_and_errors():
    net = UNet(out_channels=5, width=8, decoder_width=16)
    y, logits = net(torch.rand(2, 3, 32, 40))
    assert y.shape == (2, 32, 40, 5) and y.is_contiguous() and y.dtype == torch.float32
    assert logits.shape == (2, 32, 40) and logits.dtype == torch.float32

    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.rand(1, 3, 30, 40))


def test_mask_loss_is_balanced_bce_and_learns():
    """mask_loss equals a hand-written class-balanced BCE, and a few steps of it on the mask head alone make the
    head's mask match a fixed target (the loss falls, the IoU rises)."""
    from repose_warp.training import mask_loss

    torch.manual_seed(0)
    logits = torch.randn(2, 8, 8)
    target = torch.zeros(2, 8, 8, dtype=torch.bool)
    target[0, 2:5, 2:5] = True
    target[1, :, :4] = True
    loss = mask_loss(logits, target)
    for b in range(2):
        p = target[b].float().mean().clamp(1e-3, 0.5)
        bce = torch.nn.functional.binary_cross_entropy_with_logits(logits[b], target[b].float(), reduction="none")
        expected = (torch.where(target[b], 0.5 / p, 0.5 / (1 - p)) * bce).mean()
        assert torch.allclose(loss[b], expected, rtol=1e-5)
    net = UNet(out_channels=3, width=8, decoder_width=16)
    images = torch.rand(2, 3, 32, 32)
    images[0, :, 8:20, 8:20] = 1.0  # a bright square: the "object"
    visible = torch.zeros(2, 32, 32, dtype=torch.bool)
    visible[0, 8:20, 8:20] = True
    visible[1, 16:, 16:] = True
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        _, logits = net(images)
        loss = mask_loss(logits, visible).mean()
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    _, logits = net(images)
    iou = ((logits > 0) & visible).sum() / ((logits > 0) | visible).sum()
    assert float(loss.detach()) < 0.3 * first and float(iou) > 0.8, (first, float(loss.detach()), float(iou))


def test_encoder_loads_torchvision_format_weights(tmp_path):
    """The encoder's state dict has torchvision resnet18's names and shapes (checked against torchvision itself
    where it is installed); such a file, with fc and a "module." prefix, loads; a wrong one is refused."""
    from repose_warp.models.unet import ResNet18Encoder, load_encoder_weights

    enc = ResNet18Encoder(64)
    own = enc.state_dict()
    assert len(own) == 120 and own["layer4.1.conv2.weight"].shape == (512, 512, 3, 3)
    assert own["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1)
    try:
        import torchvision
    except ImportError:
        torchvision = None
    if torchvision is not None:
        tv = {k: v for k, v in torchvision.models.resnet18().state_dict().items() if not k.startswith("fc.")}
        assert {k: tuple(v.shape) for k, v in tv.items()} == {k: tuple(v.shape) for k, v in own.items()}
    donor = ResNet18Encoder(64)
    for p in donor.parameters():
        torch.nn.init.normal_(p)
    state = {f"module.{k}": v for k, v in donor.state_dict().items()}
    state["module.fc.weight"], state["module.fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    torch.save({"state_dict": state}, tmp_path / "r18.pth")
    ignored = load_encoder_weights(enc, str(tmp_path / "r18.pth"))
    assert ignored == ["fc.bias", "fc.weight"]
    assert torch.equal(enc.layer3[1].conv1.weight, donor.layer3[1].conv1.weight)
    with pytest.raises(ValueError, match="not a ResNet-18 of this width"):
        load_encoder_weights(ResNet18Encoder(32), str(tmp_path / "r18.pth"))
    with pytest.raises(ValueError, match="no such file"):
        load_encoder_weights(enc, str(tmp_path / "missing.pth"))

    class Evil:
        def __reduce__(self):
            return (open, (str(tmp_path / "pwned"), "w"))

    torch.save({"conv1.weight": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(ValueError, match="not a plain torch state dict"):
        load_encoder_weights(enc, str(tmp_path / "evil.pth"))
    assert not (tmp_path / "pwned").exists()


def test_texture_net():
    t = TextureNet(7, out_channels=4)
    assert t().shape == (7, 4)
    init = torch.rand(7, 3) - 0.5
    t = TextureNet(7, out_channels=5, init=init)  # starts as the identity on the first 3 channels
    assert torch.equal(t()[:, :3], init) and torch.equal(t()[:, 3:], torch.zeros(7, 2))
    t().sum().backward()  # and every part can learn from there
    assert t.latent.grad.abs().sum() > 0 and t.mlp[2].weight.grad[:, 6:].abs().sum() > 0


def test_textures_start_as_coordinates_or_vertex_colours():
    import numpy as np

    mesh = ellipsoid_mesh(rings=6, segments=8)
    colours = np.random.default_rng(0).random((mesh.num_vertices, 3)).astype(np.float32)
    coloured = rw.Mesh(mesh.vertices, mesh.faces, colors=colours, name="coloured")
    plain = rw.Mesh(mesh.vertices, mesh.faces, name="plain")  # no colours: grey
    model = RePOSE({"coloured": coloured, "plain": plain}, width=8)  # colours: the default
    feats = dict(zip(["coloured", "plain"], model.vertex_features(["coloured", "plain"])))
    assert torch.allclose(feats["coloured"], torch.from_numpy(colours) - 0.5, atol=1e-6)
    assert torch.allclose(feats["plain"], torch.full_like(feats["plain"], 0.1), atol=1e-6)
    assert model.architecture()["texture_init"] == "colors"
    coords = RePOSE({"coloured": coloured}, width=8, texture_init="coordinates")
    expected = torch.from_numpy(coloured.normalized_coordinates()) - 0.5
    assert torch.allclose(coords.vertex_features(["coloured"])[0], expected, atol=1e-6)
    assert coords.architecture()["texture_init"] == "coordinates"
    with pytest.raises(ValueError, match="texture_init"):
        RePOSE({"coloured": coloured}, width=8, texture_init="rgb")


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
    assert out.mask_logits.shape == (1, *size) and out.target_mask is None  # soft mode: weights, no target mask
    hard = model(torch.rand(1, 3, *size, device=dev), ["blob"], init, K[None], mask="hard")
    assert hard.target_mask.dtype == torch.bool and hard.target_mask.shape == (1, *size)
    assert model.damping.raw.grad is not None and torch.isfinite(model.damping.raw.grad)


def test_refine_frames_runs_the_unet_once_per_frame_and_refines_crops(rwd):
    """Three objects in two 64x80 frames: one U-Net call on both frames; each object's result equals the
    per-object call on the same window of that frame's features with the window's intrinsics."""
    blob = ellipsoid_mesh(rings=8, segments=12)
    dev = torch.device(TEST_DEVICE)
    torch.manual_seed(0)
    model = RePOSE({"blob": blob}, channels=3, iterations=2, width=8).to(dev).eval()
    frames = torch.rand(2, 3, 64, 80, device=dev)
    K = G.pinhole_intrinsics(64, 80, 150.0).to(dev).expand(2, 3, 3).clone()
    K[1, 0, 2] += 7.0
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, 2, 3] = 0.5
    poses[:, 0, 3] = torch.tensor([-0.05, 0.06, 0.0])
    poses = poses.to(dev)
    calls = []
    run_unet = model._unet  # the U-Net or, in CUDA inference, its InferenceUNet copy

    def counted(images, *args, **kwargs):
        calls.append(tuple(images.shape))
        return run_unet(images, *args, **kwargs)

    model._unet = counted
    with torch.no_grad():
        out = model.refine_frames(frames, [0, 0, 1], ["blob"] * 3, poses, K, crop=32)
    assert calls == [(2, 3, 64, 80)]
    del model._unet
    assert out.feature_map.shape == (3, 32, 32, 3) and out.crop_offsets.shape == (3, 2)
    assert (out.crop_offsets >= 0).all() and (out.crop_offsets[:, 0] <= 80 - 32).all()
    with torch.no_grad():
        fmap, logits = model.features(frames)
        for b, f in enumerate([0, 0, 1]):
            x0, y0 = out.crop_offsets[b].tolist()
            assert torch.equal(out.feature_map[b], fmap[f, y0 : y0 + 32, x0 : x0 + 32])
            assert torch.allclose(out.crop_K[b], G.crop_intrinsics(K[f], torch.tensor([x0, y0], dtype=K.dtype,
                                                                                      device=dev)))
        single = model.refine_features(out.feature_map[2:], out.mask_logits[2:], ["blob"], poses[2:],
                                       out.crop_K[2:], None, None, "soft")
    assert torch.allclose(single.poses, out.poses[2:], atol=1e-6)
    with pytest.raises(ValueError, match="frame_index"):
        model.refine_frames(frames, [0, 2, 1], ["blob"] * 3, poses, K, crop=32)
    # validate=True with the indices on the device: decided by the device checks at the end of the call, with the
    # host checks' messages; a valid call reports no flags, as a checked refinement does
    with torch.no_grad():
        checked = model.refine_frames(frames, torch.tensor([0, 0, 1], device=dev), ["blob"] * 3, poses, K, crop=32)
        assert torch.equal(checked.poses, out.poses) and checked.refine.input_errors is None
        with pytest.raises(ValueError, match=r"frame_index: indices must lie in \[0, 2\), got \[0, 2, 1\]"):
            model.refine_frames(frames, torch.tensor([0, 2, 1], device=dev), ["blob"] * 3, poses, K, crop=32)
        nan_pose = poses.clone()
        nan_pose[1, 1, 3] = float("nan")
        with pytest.raises(ValueError, match="poses_init"):
            model.refine_frames(frames, torch.tensor([0, 0, 1], device=dev), ["blob"] * 3, nan_pose, K, crop=32)
    with pytest.raises(ValueError, match="crop"):
        model.refine_frames(frames, [0, 0, 1], ["blob"] * 3, poses, K, crop=128)
    # without host synchronisation: the same poses on valid inputs; a frame index out of range, or a NaN pose,
    # flags that object alone, which keeps its initial pose, and check_inputs() names it
    index_d = torch.tensor([0, 0, 1], device=dev)
    with torch.no_grad():
        quiet = model.refine_frames(frames, index_d, ["blob"] * 3, poses, K, crop=32, validate="device")
        assert torch.equal(quiet.poses, out.poses) and quiet.refine.input_errors.tolist() == [0, 0, 0]
        bad_poses = poses.clone()
        bad_poses[0, 0, 3] = float("nan")
        flagged = model.refine_frames(frames, torch.tensor([0, 2, 1], device=dev), ["blob"] * 3, bad_poses, K,
                                      crop=32, validate="device")
    assert flagged.refine.input_errors.tolist() == [1, 32, 0]
    assert torch.equal(flagged.poses[1], poses[1]) and torch.allclose(flagged.poses[2], out.poses[2], atol=1e-6)
    with pytest.raises(ValueError, match=r"poses_init\[0\].*\(2 objects"):
        flagged.refine.check_inputs()
    with torch.no_grad():  # unchecked: an index out of range is clamped, never read out of bounds
        assert torch.isfinite(model.refine_frames(frames, [0, 5, 1], ["blob"] * 3, poses, K, crop=32,
                                                  validate=False).poses).all()
    with pytest.raises(ValueError, match="fmap"):  # a feature map of another width than the model's d
        model.refine_features(out.feature_map[2:, ..., :2], out.mask_logits[2:], ["blob"], poses[2:], out.crop_K[2:])
    with pytest.raises(ValueError, match="mask_logits"):
        model.refine_features(out.feature_map[2:], out.mask_logits[2:, :16], ["blob"], poses[2:], out.crop_K[2:])
    with pytest.raises(ValueError, match="unknown object"):
        model.refine_features(out.feature_map[2:], out.mask_logits[2:], ["cube"], poses[2:], out.crop_K[2:])
    model.set_refine_options(region="mask_ring")
    assert model.lm_options.region == "mask_ring" and model.lm_options.iterations == 2 and not model._refiners
    with pytest.raises(ValueError, match="region"):
        model.set_refine_options(region="ring")
    with pytest.raises(ValueError, match="iterations"):
        model.set_refine_options(iterations=3)


def test_inference_textures_are_reused_until_the_weights_change():
    model = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8)
    with torch.no_grad():
        first = model.vertex_features(["blob", "blob"])
        again = model.vertex_features(["blob"])
        lm_first = model.lm_textures(["blob", "blob"], first)
        lm_again = model.lm_textures(["blob"], again)
    assert first[0] is first[1] is again[0]  # computed once
    # the LM's shifted textures too: the same tensors, so that the refiner keeps them in its buffer
    assert lm_first[0] is lm_first[1] is lm_again[0]
    assert torch.equal(lm_first[0], first[0] + OBJECT_LEVEL)
    with_grad = model.lm_textures(["blob"], [first[0].clone().requires_grad_(True)])[0]
    assert with_grad.requires_grad and with_grad is not lm_first[0]  # with autograd: computed from the input
    opt = torch.optim.SGD(model.textures.parameters(), lr=0.1)
    model.vertex_features(["blob"])[0].sum().backward()  # with autograd: computed afresh, differentiable
    opt.step()
    with torch.no_grad():
        moved = model.vertex_features(["blob"])[0]
        lm_moved = model.lm_textures(["blob"], [moved])[0]
    assert moved is not first[0] and (moved - first[0]).abs().max() > 1e-4  # the step is seen
    assert lm_moved is not lm_first[0] and torch.equal(lm_moved, moved + OBJECT_LEVEL)
    model.load_state_dict(RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8).state_dict())
    with torch.no_grad():
        loaded = model.vertex_features(["blob"])[0]
    assert torch.allclose(loaded, first[0]) and loaded is not moved


def _randomised_batch_norms(unet, gen):
    for m in unet.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.3)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) * 1.5 + 0.5)
            with torch.no_grad():
                m.weight.copy_(1 + 0.2 * torch.randn(m.num_features, generator=gen))
                m.bias.copy_(0.2 * torch.randn(m.num_features, generator=gen))


@pytest.mark.parametrize("width,decoder_width,channels", [(8, 8, 3), (16, 32, 5)])
def test_inference_unet_gives_the_eval_unet_outputs(width, decoder_width, channels):
    """InferenceUNet (batch norms folded with their running statistics, the heads merged, the last level's input
    padded with zero channels) computes the eval-mode U-Net's outputs, in float32 to float rounding."""
    from repose_warp.models.unet import InferenceUNet

    gen = torch.Generator().manual_seed(3)
    unet = UNet(channels, width=width, decoder_width=decoder_width)
    with torch.no_grad():
        _randomised_batch_norms(unet, gen)
    unet.eval()
    fused = InferenceUNet(unet)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert fused.up1[0].in_channels % 8 == 0 and fused.heads.out_channels == channels + 1
    images = torch.rand(2, 3, 40, 56, generator=gen)
    with torch.no_grad():
        want, got = unet(images), fused(images)
    for w, g in zip(want, got):
        assert w.shape == g.shape and g.dtype == torch.float32 and g.is_contiguous()
        assert (w - g).abs().max() < 1e-5 * (1 + w.abs().max()), (w - g).abs().max()
    assert want[0].abs().max() > 1e-2 and want[1].abs().max() > 1e-2  # not a trivially zero case
    with pytest.raises(ValueError, match="multiples of 8"):
        fused(torch.rand(1, 3, 41, 56))
    # weights stored in bf16 for calls under bf16 autocast: the values autocast would have cast them to
    stored = InferenceUNet(unet, torch.bfloat16)
    assert stored.heads.weight.dtype == torch.bfloat16 and stored.mean.dtype == torch.float32
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        cast, kept = fused(images), stored(images)
    for c, k in zip(cast, kept):
        assert k.dtype == torch.float32 and torch.equal(c, k)


def test_inference_unet_copy_follows_the_weights():
    """RePOSE's inference copy of the U-Net is kept while the weights stay, and made again after an optimiser
    step, a load or a training-mode forward (batch-norm statistics), so that it always computes the U-Net."""
    model = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8)
    images = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(4))

    def agrees(copy):
        model.eval()
        with torch.no_grad():
            want, got = model.unet(images), copy(images)
        return all((w - g).abs().max() < 1e-5 * (1 + w.abs().max()) for w, g in zip(want, got))

    first = model._inference_copy()
    assert model._inference_copy() is first and agrees(first)
    opt = torch.optim.SGD(model.unet.parameters(), lr=0.05)
    model.train()
    model.unet(images)[0].mean().backward()  # a training forward also moves the batch-norm statistics
    opt.step()
    stepped = model._inference_copy()
    assert stepped is not first and agrees(stepped) and not agrees(first)
    model.load_state_dict(RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8).state_dict())
    loaded = model._inference_copy()
    assert loaded is not stepped and agrees(loaded)


def test_inference_damping_follows_its_weight():
    """Without autograd the model's damping is one tensor from call to call, computed again after an optimiser
    step, a load or an in-place change of the tensor given out; with autograd it is computed on every call."""
    model = RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8)
    with torch.no_grad():
        first = model._damping(3)
        assert model._damping(3) is first and torch.equal(first, model.damping(3))
        assert model._damping(2).shape == (2,)
    opt = torch.optim.SGD(model.damping.parameters(), lr=0.5)
    model.damping(1).sum().backward()
    opt.step()
    with torch.no_grad():
        stepped = model._damping(3)
        assert torch.equal(stepped, model.damping(3)) and not torch.equal(stepped, first)
    model.load_state_dict(RePOSE({"blob": ellipsoid_mesh(rings=6, segments=8)}, width=8).state_dict())
    with torch.no_grad():
        loaded = model._damping(3)
        assert torch.equal(loaded, first)
        base = loaded._base if loaded._base is not None else loaded
        base.mul_(2.0)  # the tensor given out, changed in place: not handed out again
        assert torch.equal(model._damping(3), first)
    grad = model._damping(3)
    assert grad.requires_grad and grad is not model._damping(3)


def test_lm_target_follows_the_mask_mode():
    g = torch.Generator().manual_seed(0)
    fmap, logits = torch.randn(2, 5, 6, 3, generator=g), torch.randn(2, 5, 6, generator=g)
    target, lm_mask = RePOSE.lm_target(fmap, logits)  # soft: features + 1, weighed by the mask head
    torch.testing.assert_close(target, (fmap + 1.0) * torch.sigmoid(logits)[..., None])
    assert lm_mask is None
    target, lm_mask = RePOSE.lm_target(fmap, logits, mask="hard")
    torch.testing.assert_close(target, fmap + 1.0)
    assert torch.equal(lm_mask, logits > 0)
    given = torch.rand(2, 5, 6, generator=g) > 0.5  # a given mask replaces the mask head's in both modes
    target, _ = RePOSE.lm_target(fmap, logits, given)
    torch.testing.assert_close(target, (fmap + 1.0) * given[..., None].float())
    assert torch.equal(RePOSE.lm_target(fmap, logits, given, "hard")[1], given)
    target, lm_mask = RePOSE.lm_target(fmap, logits, mask="none")
    torch.testing.assert_close(target, fmap + 1.0)
    assert lm_mask is None
    with pytest.raises(ValueError, match="mask"):
        RePOSE.lm_target(fmap, logits, mask="soft_hard")


def _benchmark_module(name: str):
    """The script ``benchmarks/<name>.py`` imported as a module (the benchmarks are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _error_decomposition_module():
    return _benchmark_module("error_decomposition")


def _two_blobs():
    """(mesh, model, image size, K (2,3,3), true poses (2,4,4), the model's two textures) of two posed blobs."""
    blob = ellipsoid_mesh()
    model = RePOSE({"blob": blob}, width=8, texture_init="coordinates").eval()
    size = (64, 64)
    K = G.pinhole_intrinsics(*size, 500.0)[None].repeat(2, 1, 1)
    truth = torch.eye(4)[None].repeat(2, 1, 1)
    truth[:, :3, 3] = torch.tensor([[0.004, -0.003, 0.6], [-0.002, 0.002, 0.7]])
    truth[1, :3, :3] = G.so3_exp(torch.tensor([0.3, -0.2, 0.1]))
    feats = [f.detach() for f in model.vertex_features(["blob", "blob"])]
    return blob, model, size, K, truth, feats


def test_truth_drift_stays_at_the_truth_on_perfect_features_and_follows_shifted_ones():
    """benchmarks/error_decomposition.py --from-truth: started at the truth on the model's own texture rendered
    there (a perfect U-Net), the LM stays; on features rendered 3% farther away, it moves towards them."""
    from types import SimpleNamespace

    module = _error_decomposition_module()
    blob, model, size, K, truth, feats = _two_blobs()
    for change in (0.0, 0.03):
        seen = truth.clone()
        seen[:, :3, 3] *= 1 + change
        rendered = rw.render([blob, blob], feats, seen, K, size)
        logits = torch.where(rendered.face_id >= 0, 20.0, -20.0).float()
        out = SimpleNamespace(feature_map=rendered.features, mask_logits=logits)
        with torch.no_grad():
            lm_poses, poses = module.truth_drift(model, out, ["blob", "blob"], K, truth)
        moved = lm_poses[:, 2, 3] / truth[:, 2, 3] - 1
        if change == 0.0:
            torch.testing.assert_close(lm_poses, truth, atol=2e-4, rtol=0)
        else:  # nearly all the way to the features' depth within the model's 5 iterations
            assert bool((moved > 0.8 * change).all()), moved
        assert poses.shape == (2, 4, 4) and bool(torch.isfinite(poses).all())


def test_depth_scan_finds_the_true_depth_on_perfect_features():
    """benchmarks/error_decomposition.py --depth-scan: on the model's own texture rendered at the truth (a perfect
    U-Net) and the true silhouette as the mask, the scan's minimum is the depth change back to the truth."""
    from types import SimpleNamespace

    module = _error_decomposition_module()
    blob, model, size, K, truth, feats = _two_blobs()
    rendered = rw.render([blob, blob], feats, truth, K, size)
    logits = torch.where(rendered.face_id >= 0, 20.0, -20.0).float()
    out = SimpleNamespace(feature_map=rendered.features, mask_logits=logits, vertex_features=feats)
    for change in (0.03, -0.021):
        moved = truth.double().clone()
        moved[:, :3, 3] *= 1 + change
        found = module.depth_scan_minima(model, out, ["blob", "blob"], K, moved)
        step = float(module.DEPTH_SCAN[1] - module.DEPTH_SCAN[0])
        torch.testing.assert_close(found, torch.full((2,), 1 / (1 + change) - 1, dtype=torch.float64),
                                   atol=step / 2 + 1e-9, rtol=0)


def test_lmo_breakdown_cases_change_only_the_named_part_of_each_preset():
    """benchmarks/lmo_breakdown.py: each case is ``lm`` or ``lmo`` with exactly the change its name says."""
    from repose_warp.data.synthetic import PRESETS

    cases = _benchmark_module("lmo_breakdown").cases()
    lm, lmo = PRESETS["lm"], PRESETS["lmo"]
    assert cases["lmo"] == lmo
    core_lm_occ, core_lmo_occ = cases["lmo core, lm occlusion"], cases["lmo core, lmo occlusion"]
    assert core_lmo_occ.outliers == 0.0 and core_lmo_occ.occlusion == lmo.occlusion
    assert core_lm_occ.outliers == 0.0 and core_lm_occ.occlusion == lm.occlusion
    for core in (core_lm_occ, core_lmo_occ):  # the error core is lmo's
        assert (core.rot_median_deg, core.trans_median, core.sigma) == (lmo.rot_median_deg, lmo.trans_median,
                                                                         lmo.sigma)
    lm_errors = cases["lm errors, lmo occlusion"]
    assert lm_errors.occlusion == lmo.occlusion and lm_errors.outliers == lm.outliers
    assert (lm_errors.rot_median_deg, lm_errors.trans_median) == (lm.rot_median_deg, lm.trans_median)


def test_lmo_breakdown_splits_the_lmo_samples_into_core_and_gross_errors():
    """The split of the ``lmo`` case covers every sample once, and its accuracies are those of the whole set's
    parts (weighted by their sizes)."""
    module = _benchmark_module("lmo_breakdown")
    model = RePOSE({"blob": ellipsoid_mesh()}, width=8, texture_init="coordinates").eval()
    out = module.breakdown(model, ["blob"], samples=8, seed=1, crop=64, image_scale=0.5, batch_size=4)
    assert set(out) == set(module.cases()) | {"lmo, core", "lmo, gross"}
    whole, core, gross = out["lmo"], out["lmo, core"], out["lmo, gross"]
    assert whole["samples"] == 8 and core["samples"] + gross["samples"] == 8
    for key in ("initial", "refined"):
        parts = sum(p[key] * p["samples"] for p in (core, gross) if p["samples"])
        assert abs(parts - whole[key] * 8) < 1e-9
    for v in out.values():
        if v["samples"]:
            assert 0.0 <= v["initial"] <= 1.0 and 0.0 <= v["refined"] <= 1.0
        else:
            assert v["initial"] is None and v["refined"] is None


def test_inference_uses_a_refiner_without_the_tape_and_refines_as_the_taped_one():
    """Without autograd the model refines with a Refiner without the tape's buffers (side streams on CUDA,
    textures kept between calls); with autograd with a differentiable one. Both move perturbed poses towards the
    truth on perfect features, to the same poses."""
    blob, model, size, K, truth, feats = _two_blobs()
    model.iterations = 3
    fmap = rw.render([blob, blob], feats, truth, K, size).features
    logits = torch.zeros(fmap.shape[:3])
    init = G.perturb_poses(truth, 3.0, 0.005, generator=torch.Generator().manual_seed(6))
    names = ["blob", "blob"]
    with torch.no_grad():
        inference = model.refine_features(fmap, logits, names, init, K, mask="none")
        again = model.refine_features(fmap, logits, names, init, K, mask="none")
    taped = model.refine_features(fmap, logits, names, init, K, mask="none")
    refiners = list(model._refiners.values())
    assert sorted(r.differentiable for r in refiners) == [False, True]
    assert refiners[0].batch is refiners[1].batch  # one packed copy of the meshes for both
    plain = next(r for r in refiners if not r.differentiable)
    assert plain._held_textures is not None  # the second call kept the textures of the first
    assert taped.lm_poses.requires_grad
    err0 = (init[:, :3, 3] - truth[:, :3, 3]).norm(dim=1)
    err = (inference.lm_poses[:, :3, 3] - truth[:, :3, 3]).norm(dim=1)
    assert (err < 0.5 * err0).all(), (err0, err)
    assert torch.allclose(inference.lm_poses, taped.lm_poses.detach(), atol=1e-5)
    assert torch.allclose(again.lm_poses, inference.lm_poses, atol=1e-5)
