"""repose-warp eval: the protocol's numbers agree with a direct computation, and its report files are written."""

import json

import pytest
import torch

from repose_warp import evaluation, pretrained
from repose_warp import training as T

from conftest import LINEMOD, TEST_DEVICE, train_tiny_checkpoint


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    # coordinate textures: the ceiling test below measures the loop on the features it converges best on
    return train_tiny_checkpoint(tmp_path_factory.mktemp("run"), texture_init="coordinates")


def test_protocol_matches_a_direct_computation(checkpoint):
    """The 0-iteration row is the initial poses' ADD(-S) accuracy and mean, computed here independently."""
    from repose_warp import metrics as M
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator

    model = pretrained.from_checkpoint(str(checkpoint), TEST_DEVICE, str(LINEMOD))
    res = evaluation.evaluate_model(model, ["ape"], ["lm"], samples=6, iterations=(0, 2), seed=11, crop=64,
                                    batch_size=4, image_scale=0.5, progress=False)
    gen = SyntheticGenerator({"ape": model.meshes["ape"]}, "lm", (), LINEMOD_SYMMETRIC, 64, 11, TEST_DEVICE, 0.5)
    batches = [gen.batch(0, 4), gen.batch(1, 2)]
    e = torch.cat([T.add_errors(model.meshes, b.names, b.poses_init, b.poses_gt, b.symmetric).cpu() for b in batches])
    d = torch.cat([b.diameters.cpu() for b in batches])
    row0 = res["lm"]["ape"][0]
    assert row0["samples"] == 6
    assert row0["acc"] == pytest.approx(float(M.accuracy(e, d)))
    assert row0["mean_add_mm"] == pytest.approx(float(e.mean()) * 1e3, rel=1e-5)
    assert 0 <= res["lm"]["ape"][2]["acc"] <= 1 and res["lm"]["ape"][2]["ms_per_batch"] > 0


def test_eval_command_writes_the_report(checkpoint, tmp_path):
    out = tmp_path / "ev"
    assert evaluation.main(["--model", str(checkpoint), "--objects", "ape", "duck", "--presets", "lm",
                            "--samples", "2", "--batch-size", "2", "--crop", "64", "--image-scale", "0.5",
                            "--iterations", "0", "1", "--rgb-ablation", "--data", str(LINEMOD),
                            "--device", TEST_DEVICE, "--out", str(out)]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert report["results"]["missing"] == ["duck"] and set(report["results"]["learned"]["lm"]) == {"ape"}
    assert set(report["results"]["rgb"]["lm"]["ape"]) == {"initial", "refined"}
    text = (out / "eval.md").read_text()
    assert "| ape |" in text and "RGB ablation" in text and "without a model" in text
    assert (out / "accuracy_vs_iterations.png").read_bytes().startswith(b"\x89PNG")
    # without --objects: every object whose mesh is in --data, the unknown ones listed as missing
    assert evaluation.main(["--model", str(checkpoint), "--presets", "lm", "--samples", "1", "--batch-size", "1",
                            "--iterations", "0", "--data", str(LINEMOD), "--device", TEST_DEVICE,
                            "--out", str(tmp_path / "all")]) == 0
    everything = json.loads((tmp_path / "all" / "eval.json").read_text())["results"]
    from repose_warp.data.linemod import linemod_objects

    assert sorted(everything["missing"] + ["ape"]) == sorted(linemod_objects(str(LINEMOD)))


def test_truth_features_are_the_textures_rendered_at_the_ground_truth(checkpoint, tmp_path):
    """--features truth hands the LM the dense stage's target (an independent render here), and --set changes the
    model's loop options; a bad --set is a clear error."""
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator
    from repose_warp.render import render

    model = pretrained.from_checkpoint(str(checkpoint), TEST_DEVICE, str(LINEMOD))
    gen = SyntheticGenerator({"ape": model.meshes["ape"]}, "lm", (), LINEMOD_SYMMETRIC, 64, 11, TEST_DEVICE, 0.5)
    batch = gen.batch(0, 3)
    direct = render([model.meshes["ape"]] * 3, [model.textures["ape"]().detach()] * 3, batch.poses_gt, batch.K,
                    (64, 64))
    truth = evaluation.truth_features(model, batch)
    assert torch.allclose(truth, direct.features) and bool((truth.abs().sum(-1) > 0).any())
    out = tmp_path / "ev"
    args = ["--model", str(checkpoint), "--objects", "ape", "--presets", "lm", "--samples", "2", "--batch-size", "2",
            "--crop", "64", "--image-scale", "0.5", "--iterations", "0", "2", "--data", str(LINEMOD),
            "--device", TEST_DEVICE, "--out", str(out)]
    assert evaluation.main(args + ["--features", "truth", "--mask", "truth_hard", "--set", "region=mask_ring"]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert report["meta"]["features"] == "truth" and report["meta"]["refine_options"]["region"] == "mask_ring"
    assert "perfect U-Net" in (out / "eval.md").read_text()
    with pytest.raises(SystemExit):
        evaluation.main(args + ["--set", "regoin=auto"])
    with pytest.raises(ValueError, match="mask"):
        evaluation.evaluate_model(model, ["ape"], ["lm"], samples=1, mask="gt", progress=False)
    with pytest.raises(ValueError, match="features"):
        evaluation.evaluate_model(model, ["ape"], ["lm"], samples=1, features="oracle", progress=False)


def test_with_exact_features_the_auto_loop_refines_closer(checkpoint):
    """The ceiling measurement of BENCHMARKS.md in small: with F_inp = the model's textures at the truth and the
    true visible mask, the learned path's LM on region "auto" lowers the mean ADD(-S) and the median rotation
    error of `lm`-preset starts (on these samples "interior" doubles the mean ADD instead; not asserted)."""
    model = pretrained.from_checkpoint(str(checkpoint), TEST_DEVICE, str(LINEMOD))
    model.set_refine_options(region="auto")
    res = evaluation.evaluate_model(model, ["ape"], ["lm"], samples=32, iterations=(0, 5), seed=11, crop=64,
                                    batch_size=16, image_scale=0.5, progress=False, features="truth",
                                    mask="truth")["lm"]["ape"]
    assert res[5]["mean_add_mm"] < 0.85 * res[0]["mean_add_mm"]
    assert res[5]["median_rot_deg"] < 0.75 * res[0]["median_rot_deg"]
