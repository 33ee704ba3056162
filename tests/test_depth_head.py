"""The depth head (repose_warp.models.depth_head) and its training (repose_warp.training.depth)."""

import json

import pytest
import torch

from repose_warp import geometry as G
from repose_warp import pretrained
from repose_warp.models import RePOSE
from repose_warp.models.depth_head import (DepthHead, agreement, depth_head_inputs, depth_target,
                                           dihedral_views, input_channels, move_along_ray)
from repose_warp.training import depth as D

from conftest import LINEMOD, TEST_DEVICE, ellipsoid_mesh, linemod_path, train_tiny_checkpoint


def _poses(n, seed=3):
    gen = torch.Generator().manual_seed(seed)
    poses = torch.eye(4, dtype=torch.float64)[None].repeat(n, 1, 1)
    poses[:, :3, :3] = G.so3_exp(0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64))
    poses[:, :3, 3] = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.05 + torch.tensor([0, 0, 0.9])
    return poses, gen


def test_target_moves_a_pose_to_the_true_depth_along_its_ray():
    """depth_target applied with move_along_ray gives the true depth and keeps the refined pose's image position
    (the direction of its translation) and rotation."""
    refined, gen = _poses(4)
    truth = refined.clone()
    truth[:, :3, 3] += torch.randn(4, 3, generator=gen, dtype=torch.float64) * 0.01
    moved = move_along_ray(refined, depth_target(refined, truth).double())
    torch.testing.assert_close(moved[:, 2, 3], truth[:, 2, 3], rtol=1e-6, atol=0)
    torch.testing.assert_close(moved[:, :2, 3] / moved[:, 2:3, 3], refined[:, :2, 3] / refined[:, 2:3, 3])
    torch.testing.assert_close(moved[:, :3, :3], refined[:, :3, :3])
    assert torch.equal(move_along_ray(refined, torch.zeros(4, dtype=torch.float64)), refined)


def test_head_shapes_and_errors():
    d = 3
    head = DepthHead(input_channels(d))
    assert head.channels == 11 and float(head.gain) == 0.0
    assert head(torch.rand(2, 11, 32, 32)).shape == (2,)
    with pytest.raises(ValueError, match="expected"):
        head(torch.rand(2, 10, 32, 32))
    fmap, rend = torch.rand(2, 16, 16, d), torch.rand(2, 16, 16, d)
    logits, sil, images = torch.randn(2, 16, 16), torch.rand(2, 16, 16) > 0.5, torch.rand(2, 3, 16, 16)
    x = depth_head_inputs(fmap, rend, logits, sil, images)
    assert x.shape == (2, 11, 16, 16) and not x.requires_grad
    torch.testing.assert_close(x[:, :d], fmap.permute(0, 3, 1, 2))
    torch.testing.assert_close(x[:, d:2 * d], rend.permute(0, 3, 1, 2))
    torch.testing.assert_close(x[:, 2 * d], torch.sigmoid(logits))
    torch.testing.assert_close(x[:, 2 * d + 1], sil.float())
    torch.testing.assert_close(x[:, 2 * d + 2:], images)
    with pytest.raises(ValueError, match="rendered"):
        depth_head_inputs(fmap, rend[:, :8], logits, sil, images)
    with pytest.raises(ValueError, match="images"):
        depth_head_inputs(fmap, rend, logits, sil, images[:, :2])


