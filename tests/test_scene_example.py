"""The USD showcase runs end to end: scene in, batched refinement, refined scene out."""

import importlib.util
from pathlib import Path

import pytest

from repose_warp import geometry as G
from repose_warp import usd

from conftest import TEST_DEVICE

ROOT = Path(__file__).resolve().parents[1]


def test_refine_scene_example(tmp_path):
    spec = importlib.util.spec_from_file_location("refine_scene", ROOT / "examples" / "refine_scene.py")
    if not (ROOT / "examples" / "refine_scene.py").is_file():
        pytest.skip("examples/ not available next to the tests")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = tmp_path / "scene"
    assert example.main(["--out", str(out), "--width", "320", "--device", TEST_DEVICE]) == 0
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
        example.main(["--out", str(out), "--width", "320", "--device", TEST_DEVICE])
    assert (out / "scene_initial.usda").read_bytes() == before
