"""Synthetic data: determinism, crops, and the calibration of the initial-pose presets."""

import pytest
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


def _per_sample_views(names, seed: int, index: int, size: int):
    """The generator's first draws, one sample at a time (the reference for its batched poses): an object name,
    then distance, azimuth, elevation and roll, then a shift across the view, each pose built by look_at_pose."""
    import math

    gen = torch.Generator().manual_seed(seed * 1_000_003 + index)
    chosen = [names[int(torch.randint(len(names), (1,), generator=gen))] for _ in range(size)]
    poses = []
    for _ in range(size):
        z = 0.6 + 0.6 * torch.rand(1, generator=gen).item()
        az = 2 * math.pi * torch.rand(1, generator=gen).item()
        el = math.radians(10 + 75 * torch.rand(1, generator=gen).item())
        T = G.look_at_pose([z * math.cos(el) * math.cos(az), z * math.cos(el) * math.sin(az), z * math.sin(el)],
                           up=(0.0, 0.0, 1.0), dtype=torch.float64)
        roll = G.so3_exp(torch.tensor([0.0, 0.0, (torch.rand(1, generator=gen).item() - 0.5) * math.pi / 2],
                                      dtype=torch.float64))
        T[:3, :3], T[:3, 3] = roll @ T[:3, :3], roll @ T[:3, 3]
        T[:2, 3] += (torch.rand(2, generator=gen, dtype=torch.float64) - 0.5) * 0.3 * z
        poses.append(T)
    return chosen, torch.stack(poses)


def test_batched_views_are_the_per_sample_draws():
    """The generator draws a batch's views in one pass (a few host operations instead of ~100 per sample); its
    names and ground-truth poses are those of the per-sample draws, for several batch sizes, so the training and
    held-out sets are the samples they were."""
    linemod_path(1), linemod_path(5), linemod_path(9)
    meshes, _ = linemod_meshes(LINEMOD, ["ape", "cat", "duck"])
    gen = SyntheticGenerator(meshes, "lmo", crop=64, seed=5000, image_scale=0.25, device=TEST_DEVICE)
    for index, size in ((0, 1), (3, 5), (8, 16), (2, 33)):
        batch = gen.batch(index, size)
        names, poses = _per_sample_views(gen.names, 5000, index, size)
        assert batch.names == names
        assert torch.allclose(batch.poses_gt.cpu().double(), poses, rtol=0, atol=1e-7)  # float32 of the same pose


def test_viewpoint_poses_look_at_the_origin_upright():
    """Each pose of viewpoint_poses equals look_at_pose then the roll and the shift, the straight-down view
    (where +z up is the viewing direction) included."""
    from repose_warp.data.synthetic import viewpoint_poses

    eyes = torch.tensor([[0.3, -0.4, 0.5], [0.0, 0.0, 0.9], [-0.7, 0.1, 0.05]], dtype=torch.float64)
    rolls = torch.tensor([0.2, -0.6, 0.0], dtype=torch.float64)
    shifts = torch.tensor([[0.01, -0.02], [0.0, 0.03], [-0.05, 0.0]], dtype=torch.float64)
    T = viewpoint_poses(eyes, rolls, shifts)
    for b in range(3):
        ref = G.look_at_pose(eyes[b].tolist(), dtype=torch.float64)
        roll = G.so3_exp(torch.tensor([0.0, 0.0, float(rolls[b])], dtype=torch.float64))
        ref[:3, :3], ref[:3, 3] = roll @ ref[:3, :3], roll @ ref[:3, 3]
        ref[:2, 3] += shifts[b]
        assert torch.allclose(T[b], ref, atol=1e-12), b
        # the object's origin lies on the optical axis before the shift
        assert torch.allclose(T[b, :2, 3] - shifts[b], torch.zeros(2, dtype=torch.float64), atol=1e-12)


def test_background_crops_are_slices_of_their_frames():
    """Real-frame backgrounds: each crop (one gather for the whole batch) is its frame's slice at its corner,
    its last row and column repeated where the frame is smaller than the crop; frames of different sizes."""
    import numpy as np

    from repose_warp.data.synthetic import upload

    linemod_path(1)
    meshes, _ = linemod_meshes(LINEMOD, ["ape"])
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (40, 90, 3), dtype=np.uint8), rng.integers(0, 256, (70, 50, 3), dtype=np.uint8)]
    S = 64
    gen = SyntheticGenerator(meshes, "lm", frames, crop=S, seed=1, device=TEST_DEVICE)
    draws = gen._draw_backgrounds(24, torch.Generator().manual_seed(9))
    rows = draws["bg_rows_host"]
    assert len(rows) > 3 and set(draws["bg_source"].tolist()) == {0, 1}
    images = gen._backgrounds(upload(draws, torch.device(TEST_DEVICE))).cpu()
    for k, b in enumerate(rows):
        frame = torch.from_numpy(frames[int(draws["bg_source"][k])]).permute(2, 0, 1).float()[None] / 255
        y, x = int(draws["bg_y"][k, 0]), int(draws["bg_x"][k, 0])
        assert 0 <= y <= max(frame.shape[2] - S, 0) and 0 <= x <= max(frame.shape[3] - S, 0)
        piece = frame[:, :, y: y + S, x: x + S]
        ref = torch.nn.functional.pad(piece, (0, S - piece.shape[3], 0, S - piece.shape[2]), mode="replicate")
        # (a GPU's division by 255 may round differently from the CPU's)
        assert torch.allclose(images[b], ref[0].permute(1, 2, 0), rtol=0, atol=1e-6), b


