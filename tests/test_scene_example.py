"""The USD showcase runs end to end: scene in, batched refinement, refined scene out."""

import importlib.util
from pathlib import Path

import pytest

from repose_warp import geometry as G
from repose_warp import usd

from conftest import LINEMOD, TEST_DEVICE, linemod_path

ROOT = Path(__file__).resolve().parents[1]


def load_example():
    if not (ROOT / "examples" / "refine_scene.py").is_file():
        pytest.skip("examples/ not available next to the tests")
    spec = importlib.util.spec_from_file_location("refine_scene", ROOT / "examples" / "refine_scene.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


def test_refine_scene_example(tmp_path):
    example = load_example()
    out = tmp_path / "scene"
    assert example.main(["--mode", "exact", "--out", str(out), "--width", "320", "--device", TEST_DEVICE]) == 0
    truth = usd.load_scene(out / "scene_true.usda", width=320)
    initial = usd.load_scene(out / "scene_initial.usda", width=320)
    refined = usd.load_scene(out / "scene_refined.usda", width=320)
    assert refined.objects == truth.objects and len(truth.objects) == 3
    rot = {k: G.rotation_error_deg(s.poses[:, :3, :3], truth.poses[:, :3, :3]) for k, s in
           (("initial", initial), ("refined", refined))}
    trans = {k: G.translation_error(s.poses, truth.poses) for k, s in (("initial", initial), ("refined", refined))}
    assert (rot["refined"] < rot["initial"]).all() and rot["refined"].mean() < 0.5 * rot["initial"].mean()
    assert trans["refined"].mean() < trans["initial"].mean()
    assert (out / "overlay.png").read_bytes().startswith(b"\x89PNG")
    before = (out / "scene_initial.usda").read_bytes()
    with pytest.raises(SystemExit):  # never overwrites an earlier run
        example.main(["--mode", "exact", "--out", str(out), "--width", "320", "--device", TEST_DEVICE])
    assert (out / "scene_initial.usda").read_bytes() == before


def test_refine_scene_example_learned_from_the_rendered_image(tmp_path):
    """The default showcase with the shipped model: the camera image is rendered and named in the stage, the
    refinement reads only that image (the poses' errors are computed here from the stages it wrote), and the
    objects end closer to the truth on average over the first four scenes (seeds 0-3, 16 objects; one scene of
    four objects is too few to tell: with the shipped CPU model seed 0 alone ends farther, BENCHMARKS.md "The
    showcase with the 12 800-sample depth head")."""
    import torch

    from repose_warp import metrics, pretrained
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC

    pytest.importorskip("pxr")
    linemod_path(1)
    if not pretrained.available():
        pytest.skip("no shipped model in this installation")
    example = load_example()
    out = tmp_path / "scene"
    assert example.main(["--out", str(out), "--device", TEST_DEVICE]) == 0
    assert (out / "scene_image.png").read_bytes().startswith(b"\x89PNG") and (out / "refined.json").is_file()
    assert "scene_image.png" in (out / "scene_true.usda").read_text()
    assert "subLayers" in (out / "scene_refined.usda").read_text()  # a layer over the initial stage
    model = pretrained.load(pretrained.available()[0], "cpu", str(LINEMOD))

    def load_stages(folder):
        return {k: usd.load_scene(folder / f"scene_{k}.usda", width=480) for k in ("true", "initial", "refined")}

    stages = load_stages(out)
    assert stages["true"].image_size == (360, 480)  # the trained camera's size at its 0.75 scale
    names = [p.rsplit("/", 1)[-1] for p in stages["true"].objects]
    assert sorted(names) == sorted(model.meshes)
    assert not torch.allclose(stages["refined"].poses, stages["initial"].poses)

    def errors(stage):
        """(initial, refined) ADD(-S) of every object of a run, from the stages it wrote."""
        objects = [p.rsplit("/", 1)[-1] for p in stage["true"].objects]
        return [[float(metrics.add_or_add_s(stage[k].poses[b : b + 1], stage["true"].poses[b : b + 1],
                                            torch.tensor(model.meshes[n].vertices, dtype=torch.float64),
                                            n in LINEMOD_SYMMETRIC)) for b, n in enumerate(objects)]
                for k in ("initial", "refined")]

    initial, refined = errors(stages)
    for seed in (1, 2, 3):
        assert example.main(["--out", str(tmp_path / f"seed{seed}"), "--seed", str(seed), "--device", TEST_DEVICE]) == 0
        a, b = errors(load_stages(tmp_path / f"seed{seed}"))
        initial, refined = initial + a, refined + b
    assert len(refined) == 16 and sum(refined) < sum(initial)


def test_refine_scene_example_falls_back_to_exact_features(tmp_path, monkeypatch):
    """Without the LineMOD meshes, the default mode says why and refines exact features; --mode learned is a
    clear error."""
    pytest.importorskip("pxr")
    example = load_example()
    monkeypatch.setenv("REPOSE_WARP_DATA", str(tmp_path / "nothing"))
    out = tmp_path / "scene"
    assert example.main(["--out", str(out), "--width", "320", "--device", TEST_DEVICE]) == 0
    assert (out / "scene_refined.usda").is_file() and not (out / "scene_image.png").exists()
    with pytest.raises(SystemExit):
        example.main(["--mode", "learned", "--out", str(tmp_path / "other"), "--device", TEST_DEVICE])
    assert not (tmp_path / "other").exists()