def test_fit_head_learns_a_planted_scale_cue():
    """fit_head (standardisation, flips and quarter turns) learns the radius of a disc that encodes the target,
    the kind of scale cue the head is meant to find; a head that mixed samples or lost the cue would not, and
    with the targets shuffled it learns nothing."""
    gen = torch.Generator().manual_seed(0)
    n, size = 768, 32
    y = 40 * torch.rand(n, generator=gen) - 20
    yy, xx = torch.meshgrid(torch.arange(size) - 15.5, torch.arange(size) - 15.5, indexing="ij")
    radius = 8 * torch.exp(y / 100)
    disc = torch.sigmoid(2 * (radius[:, None, None] - torch.sqrt(xx**2 + yy**2)))
    x = torch.stack([disc, 3 + 2 * torch.rand(n, size, size, generator=gen)], 1).half()
    correlations = []
    for targets in (y, y[torch.randperm(n, generator=gen)]):
        head = DepthHead(2)
        losses = D.fit_head(head, x[:640].clone(), targets[:640], epochs=6, batch_size=32, lr=3e-3)
        assert len(losses) == 6 * 20 and not head.training
        assert 3.5 < float(head.mean[1]) < 4.5  # fitted on the unstandardised inputs
        pred = D.predict(head, x[640:])  # unstandardised: the head standardises with its buffers
        correlations.append(float(torch.corrcoef(torch.stack([pred, targets[640:]]))[0, 1]))
    assert correlations[0] > 0.8 and abs(correlations[1]) < 0.4


def test_choose_gain_follows_what_helps():
    """On poses off in depth alone, a prediction equal to the needed correction is followed fully (gain 1) and
    one of the wrong sign not at all (gain 0, the poses as they were)."""
    mesh = ellipsoid_mesh(rings=8, segments=12)
    truth, gen = _poses(40)
    percent = 8 * torch.rand(40, generator=gen, dtype=torch.float64)  # 0-8 %: 0.1 d is about 1.1 % here
    refined = move_along_ray(truth, -percent)
    data = {"refined": refined, "truth": truth, "names": ["blob"] * 40,
            "diameters": torch.full((40,), mesh.diameter, dtype=torch.float64)}
    gain, table = D.choose_gain(data, depth_target(refined, truth), {"blob": mesh})
    assert gain == 1.0 and table[1.0]["blob"] == 1.0 and table[0.0]["blob"] < 0.5
    gain, table = D.choose_gain(data, -depth_target(refined, truth), {"blob": mesh})
    assert gain == 0.0 and table[0.0]["blob"] > table[1.0]["blob"]


def test_agreement_is_the_soft_iou_of_mask_and_render():
    """agreement against a float64 loop over the pixels of each sample: sum(p s) / sum(p + s - p s) of the mask
    probability and silhouette channels; 1 for a mask equal to the silhouette, 0 for disjoint ones and for two
    empty ones; inputs of the wrong shape are refused."""
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(3, 11, 9, 7, generator=gen)
    x[:, 7] = (x[:, 7] > 0.6).float()  # a silhouette is 0 / 1
    x[2, 6] = 0.0
    x[2, 7] = 0.0  # both empty
    got = agreement(x)
    for b in range(2):
        both = union = 0.0
        for i in range(9):
            for j in range(7):
                p, s_ = float(x[b, 6, i, j]), float(x[b, 7, i, j])
                both += p * s_
                union += p + s_ - p * s_
        assert abs(float(got[b]) - both / union) < 1e-6
    assert float(got[2]) == 0.0
    same = x[:1].clone()
    same[:, 6] = same[:, 7]
    disjoint = same.clone()
    disjoint[:, 6] = 1 - same[:, 7]
    assert abs(float(agreement(same)[0]) - 1.0) < 1e-6 and float(agreement(disjoint)[0]) == 0.0
    for bad in (torch.rand(2, 10, 4, 4), torch.rand(2, 4, 4, 4), torch.rand(11, 4, 4)):
        with pytest.raises(ValueError, match="agreement"):
            agreement(bad)


def test_min_agreement_is_a_low_quantile_of_the_validation_agreement():
    """choose_min_agreement: the validation agreement's quantile rounded down to 0.05; 0 for quantile 0;
    quantiles outside [0, 1) are refused."""
    val = {"agreement": torch.linspace(0.5, 1.0, 101)}  # 2 % quantile 0.51, 10 %: 0.55, 50 %: 0.75
    assert D.choose_min_agreement(val, 0.02) == 0.5
    assert D.choose_min_agreement(val, 0.1) == 0.55
    assert D.choose_min_agreement(val, 0.5) == 0.75
    assert D.choose_min_agreement(val, 0.0) == 0.0
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="quantile"):
            D.choose_min_agreement(val, bad)


