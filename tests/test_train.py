"""Training: config validation, a tiny CPU run whose loss falls, atomic checkpoints and resuming."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from repose_warp import training as T
from repose_warp.training import cli as train_cli
from repose_warp.images import OVERLAY_COLORS
from repose_warp.images import read_image as read_png

from conftest import LINEMOD, TEST_DEVICE, linemod_path


def tiny(tmp_path, **over):
    linemod_path(1)
    cfg = dict(objects=["ape"], data=str(LINEMOD), steps=120, batch_size=2, crop=96, width=8, iterations=3,
               eval_samples=8, checkpoint_every=60, device=TEST_DEVICE, out=str(tmp_path / "run"), lr=3e-3)
    cfg.update(over)
    return T.TrainConfig(**cfg)


def test_bad_configs_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        tiny(tmp_path, preset="nope").validate()
    with pytest.raises(ValueError, match="crop"):
        tiny(tmp_path, crop=100).validate()
    with pytest.raises(ValueError, match="steps"):
        tiny(tmp_path, steps=0).validate()
    with pytest.raises(ValueError, match="diff_region"):
        tiny(tmp_path, diff_region="everywhere").validate()
    with pytest.raises(ValueError, match="add_loss"):
        tiny(tmp_path, add_loss="all").validate()
    with pytest.raises(ValueError, match="stage"):
        tiny(tmp_path, stage="dense").validate()
    with pytest.raises(ValueError, match="feature_steps"):
        tiny(tmp_path, feature_steps=-1).validate()
    with pytest.raises(ValueError, match="loss_points: must be an integer >= 0"):
        tiny(tmp_path, loss_points=-5).validate()
    with pytest.raises(ValueError, match="mask_weight"):
        tiny(tmp_path, mask_weight=float("nan")).validate()
    with pytest.raises(ValueError, match="texture_init"):
        tiny(tmp_path, texture_init="rgb").validate()
    with pytest.raises(ValueError, match="unknown LineMOD object"):
        T.build(tiny(tmp_path, objects=["teapot"]))
    with pytest.raises(FileNotFoundError):
        T.build(tiny(tmp_path, data=str(tmp_path / "nowhere" / "models")))


@pytest.mark.slow
def test_tiny_staged_training_losses_fall_and_resume(tmp_path):
    """About 2 minutes on 2 CPU cores: the LineMOD cat, 64 px crops of a half-size camera, a width-8 U-Net;
    300 dense-stage steps, then 150 end-to-end steps. The loss of each stage falls; the run's files are written;
    a resumed run continues at the saved step with the saved optimiser state. (Whether the refinement then
    beats its input is the held-out evaluation's business: at this size it does not, see BENCHMARKS.md.)"""
    cfg = tiny(tmp_path, objects=["cat"], steps=450, feature_steps=300, batch_size=4, crop=64, image_scale=0.5,
               alpha=1.0, lr=3e-3, lr_halve_every=200, eval_samples=16, checkpoint_every=150, iterations=5)
    summary = T.train(cfg, progress=False)
    losses = np.asarray(summary["losses"])
    assert len(losses) == 450 and np.isfinite(losses).all()
    dense, e2e = losses[:300], losses[300:]
    assert dense[-50:].mean() < 0.6 * dense[:50].mean(), (dense[:50].mean(), dense[-50:].mean())
    assert e2e[-50:].mean() < e2e[:50].mean(), (e2e[:50].mean(), e2e[-50:].mean())
    ev = summary["eval"]
    assert ev["samples"] == 16 and np.isfinite([ev["mean_add_refined_mm"], ev["mean_add_init_mm"]]).all()
    run = tmp_path / "run"
    assert (run / "last.pt").is_file() and (run / "loss_curve.png").read_bytes().startswith(b"\x89PNG")
    assert json.loads((run / "config.json").read_text())["objects"] == ["cat"]
    assert json.loads((run / "eval.json").read_text()) == ev
    overlays = read_png(run / "eval_overlays.png")  # 6 panels of 64 px crops with a 2 px frame, and a legend
    assert overlays.shape == (68 + 18, 6 * 68, 3)
    for color in OVERLAY_COLORS.values():  # gt, initial, refined contours drawn
        assert (overlays[:68] == color).all(-1).sum() > 20, color
    state = torch.load(run / "last.pt", weights_only=True)
    assert state["step_gain_fitted"] is True  # the end-of-call fit ran and the checkpoint was written again
    assert state["step"] == 450 and state["stage"] == "refine" and state["architecture"]["objects"] == {
        "cat": summary["model"].meshes["cat"].num_vertices}
    cfg.steps, cfg.eval_samples = 455, 0
    more = T.train(cfg, resume=str(run / "last.pt"), progress=False)
    assert more["steps"] == 455 and len(more["losses"]) == 455 and more["losses"][:450] == summary["losses"]


def test_a_run_with_batches_from_a_worker_process_is_the_run_in_line(tmp_path):
    """--prefetch-process: the batches come from a spawned worker process, and the losses are those of the same run
    with the batches made in line (the generator is a function of the step index)."""
    runs = []
    for name, process in (("inline", False), ("process", True)):
        cfg = tiny(tmp_path, stage="features", steps=3, crop=64, image_scale=0.5, eval_samples=0, calibration_samples=0,
                   checkpoint_every=3, prefetch=process, prefetch_process=process, out=str(tmp_path / name))
        runs.append(T.train(cfg, progress=False)["losses"])
    assert len(runs[0]) == 3 and runs[0] == runs[1]


def test_dense_stage_then_resume_into_the_refine_stage(tmp_path):
    """--stage features trains the U-Net alone (textures and damping untouched); its checkpoint resumes with
    --stage refine, which then trains the textures too."""
    cfg = tiny(tmp_path, stage="features", steps=4, crop=64, image_scale=0.5, eval_samples=0, checkpoint_every=4)
    summary = T.train(cfg, progress=False)
    model = summary["model"]
    latent0 = {n: t.latent.detach().clone() for n, t in model.textures.items()}
    fresh = T.build(cfg)[0]
    assert all(torch.equal(latent0[n], fresh.textures[n].latent) for n in latent0)  # textures fixed
    assert torch.equal(model.damping.raw, fresh.damping.raw)
    assert not torch.equal(model.unet.head.weight, fresh.unet.head.weight)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert state["stage"] == "features" and state["step"] == 4
    cfg.stage, cfg.steps = "refine", 7
    more = T.train(cfg, resume=str(tmp_path / "run" / "last.pt"), progress=False)
    assert more["steps"] == 7 and more["losses"][:4] == summary["losses"]
    assert any(not torch.equal(latent0[n], t.latent) for n, t in more["model"].textures.items())
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["stage"] == "refine"
    assert T.TrainConfig(stage="both", feature_steps=3).stage_at(2) == "features"
    assert T.TrainConfig(stage="both", feature_steps=3).stage_at(3) == "refine"


def test_resume_after_the_dense_stage_may_choose_the_refine_stage_options():
    """A dense-stage checkpoint (no LM ran) continues with another pixel rule or loss weight; a checkpoint of the
    end-to-end stage does not (its weights were trained through that loop); the architecture never changes."""
    from repose_warp.training.checkpoint import resume_changes

    saved = dataclasses.asdict(T.TrainConfig(region="interior", alpha=0.1, lr=3e-3))
    new = dataclasses.asdict(T.TrainConfig(region="auto", alpha=1.0, lr=1e-3))
    assert resume_changes(saved, new, "features") == {"lr": (3e-3, 1e-3)}
    with pytest.raises(ValueError, match="--region 'interior'"):
        resume_changes(saved, new, "refine")
    with pytest.raises(ValueError, match="width"):
        resume_changes(saved, dict(new, width=32), "features")


def test_progress_writes_whole_lines_to_a_log():
    import io

    log = io.StringIO()
    bar = T.Progress(200, stream=log)
    for _ in range(200):
        bar.update(loss=0.5)
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 50
    assert lines[-1].startswith("[" + "#" * 30 + "] 200/200 loss 0.5")


def test_diff_mask_regions():
    visible = torch.tensor([[True, False, False, True]])  # object seen, hidden by an occluder, background, seen
    at_gt = torch.tensor([[True, True, False, True]])
    assert T.diff_mask(visible, at_gt, "object").tolist() == [[True, False, False, True]]
    assert T.diff_mask(visible, at_gt, "crop").tolist() == [[True, False, True, True]]
    with pytest.raises(ValueError, match="diff_region"):
        T.diff_mask(visible, at_gt, "ring")


def test_ramp_add_loss_scores_every_iterate(tmp_path):
    """"ramp": L_ADD is sum_k k/15 * mean ADD(iterate k) over 5 iterations, recomputed here from the history;
    "final" is the mean ADD of the refined pose. Both with alpha 0, so the loss is L_ADD alone."""
    assert T.add_loss_weights("final", 3) == [0.0, 0.0, 1.0]
    assert np.allclose(T.add_loss_weights("ramp", 5), np.arange(1, 6) / 15)
    cfg = tiny(tmp_path, iterations=5, crop=64, image_scale=0.5)
    model, gen, _ = T.build(cfg)
    batch = gen.batch(0, 3)
    torch.manual_seed(0)
    final, _, out = T.compute_loss(model, batch, 0.0, 5, add_loss="final")
    ramp, _, out2 = T.compute_loss(model, batch, 0.0, 5, add_loss="ramp")
    assert torch.equal(out.history, out2.history)  # same model, same batch: the same refinement
    per_iter = [T.add_errors(model.meshes, batch.names, h, batch.poses_gt, batch.symmetric).mean()
                for h in out.history.detach()]
    assert float(final.detach()) == pytest.approx(float(per_iter[-1]), rel=1e-5)
    expected = sum(k / 15 * per_iter[k] for k in range(1, 6))
    assert float(ramp.detach()) == pytest.approx(float(expected), rel=1e-5)
    assert abs(float(ramp.detach()) - float(final.detach())) > 1e-7  # the iterates differ, so the two losses do too
    ramp.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


def test_train_help_explains_every_option(capsys):
    """Every TrainConfig field has its own --help text (a new field without one fails here)."""
    import dataclasses

    assert set(T.FIELD_HELP) == {f.name for f in dataclasses.fields(T.TrainConfig)}
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(["--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for name, help_text in T.FIELD_HELP.items():
        assert f"--{name.replace('_', '-')}" in text
        assert " ".join(help_text.replace("%%", "%").split()) in text, name


def test_fixed_point_term_is_the_drift_from_the_truth(tmp_path):
    """fixed_point_weight w adds w times the mean ADD(-S) of a refinement started at the ground truth, computed
    here directly from the model's soft-mask loop on the same features."""
    cfg = tiny(tmp_path, iterations=2, crop=64, image_scale=0.5)
    model, gen, _ = T.build(cfg)
    batch = gen.batch(0, 2)
    base, _, out = T.compute_loss(model, batch, 0.1, 2)
    with_fp, stats, _ = T.compute_loss(model, batch, 0.1, 2, fixed_point_weight=2.0)
    direct = model(batch.images, batch.names, batch.poses_gt, batch.K, iterations=2)
    drift = T.add_errors(model.meshes, batch.names, direct.poses, batch.poses_gt, batch.symmetric).mean().detach()
    assert float(stats["drift_mm"]) == pytest.approx(float(drift) * 1e3, rel=1e-4, abs=1e-6)
    assert float((with_fp - base).detach()) == pytest.approx(2.0 * float(drift), rel=1e-4, abs=1e-9)
    with_fp.backward()
    assert model.unet.head.weight.grad is not None and torch.isfinite(model.unet.head.weight.grad).all()


def test_init_weights_start_a_new_run_from_a_whole_model(tmp_path):
    """--init-weights copies every weight of another model (a checkpoint here; a shipped name works the same way)
    and starts at step 0; a model of another architecture, or a name that is no model, is refused by name."""
    cfg = tiny(tmp_path, stage="features", steps=3, crop=64, image_scale=0.5, eval_samples=0, checkpoint_every=3,
               calibration_samples=0)
    first = T.train(cfg, progress=False)["model"]
    source = str(tmp_path / "run" / "last.pt")
    new = tiny(tmp_path, stage="refine", steps=1, crop=64, image_scale=0.5, eval_samples=0, checkpoint_every=1,
               calibration_samples=0, init_weights=source, out=str(tmp_path / "second"), lr=1e-12)
    model = T.build(new)[0]
    T.load_init_weights(model, source)
    for key, value in first.state_dict().items():
        if key != "step_gain":
            assert torch.equal(model.state_dict()[key], value), key
    summary = T.train(new, progress=False)  # one step at a vanishing learning rate: still the first model's weights
    assert summary["steps"] == 1 and len(summary["losses"]) == 1
    assert torch.allclose(summary["model"].unet.head.weight, first.unet.head.weight, atol=1e-6)
    with pytest.raises(ValueError, match="width"):
        T.load_init_weights(T.build(tiny(tmp_path, width=16, crop=64))[0], source)
    with pytest.raises(ValueError, match="neither a file nor a shipped model"):
        T.load_init_weights(model, "no_such_model")



def test_a_checkpoint_awaiting_its_gain_fit_says_so(tmp_path, caplog):
    """A checkpoint written before the end-of-call gain fit (its gains still ones) is flagged, and loading it warns
    that its poses are the LM's own; one of a run without a fit is not."""
    from repose_warp import pretrained

    cfg = tiny(tmp_path, stage="features", steps=2, crop=64, image_scale=0.5, eval_samples=0, checkpoint_every=2,
               calibration_samples=0)
    T.train(cfg, progress=False)
    path = tmp_path / "run" / "last.pt"
    state = torch.load(path, weights_only=True)
    assert state["step_gain_fitted"] is None
    with caplog.at_level("WARNING", logger="repose_warp.pretrained"):
        pretrained.load(str(path), device="cpu", models_dir=str(LINEMOD))
    assert "step gains" not in caplog.text
    state["step_gain_fitted"] = False
    torch.save(state, tmp_path / "pending.pt")
    with caplog.at_level("WARNING", logger="repose_warp.pretrained"):
        pretrained.load(str(tmp_path / "pending.pt"), device="cpu", models_dir=str(LINEMOD))
    assert "before its step gains were fitted" in caplog.text


def test_add_errors_on_a_subset_of_model_points_score_every_kth_vertex():
    """add_errors(max_points=n) (the loss's --loss-points): ADD over every k-th vertex, about n of them, and ADD-S
    from each of them to the nearest of every vertex; both within 1% of the errors over every vertex (2048 of
    5841 ape and 18473 eggbox vertices, errors of a few millimetres). ADD-S between two subsets would be far off
    (its nearest points are farther apart): checked too."""
    from repose_warp import geometry as G
    from repose_warp import metrics as M
    from repose_warp.data.linemod import linemod_meshes

    linemod_path(1), linemod_path(8)
    meshes, _ = linemod_meshes(LINEMOD, ["ape", "eggbox"])
    gen = torch.Generator().manual_seed(3)
    names = ["eggbox", "ape", "eggbox", "ape"]
    gt = torch.eye(4).repeat(4, 1, 1)
    gt[:, 2, 3] = 0.8
    pred = G.perturb_poses(gt.double(), 3.0, 0.004, generator=gen).float()
    full = T.add_errors(meshes, names, pred, gt, frozenset({"eggbox"}))
    sub = T.add_errors(meshes, names, pred, gt, frozenset({"eggbox"}), max_points=2048)
    egg = meshes["eggbox"].vertices_on("cpu")
    egg_points = egg[:: egg.shape[0] // 2048]
    assert 2048 <= egg_points.shape[0] < 2100
    assert torch.allclose(sub[[0, 2]], M.add_s(pred[[0, 2]], gt[[0, 2]], egg, query_points=egg_points), atol=1e-7)
    both_subsets = M.add_s(pred[[0, 2]], gt[[0, 2]], egg_points)
    assert ((both_subsets - full[[0, 2]]) / full[[0, 2]]).min() > 0.2
    ape = meshes["ape"].vertices_on("cpu")
    assert torch.allclose(sub[[1, 3]], M.add(pred[[1, 3]], gt[[1, 3]], ape[:: ape.shape[0] // 2048]), atol=1e-7)
    assert not torch.equal(sub, full)
    assert ((sub - full).abs() / full).max() < 0.01


def test_add_errors_from_names_equal_the_per_sample_metrics():
    """L_ADD(-S)'s errors, with the ADD-S objects given as host names (no host synchronisation on a GPU) or as a
    (B,) tensor, equal ADD and ADD-S sample by sample; a tensor that flags only some samples of an object is
    followed sample by sample."""
    from repose_warp import geometry as G
    from repose_warp import metrics as M
    from repose_warp.data.linemod import linemod_meshes

    linemod_path(1), linemod_path(10)
    meshes, _ = linemod_meshes(LINEMOD, ["ape", "eggbox"])
    names = ["eggbox", "ape", "ape", "eggbox", "ape"]
    gen = torch.Generator().manual_seed(2)
    gt = torch.eye(4).repeat(5, 1, 1)
    gt[:, 2, 3] = 0.8
    pred = G.perturb_poses(gt, 6.0, 0.01, generator=gen)
    pts = {n: m.vertices_on(torch.device("cpu")) for n, m in meshes.items()}
    per_sample = torch.stack([(M.add_s if n == "eggbox" else M.add)(pred[b: b + 1], gt[b: b + 1], pts[n])[0]
                              for b, n in enumerate(names)])
    by_names = T.add_errors(meshes, names, pred, gt, frozenset({"eggbox"}))
    by_tensor = T.add_errors(meshes, names, pred, gt, torch.tensor([n == "eggbox" for n in names]))
    assert torch.allclose(by_names, per_sample, atol=1e-7) and torch.equal(by_names, by_tensor)
    assert (by_names[[0, 3]] < M.add(pred[[0, 3]], gt[[0, 3]], pts["eggbox"])).all()  # ADD-S below ADD there
    mixed = T.add_errors(meshes, names, pred, gt, torch.tensor([True, False, False, False, False]))
    assert torch.allclose(mixed[0], per_sample[0]) and torch.allclose(mixed[3], M.add(pred[3:4], gt[3:4], pts["eggbox"])[0])
    with pytest.raises(ValueError, match="symmetric: 4 flags for 5 samples"):
        T.add_errors(meshes, names, pred, gt, torch.zeros(4, dtype=torch.bool))


@pytest.mark.parametrize("fused", [False, True])
def test_a_non_finite_gradient_skips_the_optimiser_step(fused):
    """apply_gradients (the training step's optimiser part): a NaN gradient leaves the weights, Adam's moments and
    its step count as they were, for the fused Adam (the device flag read by its kernel, as on CUDA) and the
    plain one; the next finite gradient steps again."""
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.1, fused=fused)
    model(torch.randn(4, 3)).sum().backward()
    T.apply_gradients(model, opt)
    weights = [p.detach().clone() for p in model.parameters()]
    state = {k: v.clone() for k, v in opt.state[model.weight].items()}
    opt.zero_grad()
    (model(torch.randn(4, 3)).sum() * float("nan")).backward()
    T.apply_gradients(model, opt)
    assert all(torch.equal(a, p) for a, p in zip(weights, model.parameters()))
    assert all(torch.equal(v, opt.state[model.weight][k]) for k, v in state.items())
    assert not hasattr(opt, "found_inf")
    opt.zero_grad()
    model(torch.randn(4, 3)).sum().backward()
    T.apply_gradients(model, opt)
    assert not torch.equal(weights[0], model.weight) and float(opt.state[model.weight]["step"]) == 2.0


def test_optimizer_step_eager_is_apply_gradients_and_refuses_a_graph_it_cannot_capture():
    """OptimizerStep without a graph: zero_grad drops the gradients, step() is apply_gradients (the same weights
    as calling it directly); a graph is refused with a clear error for a non-fused Adam and for CPU parameters."""
    def make():
        torch.manual_seed(0)
        return torch.nn.Linear(3, 2)

    direct, stepped = make(), make()
    opt_d, opt_s = (torch.optim.Adam(m.parameters(), lr=0.1) for m in (direct, stepped))
    stepper = T.OptimizerStep(stepped, opt_s)
    x = torch.randn(4, 3)
    for _ in range(3):
        opt_d.zero_grad(set_to_none=True)
        direct(x).pow(2).sum().backward()
        T.apply_gradients(direct, opt_d)
        stepper.zero_grad()
        assert all(p.grad is None for p in stepped.parameters())
        stepped(x).pow(2).sum().backward()
        stepper.step()
    assert all(torch.equal(a, b) for a, b in zip(direct.parameters(), stepped.parameters()))
    assert not torch.equal(make().weight, stepped.weight) and stepper.captures == 0
    with pytest.raises(ValueError, match="needs the fused Adam"):
        T.OptimizerStep(stepped, opt_s, graph=True)
    with pytest.raises(ValueError, match=r"must be on CUDA, some are on \['cpu'\]"):
        T.OptimizerStep(stepped, torch.optim.Adam(stepped.parameters(), lr=0.1, fused=True), graph=True)
