"""Synthetic data: determinism, crops, and the calibration of the initial-pose presets."""

import torch

from repose_warp import geometry as G
from repose_warp import metrics as M
from repose_warp.data.linemod import linemod_meshes
from repose_warp.data.synthetic import PRESETS, SyntheticGenerator, perturb_with_preset

from conftest import LINEMOD, TEST_DEVICE, linemod_path


def test_presets_match_pvnet_initial_accuracy():
    linemod_path(1)
    meshes, _ = linemod_meshes(LINEMOD, ["ape", "cat", "duck"])
    gen = torch.Generator().manual_seed(123)  # held-out draws, not the training seed
    for preset, target in (("lm", 0.863), ("lmo", 0.408)):
        accs = []
        for m in meshes.values():
            pts = torch.tensor(m.vertices, dtype=torch.float64)
            gt = torch.eye(4, dtype=torch.float64).repeat(1500, 1, 1)
            gt[:, 2, 3] = 0.9
            init = perturb_with_preset(gt, m.diameter, preset, gen)
            accs.append(float(M.accuracy(M.add(init, gt, pts), m.diameter)))
        acc = sum(accs) / len(accs)
        assert abs(acc - target) < 0.04, f"{preset}: initial ADD@0.1d {acc:.3f}, PVNet {target}"
    rot = G.rotation_error_deg(init[:, :3, :3], gt[:, :3, :3])
    assert 3.0 < float(rot.median()) < 7.0  # lmo rotation errors are several degrees


def test_generator_is_deterministic_and_crops_follow_the_initial_pose():
    linemod_path(1), linemod_path(10)
    meshes, sym = linemod_meshes(LINEMOD, ["ape", "eggbox"])
    gen = SyntheticGenerator(meshes, "lm", symmetric=sym, crop=128, seed=3, device=TEST_DEVICE)
    a, b = gen.batch(5, 4), gen.batch(5, 4)
    assert torch.equal(a.images, b.images) and a.names == b.names
    assert not torch.equal(a.images, gen.batch(6, 4).images)
    assert a.images.shape == (4, 3, 128, 128) and 0 <= float(a.images.min()) and float(a.images.max()) <= 1
    a = type(a)(**{k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in a.__dict__.items()})
    centre = G.project_points(torch.zeros(4, 1, 3), a.poses_init, a.K)[:, 0]
    assert (centre - 64).abs().max() <= 1.0  # crop centred on the initial pose's projection
    assert (a.masks.sum((1, 2)) > 50).all()
    assert a.symmetric.tolist() == [n == "eggbox" for n in a.names]
    assert set(PRESETS) == {"lm", "lmo"}


def test_image_scale_shrinks_the_camera():
    linemod_path(1)
    meshes, _ = linemod_meshes(LINEMOD, ["ape"])
    full = SyntheticGenerator(meshes, "lm", crop=128, seed=4, device=TEST_DEVICE).batch(0, 3)
    half = SyntheticGenerator(meshes, "lm", crop=128, seed=4, device=TEST_DEVICE, image_scale=0.5).batch(0, 3)
    assert torch.allclose(half.K[:, 0, 0].cpu(), 0.5 * full.K[:, 0, 0].cpu())
    ratio = float(half.masks.sum()) / float(full.masks.sum())
    assert 0.15 < ratio < 0.35  # areas scale with the square of the focal length (occluders aside)


def test_upload_keeps_every_value_and_dtype():
    """The generator's one-transfer upload: on the CPU the same tensors; names, shapes, dtypes and values kept,
    host values passed through (on a GPU the same, through one pinned copy per dtype: REPOSE_WARP_TEST_DEVICE)."""
    from repose_warp.data.synthetic import upload

    gen = torch.Generator().manual_seed(0)
    draws = {"a": torch.rand(3, 4, generator=gen), "b": torch.randint(5, (7,), generator=gen),
             "c": torch.rand(2, generator=gen) > 0.5, "d": torch.rand(2, 1, 1, 1, generator=gen),
             "bg_rows": torch.tensor([0, 2]), "bg_rows_host": [0, 2], "bg_crops": ("host", 1)}
    out = upload(draws, torch.device(TEST_DEVICE))
    assert out["bg_crops"] == ("host", 1) and out["bg_rows_host"] == [0, 2]
    for name, t in draws.items():
        if isinstance(t, torch.Tensor):
            assert out[name].dtype == t.dtype and out[name].shape == t.shape
            assert out[name].device.type == torch.device(TEST_DEVICE).type
            assert torch.equal(out[name].cpu(), t)