def _model_with_head(gain=0.7):
    torch.manual_seed(0)
    dev = torch.device(TEST_DEVICE)
    model = RePOSE({"blob": ellipsoid_mesh(rings=8, segments=12)}, channels=3, iterations=2, width=8,
                   depth_head=True).to(dev).eval()
    model.depth_head.gain.fill_(gain)
    with torch.no_grad():  # an untrained head predicts about 0: give its output layer a clear answer
        model.depth_head.net[-1].bias.fill_(2.0)
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[:, 2, 3] = 0.5
    poses[:, 0, 3] = torch.tensor([-0.01, 0.015])
    return model, torch.rand(2, 3, 32, 32, device=dev), poses.to(dev), \
        G.pinhole_intrinsics(32, 32, 60.0).to(dev).expand(2, 3, 3).clone()


def test_views_average_the_predictions_of_the_grid_symmetries_of_the_inputs():
    """views=8: the mean of the head's predictions for the 8 symmetries of a square input, each made here pixel by
    pixel by index arithmetic; 4 of them (those that keep the shape) for a crop that is not square; the views are
    the same samples' pixels (a permutation each) and differ from one another; other counts are refused."""
    torch.manual_seed(0)
    head = DepthHead(input_channels(3)).eval()
    head.mean.copy_(torch.rand(11))
    head.std.copy_(torch.rand(11) + 0.5)
    with torch.no_grad():  # an untrained head's output barely depends on its input: make the views tell apart
        head.net[-1].weight.mul_(1000)
    x = torch.rand(3, 11, 12, 12)
    S = 12
    i, j = torch.meshgrid(torch.arange(S), torch.arange(S), indexing="ij")
    # (row, column) of the input each output pixel reads, for the 8 maps of the square grid
    maps = [(i, j), (j, S - 1 - i), (S - 1 - i, S - 1 - j), (S - 1 - j, i),
            (i, S - 1 - j), (j, i), (S - 1 - i, j), (S - 1 - j, S - 1 - i)]
    views = [x[:, :, r, c] for r, c in maps]
    with torch.no_grad():
        want = torch.stack([head(v) for v in views]).mean(0)
        got = head(x, views=8)
        plain = head(x)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert float((got - plain).abs().min()) > 1e-3  # the head is not invariant: the mean differs
    stacked = dihedral_views(x)
    assert stacked.shape == (24, 11, 12, 12)
    flat = stacked.view(8, 3, 11, -1)
    for v in range(8):  # each view holds its sample's values, rearranged
        torch.testing.assert_close(flat[v].sort(-1).values, x.view(3, 11, -1).sort(-1).values)
        for w in range(v):
            assert not torch.equal(flat[v], flat[w])
    assert {tuple(map(float, s)) for s in [stacked[v * 3, 0, 0, :2] for v in range(8)]} == \
        {tuple(map(float, v[0, 0, 0, :2])) for v in views}  # the same 8 maps, in some order
    wide = torch.rand(2, 11, 8, 12)
    with torch.no_grad():
        want = torch.stack([head(wide), head(wide.flip(2, 3)), head(wide.flip(3)), head(wide.flip(2))]).mean(0)
        torch.testing.assert_close(head(wide, views=8), want, atol=1e-5, rtol=1e-5)
    for bad in (2, 0, 4):
        with pytest.raises(ValueError, match="views"):
            head(x, views=bad)