def test_backgrounds_must_be_rgb_uint8_images():
    import numpy as np
    import pytest

    linemod_path(1)
    meshes, _ = linemod_meshes(LINEMOD, ["ape"])
    for bad in (np.zeros((40, 50), np.uint8), np.zeros((40, 50, 4), np.uint8), np.zeros((40, 50, 3), np.float32),
                np.zeros((0, 50, 3), np.uint8)):
        with pytest.raises(ValueError, match=r"backgrounds\[1\]: expected an \(H, W, 3\) uint8"):
            SyntheticGenerator(meshes, "lm", [np.zeros((40, 50, 3), np.uint8), bad], crop=32)


def test_prefetched_batches_equal_the_generators_and_errors_reach_the_caller():
    """BatchPrefetcher (the training loop's batches, made ahead by a worker thread; here forced on the test device):
    the same batches as the generator's in line, asked for in order only; a failing batch raises in the caller;
    close() stops the worker."""
    from repose_warp.training.prefetch import BatchPrefetcher

    linemod_path(1)
    meshes, sym = linemod_meshes(LINEMOD, ["ape"])
    gen = SyntheticGenerator(meshes, "lm", symmetric=sym, crop=64, seed=9, device=TEST_DEVICE)
    with BatchPrefetcher(gen, 2, start=3, depth=2, threaded=True) as batches:
        for index in (3, 4, 5):
            got, want = batches.get(index), gen.batch(index, 2)
            assert got.names == want.names
            for name in ("images", "poses_gt", "poses_init", "K", "masks"):
                assert torch.equal(getattr(got, name), getattr(want, name)), name
        with pytest.raises(ValueError, match="asked for batch 9, the next one is 6"):
            batches.get(9)
        thread = batches._thread
    assert not thread.is_alive()

    class Failing:
        device = torch.device(TEST_DEVICE)

        def batch(self, index, size):
            if index == 1:
                raise RuntimeError("no batch 1")
            return gen.batch(index, size)

    with BatchPrefetcher(Failing(), 2, threaded=True) as batches:
        assert batches.get(0).images.shape == (2, 3, 64, 64)
        with pytest.raises(RuntimeError, match="no batch 1"):
            batches.get(1)


class _FailsAtBatchOne(SyntheticGenerator):
    """A generator whose batch 1 raises (module level: a worker process unpickles it by name)."""

    def batch(self, index, size):
        if index == 1:
            raise RuntimeError("no batch 1")
        return super().batch(index, size)


def test_batches_made_by_a_worker_process_equal_the_generators_and_errors_reach_the_caller():
    """ProcessBatchPrefetcher (repose-warp train --prefetch-process; on the test device): the same batches as the
    generator's in line, through its shared slots (more batches than slots, so slots are reused); asked for in
    order only; a failing batch raises in the caller with the worker's traceback; close() ends the worker."""
    from repose_warp.training.prefetch import ProcessBatchPrefetcher, make_prefetcher

    linemod_path(1)
    meshes, sym = linemod_meshes(LINEMOD, ["ape"])
    gen = SyntheticGenerator(meshes, "lm", symmetric=sym, crop=64, seed=9, device=TEST_DEVICE)
    with make_prefetcher(gen, 2, start=3, mode="process") as batches:
        assert isinstance(batches, ProcessBatchPrefetcher)
        for index in (3, 4, 5, 6):
            got, want = batches.get(index), gen.batch(index, 2)
            assert got.names == want.names and got.symmetric_names == want.symmetric_names
            for name in ("images", "poses_gt", "poses_init", "K", "masks", "diameters", "symmetric"):
                assert torch.equal(getattr(got, name), getattr(want, name)), name
        with pytest.raises(ValueError, match="asked for batch 9, the next one is 7"):
            batches.get(9)
        process = batches._process
    assert not process.is_alive() and process.exitcode == 0
    failing = _FailsAtBatchOne(meshes, "lm", symmetric=sym, crop=64, seed=9, device=TEST_DEVICE)
    with ProcessBatchPrefetcher(failing, 2) as batches:
        assert batches.get(0).images.shape == (2, 3, 64, 64)
        with pytest.raises(RuntimeError, match=r"failed on batch 1:(.|\n)*RuntimeError: no batch 1"):
            batches.get(1)
    with pytest.raises(ValueError, match="prefetch: expected one of"):
        make_prefetcher(gen, 2, mode="fork")


def test_balanced_batches_cycle_through_the_objects_in_one_order():
    """SyntheticGenerator(balanced=True) (repose-warp train --balanced-batches): every batch holds the sorted objects
    in turn, the same layout for every index, while the viewpoints are those of the unbalanced stream (its draws
    are made in the same order); the batches are still a function of the index."""
    linemod_path(1), linemod_path(5)
    meshes, sym = linemod_meshes(LINEMOD, ["cat", "ape"])
    plain = SyntheticGenerator(meshes, "lm", symmetric=sym, crop=64, seed=4)
    balanced = SyntheticGenerator(meshes, "lm", symmetric=sym, crop=64, seed=4, balanced=True)
    layouts = set()
    for index in (0, 1, 2):
        a, b = plain.batch(index, 5), balanced.batch(index, 5)
        layouts.add(tuple(a.names))
        assert b.names == ["ape", "cat", "ape", "cat", "ape"]
        assert torch.equal(a.poses_gt, b.poses_gt)
        assert torch.equal(b.images, balanced.batch(index, 5).images)
    assert len(layouts) > 1  # the drawn stream mixes the objects differently from batch to batch
