"""frame_windows (two Warp kernels) against the torch functions it stands in for: window_offsets,
gather_windows, crop_intrinsics and RePOSE.lm_target, in every mask mode, and on inputs at the edges (objects off
the frame, behind the camera, NaN poses, frame indices out of range)."""

import pytest
import torch

from repose_warp import geometry as G
from repose_warp.kernels.validate import BAD_FRAME_INDEX
from repose_warp.models.repose import OBJECT_LEVEL, RePOSE
from repose_warp.windows import frame_windows

from conftest import TEST_DEVICE

F, H, W, D = 3, 48, 64, 3


def scene(dev, B=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    # channels-last views of (F, D, H, W) storage: frame_windows reads strided features as they are
    features = torch.randn(F, D, H, W, generator=gen).permute(0, 2, 3, 1).to(dev)
    logits = (3 * torch.randn(F, H, W, generator=gen)).to(dev)
    target_mask = (torch.rand(F, H, W, generator=gen) > 0.5).to(dev)
    index = torch.randint(0, F, (B,), generator=gen)
    poses = G.sample_look_at_poses(B, gen, lateral=0.3).float()
    K = G.pinhole_intrinsics(H, W, 60.0).expand(F, 3, 3).clone()
    K[:, 0, 2] += torch.tensor([0.0, 5.0, -4.0])
    K[:, 1, 1] += torch.tensor([0.0, 3.0, 9.0])
    return features, logits, target_mask, index.to(dev), poses.to(dev), K.to(dev)


def reference(features, logits, target_mask, index, poses, K, window, mask):
    """The torch path of RePOSE.refine_frames before frame_windows."""
    F_ = features.shape[0]
    bad = (index < 0) | (index >= F_)
    index = index.clamp(0, F_ - 1)
    Kb = K[index]
    offset = G.window_offsets(poses, Kb, window, features.shape[1], features.shape[2])
    fw, lw = (G.gather_windows(t, index, offset, window) for t in (features, logits))
    mw = G.gather_windows(target_mask, index, offset, window) if target_mask is not None else None
    target, lm_mask = RePOSE.lm_target(fw, lw, mw, mask)
    return index, bad, offset, G.crop_intrinsics(Kb, offset.to(Kb.dtype)), fw, lw, target, lm_mask


def assert_windows_equal(out, ref):
    index, bad, offset, K, fw, lw, target, lm_mask = ref
    assert torch.equal(out.index, index) and torch.equal(out.bad_index, bad)
    assert out.flags.dtype == torch.int32 and torch.equal(out.flags != 0, bad)
    assert torch.equal(out.offset, offset), (out.offset, offset)
    assert torch.equal(out.K, K)
    assert torch.equal(out.features, fw) and torch.equal(out.mask_logits, lw)
    # the sigmoid rounds differently in Warp and torch (a few ulp); the rest is exact
    assert torch.allclose(out.target, target, rtol=1e-6, atol=1e-6)
    assert (lm_mask is None) == (out.lm_mask is None)
    if lm_mask is not None:
        assert torch.equal(out.lm_mask, lm_mask)


@pytest.mark.parametrize("mask", ["soft", "hard", "none"])
@pytest.mark.parametrize("with_target_mask", [False, True])
def test_frame_windows_equal_the_torch_windows(mask, with_target_mask):
    dev = torch.device(TEST_DEVICE)
    features, logits, target_mask, index, poses, K = scene(dev)
    target_mask = target_mask if with_target_mask else None
    for window in (1, 20, 48):  # 48: as tall as the frame, so y0 is always 0
        out = frame_windows(features, logits, index, poses, K, window, target_mask, mask, OBJECT_LEVEL)
        assert out.features.shape == (7, window, window, D) and out.target.shape == out.features.shape
        assert_windows_equal(out, reference(features, logits, target_mask, index, poses, K, window, mask))
    if mask == "soft" and not with_target_mask:  # the weight is the sigmoid: target differs from features + 1
        assert not torch.allclose(out.target, out.features + OBJECT_LEVEL)


def test_frame_windows_at_the_edges():
    """Objects far off every side of the frame, behind the camera, at the camera's centre (depth 0), with a NaN
    or an infinite translation, and frame indices below and beyond the frames: the windows stay inside the
    frames, the indices are clamped and flagged, all as the torch path does."""
    dev = torch.device(TEST_DEVICE)
    features, logits, target_mask, _, _, K = scene(dev)
    rows = [(0.0, 0.0, 0.5), (5.0, 0.0, 0.5), (-5.0, 0.0, 0.5), (0.0, 5.0, 0.5), (0.0, -5.0, 0.5),
            (0.1, 0.05, -0.5), (0.0, 0.0, 0.0), (float("nan"), 0.0, 0.5), (float("inf"), 0.0, 0.5),
            (0.0, -float("inf"), 0.5)]
    B = len(rows)
    poses = torch.eye(4).repeat(B, 1, 1)
    poses[:, :3, 3] = torch.tensor(rows)
    poses = poses.to(dev)
    index = torch.tensor([0, 1, 2, -1, 3, 7, 0, 1, 2, -4], device=dev)
    out = frame_windows(features, logits, index, poses, K, 24, target_mask, "soft", OBJECT_LEVEL)
    assert_windows_equal(out, reference(features, logits, target_mask, index, poses, K, 24, "soft"))
    assert out.bad_index.tolist() == [False, False, False, True, True, True, False, False, False, True]
    assert torch.equal(out.flags, out.bad_index.to(torch.int32) * BAD_FRAME_INDEX)
    assert (out.offset[:, 0] >= 0).all() and (out.offset[:, 0] <= W - 24).all()
    assert (out.offset[:, 1] >= 0).all() and (out.offset[:, 1] <= H - 24).all()
    assert out.offset[1, 0] == W - 24 and out.offset[2, 0] == 0 and out.offset[3, 1] == H - 24


def test_frame_windows_rejects_bad_arguments():
    dev = torch.device(TEST_DEVICE)
    features, logits, target_mask, index, poses, K = scene(dev)
    with pytest.raises(ValueError, match="mask"):
        frame_windows(features, logits, index, poses, K, 16, mask="soft-ish")
    with pytest.raises(ValueError, match="window"):
        frame_windows(features, logits, index, poses, K, 49)
    with pytest.raises(ValueError, match="window"):
        frame_windows(features, logits, index, poses, K, 0)
    with pytest.raises(ValueError, match="features"):
        frame_windows(features.double(), logits, index, poses, K, 16)
    with pytest.raises(ValueError, match="mask_logits"):
        frame_windows(features, logits[:2], index, poses, K, 16)
    with pytest.raises(ValueError, match="K"):
        frame_windows(features, logits, index, poses, K[:2], 16)
    with pytest.raises(ValueError, match="poses"):
        frame_windows(features, logits, index, poses[:3], K, 16)
    with pytest.raises(ValueError, match="frame_index"):
        frame_windows(features, logits, index.int(), poses, K, 16)
    with pytest.raises(ValueError, match="target_mask"):
        frame_windows(features, logits, index, poses, K, 16, target_mask.float())