def test_model_with_a_depth_head_moves_its_poses_along_their_rays():
    """forward: the head reads its inputs at the refined pose and moves it by gain x prediction along its ray;
    switched off, in training mode, zero iterations or gain 0 leave the poses of the model without a head. refine_frames on frames
    as large as the crop gives forward's poses. The head travels in the state dict and the architecture."""
    model, images, poses, K = _model_with_head()
    names = ["blob", "blob"]
    with torch.no_grad():
        out = model(images, names, poses, K)
        model.depth_head_enabled = False
        plain = model(images, names, poses, K)
        model.depth_head_enabled = True
        x = model.depth_head_inputs(plain, images, names, K)
        zero = model(images, names, poses, K, iterations=0)
        frames = model.refine_frames(images, [0, 1], names, poses, K, crop=32)
    assert plain.depth_percent is None and zero.depth_percent is None and torch.equal(zero.poses, poses)
    torch.testing.assert_close(out.poses_before_depth, plain.poses)
    torch.testing.assert_close(out.depth_percent, model.depth_head(x))
    assert float(out.depth_percent.abs().min()) > 0.1  # the head moved something
    torch.testing.assert_close(out.poses, move_along_ray(plain.poses, 0.7 * out.depth_percent))
    torch.testing.assert_close(agreement(x), agreement(model.depth_head_inputs(plain, images, names, K)))
    assert out.depth_applied.tolist() == [True, True] and float(agreement(x).min()) > 0
    low, high = sorted(range(2), key=lambda i: float(agreement(x)[i]))
    assert float(agreement(x)[high] - agreement(x)[low]) > 1e-5  # the two samples' renders agree differently
    model.depth_head.min_agreement.fill_(float(agreement(x).mean()))  # between the two: one abstains
    with torch.no_grad():
        gated = model(images, names, poses, K)
    assert not bool(gated.depth_applied[low]) and bool(gated.depth_applied[high])
    torch.testing.assert_close(gated.poses[low], plain.poses[low])  # it keeps the pose before the head
    torch.testing.assert_close(gated.poses[high], out.poses[high])
    torch.testing.assert_close(gated.depth_percent, out.depth_percent)  # the prediction is still reported
    model.depth_head.min_agreement.fill_(1.0)  # no input agrees that well: every pose stays
    with torch.no_grad():
        none = model(images, names, poses, K)
    assert not bool(none.depth_applied.any())
    torch.testing.assert_close(none.poses, plain.poses)
    model.depth_head.min_agreement.fill_(0.0)
    torch.testing.assert_close(frames.poses, out.poses)
    torch.testing.assert_close(frames.depth_percent, out.depth_percent)
    model.train()  # in training mode the head stays out (and its batch-norm statistics unchanged)
    stats = model.depth_head.net[0][1].running_mean.clone()
    with torch.no_grad():
        assert model(images, names, poses, K).depth_percent is None
    assert torch.equal(model.depth_head.net[0][1].running_mean, stats)
    model.eval()
    model.depth_head.gain.fill_(0.0)
    with torch.no_grad():
        torch.testing.assert_close(model(images, names, poses, K).poses, plain.poses)
    assert model.architecture()["depth_head"] is True
    assert "depth_head" not in RePOSE({"blob": model.meshes["blob"]}, width=8).architecture()
    state = model.state_dict()
    assert {"depth_head.mean", "depth_head.std", "depth_head.gain"} <= set(state)
    again = RePOSE(dict(model.meshes), channels=3, iterations=2, width=8, depth_head=True)
    again.load_state_dict(state)
    assert float(again.depth_head.gain) == 0.0
    again.depth_head.min_agreement.fill_(0.5)  # a head saved before min_agreement existed acts everywhere
    older = {k: v for k, v in state.items() if k != "depth_head.min_agreement"}
    again.load_state_dict(older)
    assert float(again.depth_head.min_agreement) == 0.0 and "depth_head.min_agreement" in state
    with pytest.raises(RuntimeError, match="gain"):  # other buffers are still required
        again.load_state_dict({k: v for k, v in state.items() if k != "depth_head.gain"})
    with pytest.raises(ValueError, match="images"):
        model._apply_depth_head(out, images[:, :, :16], names, K)
    assert "depth_head_views" not in model.architecture()
    model.depth_head.gain.fill_(0.7)
    with torch.no_grad():  # make the head's answer depend on its input's orientation clearly
        model.depth_head.net[-1].weight.mul_(1000)
        one = model(images, names, poses, K)
        model.depth_head_views = 8  # the mean over the inputs' 8 symmetries moves the poses
        eight = model(images, names, poses, K)
        torch.testing.assert_close(eight.depth_percent, model.depth_head(x, views=8), rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(eight.poses, move_along_ray(plain.poses, 0.7 * eight.depth_percent))
    assert float((eight.depth_percent - one.depth_percent).abs().min()) > 1e-3
    assert model.architecture()["depth_head_views"] == 8
    model.add_depth_head()  # a fresh head keeps the model's views unless given others
    assert model.depth_head_views == 8
    model.add_depth_head(views=1)
    assert model.depth_head_views == 1
    for bad in (2, 8.0, True):
        with pytest.raises(ValueError, match="depth_head_views"):
            RePOSE(dict(model.meshes), width=8, depth_head=True, depth_head_views=bad)


def test_depth_head_window_reads_the_part_of_the_crop_around_the_refined_pose():
    """depth_head_window: the inputs are the whole crop's inputs cut to the window centred on the refined pose's
    projected origin (kept inside the crop), the render made at the window's intrinsics giving the same pixels;
    a window as large as the crop reads the whole crop; the window travels in the architecture; bad sides are
    refused."""
    model, images, poses, K = _model_with_head()
    names = ["blob", "blob"]
    poses = poses.clone()
    poses[1, 0, 3] = 0.12  # far right: its window is pushed back inside the crop
    with torch.no_grad():
        model.depth_head_enabled = False
        plain = model(images, names, poses, K)
        whole = model.depth_head_inputs(plain, images, names, K)
        model.depth_head_window = 16
        part = model.depth_head_inputs(plain, images, names, K)
        model.depth_head_window = 32
        same = model.depth_head_inputs(plain, images, names, K)
    assert part.shape == (2, 11, 16, 16) and torch.equal(same, whole)
    centre = G.project_points(torch.zeros(2, 1, 3, dtype=torch.float64), plain.poses.double(), K.double())[:, 0]
    for b in range(2):
        x0 = int(min(max(round(float(centre[b, 0]) - 8), 0), 16))
        y0 = int(min(max(round(float(centre[b, 1]) - 8), 0), 16))
        assert (b == 1) == (x0 == 16)
        torch.testing.assert_close(part[b], whole[b, :, y0:y0 + 16, x0:x0 + 16], atol=1e-5, rtol=0)
    assert float(part[:, 7].sum()) > 10  # the render's silhouette lies in the window
    model.depth_head_window = 16
    assert model.architecture()["depth_head_window"] == 16
    assert "depth_head_window" not in RePOSE(dict(model.meshes), width=8, depth_head=True).architecture()
    head = model.add_depth_head(24)
    assert model.depth_head_window == 24 and head is model.depth_head
    for bad in (8, -1, 20.0, True):
        with pytest.raises(ValueError, match="depth_head_window"):
            RePOSE(dict(model.meshes), width=8, depth_head=True, depth_head_window=bad)


def test_train_depth_command_writes_a_model_that_loads_with_its_head(tmp_path):
    """repose-warp train-depth on a tiny checkpoint: writes depth.pt / depth.json / depth_loss.png; the
    checkpoint loads (weights_only) with its head and chosen gain, exports and loads as a shipped model, starts
    a training run's weights (head left out) but is not resumable; reserved seeds and existing outputs are
    refused."""
    ckpt = train_tiny_checkpoint(tmp_path / "run")
    out = tmp_path / "depth"
    argv = ["--model", str(ckpt), "--data", str(LINEMOD), "--samples", "8", "--validation-samples", "8",
            "--epochs", "1", "--batch-size", "4", "--window", "48", "--device", TEST_DEVICE, "--out", str(out)]
    assert D.main(argv) == 0
    record = json.loads((out / "depth.json").read_text())
    assert record["objects"] == ["ape"] and record["gain"] in D.GAIN_CHOICES and (out / "depth_loss.png").stat().st_size
    assert record["window"] == 48
    tried = record["validation_views"]  # both view counts tried; the better mean chosen, the fewer on a tie
    assert set(tried) == {"1", "8"} and record["views"] in (1, 8)
    assert tried[str(record["views"])]["mean"] == max(t["mean"] for t in tried.values())
    assert record["views"] == 1 or tried["8"]["mean"] > tried["1"]["mean"]
    assert record["gain"] == tried[str(record["views"])]["gain"]
    model = pretrained.load(str(out / "depth.pt"), TEST_DEVICE, str(LINEMOD))
    assert model.depth_head is not None and float(model.depth_head.gain) == record["gain"]
    assert model.depth_head_window == 48 and model.depth_head_views == record["views"]
    assert record["agreement_quantile"] == D.AGREEMENT_QUANTILE and 0 <= record["min_agreement"] < 1
    assert float(model.depth_head.min_agreement) == pytest.approx(record["min_agreement"], abs=1e-3)  # float16
    assert float(model.depth_head.std.min()) > 0 and not torch.equal(model.depth_head.mean,
                                                                      torch.zeros_like(model.depth_head.mean))
    from repose_warp.evaluation import evaluate_model, write_report

    args = dict(objects=["ape"], presets=("lm",), samples=4, iterations=(0, 2), crop=64, batch_size=4,
                image_scale=0.5, progress=False)
    scored = evaluate_model(model, **args)["lm"]["ape"]  # eval reports how often the head was followed
    assert "depth_head_acts" not in scored[0] and 0.0 <= scored[2]["depth_head_acts"] <= 1.0
    model.depth_head.min_agreement.fill_(1.0)  # nothing agrees that well: the poses before the head
    abstains = evaluate_model(model, **args)["lm"]["ape"][2]
    model.depth_head_enabled = False
    before = evaluate_model(model, **args)["lm"]["ape"][2]
    model.depth_head_enabled = True
    model.depth_head.min_agreement.fill_(record["min_agreement"])
    assert abstains["depth_head_acts"] == 0.0 and "depth_head_acts" not in before
    assert abstains["mean_add_mm"] == pytest.approx(before["mean_add_mm"], rel=1e-9)
    write_report({"learned": {"lm": {"ape": scored}}}, str(tmp_path / "report"), {"model": "tiny"})
    assert "Depth head at 2 iterations, followed for" in (tmp_path / "report" / "eval.md").read_text()
    write_report({"learned": {"lm": {"ape": scored}}}, str(tmp_path / "report8"),
                 {"model": "tiny", "depth_head": {"gain": 0.5, "min_agreement": 0.7, "window": 48, "views": 8}})
    assert "Its gain 0.5, min_agreement 0.70, a 48 px window, 8 views" in (tmp_path / "report8" / "eval.md").read_text()
    base = pretrained.load(str(ckpt), TEST_DEVICE, str(LINEMOD))
    for k, v in base.state_dict().items():  # the rest of the model is the checkpoint's
        assert torch.equal(v, model.state_dict()[k]), k
    entry = pretrained.export(str(out / "depth.pt"), "tinydepth", str(tmp_path / "shipped"))
    assert entry["architecture"]["depth_head"] is True and entry["training"]["depth_head"]["gain"] == record["gain"]
    shipped = pretrained.load("tinydepth", TEST_DEVICE, str(LINEMOD), folder=str(tmp_path / "shipped"))
    assert shipped.depth_head is not None and float(shipped.depth_head.gain) == record["gain"]
    assert shipped.depth_head_window == 48
    with pytest.raises(FileExistsError, match="depth.pt"):
        D.main(argv)
    refit = tmp_path / "refit"  # --gain-only keeps the head's weights and chooses its gain again
    assert D.main(["--model", str(out / "depth.pt"), "--gain-only", "--validation-samples", "8", "--data", str(LINEMOD),
                   "--views", "8", "--device", TEST_DEVICE, "--out", str(refit)]) == 0
    again = json.loads((refit / "depth.json").read_text())
    assert again["views"] == 8 and set(again["validation_views"]) == {"8"}  # --views: that count only
    assert again["gain_before"] == record["gain"] and again["gain"] in D.GAIN_CHOICES
    assert again["samples_per_object"] == 8 and (refit / "depth_loss.png").exists()  # the head's own curve
    refitted = pretrained.load(str(refit / "depth.pt"), TEST_DEVICE, str(LINEMOD))
    assert refitted.depth_head_views == 8
    for k, v in refitted.state_dict().items():
        if k != "depth_head.gain":
            assert torch.equal(v, model.state_dict()[k]), k
    with pytest.raises(SystemExit):  # a model without a head has no gain to choose
        D.main(["--model", str(ckpt), "--gain-only", "--data", str(LINEMOD), "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit):
        D.main(argv[:-1] + [str(tmp_path / "other"), "--seed", "5000"])
    for bad in (["--window", "8"], ["--window", "32", "--gain-only"], ["--agreement-quantile", "1"],
                ["--jitter", "-1"], ["--jitter", "1", "--jitter-percent", "0"], ["--jitter", "1", "--gain-only"],
                ["--views", "4"]):
        with pytest.raises(SystemExit):
            D.main(["--model", str(out / "depth.pt"), "--data", str(LINEMOD), "--out", str(tmp_path / "w")] + bad)
    from repose_warp import training as T

    cfg = dict(objects=["ape"], data=str(LINEMOD), steps=1, feature_steps=1, batch_size=2, crop=64, image_scale=0.5,
               width=8, iterations=2, eval_samples=0, calibration_samples=0, device=TEST_DEVICE)
    with pytest.raises(ValueError, match="optimiser"):
        T.train(T.TrainConfig(out=str(tmp_path / "resumed"), **cfg), resume=str(out / "depth.pt"), progress=False)
    model = T.build(T.TrainConfig(out=str(tmp_path / "init"), **cfg))[0]
    T.load_init_weights(model, str(out / "depth.pt"), str(LINEMOD))
    assert model.depth_head is None


def test_head_inputs_store_the_image_side_once_and_assemble_the_head_channel_order():
    """HeadInputs: samples sharing an image row assemble to depth_head_inputs' channel order with that row's
    F_inp, mask and RGB and their own render and silhouette; indexing by int, slice and index tensor agree; its
    in-place standardisation equals standardising the assembled inputs; bad parts are refused."""
    d, gen = 3, torch.Generator().manual_seed(0)
    full = [depth_head_inputs(torch.rand(2, 8, 8, d, generator=gen), torch.rand(2, 8, 8, d, generator=gen),
                              torch.randn(2, 8, 8, generator=gen), torch.rand(2, 8, 8, generator=gen) > 0.5,
                              torch.rand(2, 3, 8, 8, generator=gen)).half() for _ in range(3)]
    x = D.HeadInputs.empty(2, 6, 2 * d + 5, (8, 8))
    for copy, xb in enumerate(full):  # three copies of two refinements, stored as collect stores them
        x.put(slice(2 * copy, 2 * copy + 2), slice(0, 2), xb, copy == 0)
    assert len(x) == 6 and x.shape == (6, 11, 8, 8) and x.image.shape == (2, 7, 8, 8) and x.render.shape[1] == 4
    image_side = [*range(d), 2 * d, 2 * d + 2, 2 * d + 3, 2 * d + 4]
    render_side = [*range(d, 2 * d), 2 * d + 1]
    for copy, xb in enumerate(full):
        got = x[2 * copy:2 * copy + 2]
        torch.testing.assert_close(got[:, render_side], xb[:, render_side], rtol=0, atol=0)
        torch.testing.assert_close(got[:, image_side], full[0][:, image_side], rtol=0, atol=0)  # the first's
    torch.testing.assert_close(x[3], x[torch.tensor([3])], rtol=0, atol=0)
    torch.testing.assert_close(x[-1], x[5:6], rtol=0, atol=0)
    whole = x[:].float()
    mean, std = whole.mean((0, 2, 3)), whole.std((0, 2, 3)) + 0.1
    expected = D._standardise_(x[:], mean, std)
    torch.testing.assert_close(x.standardise_(mean, std)[:], expected, rtol=0, atol=0)
    with pytest.raises(ValueError, match="image, render"):
        D.HeadInputs(torch.zeros(2, 6, 8, 8, dtype=torch.float16), x.render, x.source)
    with pytest.raises(ValueError, match="source"):
        D.HeadInputs(x.image, x.render, x.source + 2)


def test_collect_jitter_adds_copies_moved_along_the_ray_with_their_own_render():
    """collect(jitter=k): each refined sample comes with k copies moved along its ray by seeded normal draws; a
    copy keeps the image side of the inputs (F_inp, mask, RGB), has the render side made again at the moved pose,
    and its target is the original's less the shift; no jitter gives the originals alone, and the same seed the
    same draws."""
    model, _, _, _ = _model_with_head()
    model.input_crop, model.input_image_scale = 64, 0.5  # small crops of the LineMOD camera
    d = 3
    plain = D.collect(model, ["blob"], "lm", 7000, 4, batch_size=4)
    moved = D.collect(model, ["blob"], "lm", 7000, 4, batch_size=4, jitter=2, jitter_percent=2.0)
    again = D.collect(model, ["blob"], "lm", 7000, 4, batch_size=4, jitter=2, jitter_percent=2.0)
    assert plain["x"].shape[0] == 4 and moved["x"].shape[0] == 12 and len(moved["names"]) == 12
    assert len(moved["x"].image) == 4 and moved["x"].source.tolist() == [0, 1, 2, 3] * 3  # image side held once
    torch.testing.assert_close(again["refined"], moved["refined"], rtol=0, atol=0)
    originals = moved["refined"][:4]
    torch.testing.assert_close(originals, plain["refined"], rtol=0, atol=0)
    torch.testing.assert_close(moved["x"][:4], plain["x"][:], rtol=0, atol=0)
    for copy in (1, 2):
        rows = slice(4 * copy, 4 * copy + 4)
        shift = 100 * torch.log(moved["refined"][rows, 2, 3] / originals[:, 2, 3])
        assert float(shift.abs().min()) > 1e-3 and float(shift.abs().max()) < 5 * 2.0
        torch.testing.assert_close(moved["refined"][rows], move_along_ray(originals, shift))  # the same ray
        torch.testing.assert_close(moved["y"][rows], plain["y"] - shift.float(), atol=1e-4, rtol=0)
        torch.testing.assert_close(moved["truth"][rows], plain["truth"], rtol=0, atol=0)
        x = moved["x"][rows].float()
        image_side = [*range(d), 2 * d, 2 * d + 2, 2 * d + 3, 2 * d + 4]
        torch.testing.assert_close(x[:, image_side], plain["x"][:][:, image_side].float(), rtol=0, atol=0)
        assert float((x[:, d:2 * d + 2] - plain["x"][:][:, d:2 * d + 2].float()).abs().max()) > 1e-3  # new render
    shifts = 100 * torch.log(moved["refined"][4:, 2, 3] / originals.repeat(2, 1, 1)[:, 2, 3])
    assert not torch.allclose(shifts[:4], shifts[4:])  # each copy its own draw
    with pytest.raises(ValueError, match="jitter"):
        D.train_depth_head(model, ["blob"], samples=4, validation_samples=4, epochs=1, jitter=-1, progress=False)


def test_depth_probe_script_runs_end_to_end_on_the_shipped_cpu_model(tmp_path):
    """benchmarks/depth_probe.py (collect, fit_head on HeadInputs, predict, the ray moves): a tiny run on the
    shipped CPU model writes its JSON; moving the refined poses to the true depth scores at least the refined
    poses, and k = 0 leaves them as they are."""
    from test_models import _benchmark_module

    linemod_path(1)
    module = _benchmark_module("depth_probe")
    out = tmp_path / "probe.json"
    assert module.main(["--model", "linemod4_cpu96", "--object", "ape", "--train-samples", "16", "--test-samples",
                        "16", "--epochs", "1", "--data", str(LINEMOD), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result["add_0.1d"]) == {"0.0", "0.5", "1.0"} and result["needed_median_pct"] > 0
    assert -1.0 <= result["correlation"] <= 1.0
    assert result["add_0.1d_true_depth"] >= result["add_0.1d"]["0.0"]
