"""Shipped weights: export of a checkpoint into float16 parts, safe loading, and (where weights ship) that each
shipped model refines a held-out synthetic sample of its objects closer to the truth than its initial pose."""

import hashlib
import json

import pytest
import torch

from repose_warp import pretrained
from repose_warp import training as T

from conftest import LINEMOD, TEST_DEVICE, linemod_path, train_tiny_checkpoint


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    path = train_tiny_checkpoint(tmp_path_factory.mktemp("run"))
    return path, pretrained.from_checkpoint(str(path), TEST_DEVICE, str(LINEMOD))


def test_export_splits_checks_and_loads(tiny_checkpoint, tmp_path, monkeypatch):
    path, trained = tiny_checkpoint
    monkeypatch.setattr(pretrained, "PART_BYTES", 100_000)  # small parts: several files for this small model
    entry = pretrained.export(str(path), "tiny", str(tmp_path), training={"card": "cpu"})
    assert len(entry["files"]) >= 2 and all((tmp_path / f).stat().st_size <= 100_000 for f in entry["files"])
    assert pretrained.available(str(tmp_path)) == ["tiny"]
    assert pretrained.objects(str(tmp_path)) == {"ape": "tiny"}
    assert pretrained.info("ape", str(tmp_path))["name"] == "tiny"
    model = pretrained.load("ape", device=TEST_DEVICE, models_dir=str(LINEMOD), folder=str(tmp_path))
    assert not model.training and sorted(model.meshes) == ["ape"]
    for (k, v), (k2, v2) in zip(model.state_dict().items(), trained.state_dict().items()):
        assert k == k2
        expected = v2.half().float() if v2.is_floating_point() else v2
        assert torch.equal(v.cpu(), expected.cpu()), k
    with pytest.raises(ValueError, match="no model or object named"):
        pretrained.info("teapot", str(tmp_path))
    # a smaller re-export of the same name removes the parts it no longer needs
    monkeypatch.setattr(pretrained, "PART_BYTES", 16 * 2**20)
    entry = pretrained.export(str(path), "tiny", str(tmp_path))
    assert entry["files"] == ["tiny.pt.000"] and sorted(p.name for p in tmp_path.glob("tiny.pt.*")) == ["tiny.pt.000"]


def test_export_command_reads_training_as_text_or_file_and_refuses_what_is_not_a_json_object(
        tiny_checkpoint, tmp_path, capsys):
    path, _ = tiny_checkpoint
    record = tmp_path / "training.json"
    record.write_text(json.dumps({"card": "from a file"}))
    base = ["export", str(path), "--name", "tiny", "--folder", str(tmp_path)]
    assert pretrained.main(base + ["--training", str(record)]) == 0
    assert pretrained.info("tiny", str(tmp_path))["training"]["card"] == "from a file"
    assert pretrained.main(base + ["--training", '{"card": "as text"}']) == 0
    assert pretrained.info("tiny", str(tmp_path))["training"]["card"] == "as text"
    manifest = (tmp_path / "manifest.json").read_bytes()
    for args, message in ((["--training", "card: cpu"], "--training: the text is not JSON"),
                          (["--training", "[1, 2]"], "--training: expected a JSON object, got list"),
                          (["--evaluation", str(tmp_path / "missing.json")], "--evaluation: no such file"),
                          (["--evaluation", str(record.with_name("bad.json"))], "--evaluation: the file")):
        if "bad.json" in args[-1]:
            record.with_name("bad.json").write_text("{not json")
        with pytest.raises(SystemExit):
            pretrained.main(base + args)
        assert message in capsys.readouterr().err
        assert (tmp_path / "manifest.json").read_bytes() == manifest  # nothing written on a refused call


def test_damaged_or_crafted_weights_are_refused(tiny_checkpoint, tmp_path):
    path, _ = tiny_checkpoint
    pretrained.export(str(path), "tiny", str(tmp_path))
    part = tmp_path / "tiny.pt.000"
    blob = part.read_bytes()
    part.write_bytes(blob[:-10])
    with pytest.raises(ValueError, match="checksum"):
        pretrained.load("tiny", TEST_DEVICE, str(LINEMOD), str(tmp_path))

    class Evil:
        def __reduce__(self):
            return (open, (str(tmp_path / "pwned"), "w"))

    import io

    buf = io.BytesIO()
    torch.save({"unet.head.weight": Evil()}, buf)
    part.write_bytes(buf.getvalue())
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["tiny"]["sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()  # even with a matching checksum
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="refused without running it"):
        pretrained.load("tiny", TEST_DEVICE, str(LINEMOD), str(tmp_path))
    assert not (tmp_path / "pwned").exists()



def test_default_and_object_lookup_follow_the_device(tiny_checkpoint, tmp_path):
    """Two models that know the ape, one meant for the CPU and one for CUDA: ``default`` and the lookup by object
    name pick the one of the device's kind; a model that says nothing is the fallback."""
    path, _ = tiny_checkpoint
    with pytest.raises(ValueError, match="ships no model"):
        pretrained.default("cpu", str(tmp_path))
    pretrained.export(str(path), "plain", str(tmp_path))
    assert pretrained.default("cpu", str(tmp_path)) == pretrained.default("cuda", str(tmp_path)) == "plain"
    pretrained.export(str(path), "b_gpu", str(tmp_path), training={"device": "cuda"})
    pretrained.export(str(path), "c_cpu", str(tmp_path), training={"device": "cpu"})
    assert pretrained.available(str(tmp_path)) == ["b_gpu", "c_cpu", "plain"]
    assert pretrained.default("cpu", str(tmp_path)) == "c_cpu"
    assert pretrained.default(torch.device("cuda", 0), str(tmp_path)) == "b_gpu"
    assert pretrained.objects(str(tmp_path), "cpu") == {"ape": "c_cpu"}
    assert pretrained.objects(str(tmp_path), "cuda") == {"ape": "b_gpu"}
    assert pretrained.info("ape", str(tmp_path), "cpu")["name"] == "c_cpu"
    model = pretrained.load("ape", device="cpu", models_dir=str(LINEMOD), folder=str(tmp_path))
    assert sorted(model.meshes) == ["ape"]


def test_shipped_models_name_their_device():
    """Every shipped model says which kind of device it is meant for, and each kind has one (the README's
    commands rely on it: the CPU demo must not pick the GPU model)."""
    kinds = [pretrained.info(n)["training"].get("device") for n in pretrained.available()]
    assert all(k in ("cpu", "cuda") for k in kinds), kinds
    if pretrained.available():
        assert pretrained.info(pretrained.default("cpu"))["training"]["device"] == "cpu"

@pytest.mark.parametrize("name", pretrained.available() or [pytest.param("none", marks=pytest.mark.skip(
    reason="this checkout ships no pretrained weights (repose_warp/pretrained/manifest.json)"))])
def test_shipped_model_refines_closer_than_its_input(name):
    """Each object of each shipped model: 32 held-out synthetic crops of the model's size (a seed neither training
    nor calibration used, 'lm' preset); the refined mean and median ADD(-S) are below the initial ones (8 crops
    are too few: one unlucky batch of the ape's ends worse on average, BENCHMARKS.md "Step gains")."""
    from repose_warp.data.linemod import LINEMOD_SYMMETRIC
    from repose_warp.data.synthetic import SyntheticGenerator

    linemod_path(1)
    model = pretrained.load(name, device=TEST_DEVICE, models_dir=str(LINEMOD))
    for obj in sorted(model.meshes):
        gen = SyntheticGenerator({obj: model.meshes[obj]}, "lm", (), LINEMOD_SYMMETRIC, model.input_crop, 777,
                                 TEST_DEVICE, model.input_image_scale)
        batch = gen.batch(0, 32)
        with torch.no_grad():
            out = model(batch.images, batch.names, batch.poses_init, batch.K)
        before = T.add_errors(model.meshes, batch.names, batch.poses_init, batch.poses_gt, batch.symmetric)
        after = T.add_errors(model.meshes, batch.names, out.poses, batch.poses_gt, batch.symmetric)
        assert float(after.mean()) < float(before.mean()), (obj, before.tolist(), after.tolist())
        assert float(after.median()) < float(before.median()), (obj, before.tolist(), after.tolist())


def test_demo_learned_writes_an_overlay(tiny_checkpoint, tmp_path):
    from repose_warp import demo

    path, _ = tiny_checkpoint
    out = tmp_path / "learned.png"
    res = demo.run_learned(str(path), "ape", count=2, device=TEST_DEVICE, models_dir=str(LINEMOD), out=str(out))
    assert res["object"] == "ape" and res["before"].shape == (2,) and res["after"].shape == (2,)
    assert out.read_bytes().startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="the model refines"):
        demo.run_learned(str(path), "duck", count=1, device=TEST_DEVICE, models_dir=str(LINEMOD), out=str(out))
    code = demo.main(["--learned", "--model", str(path), "--batch", "1", "--device", TEST_DEVICE, "--data",
                      str(LINEMOD), "--out", str(tmp_path / "cli.png")])
    assert code == 0 and (tmp_path / "cli.png").is_file()


def test_module_command_lists_the_shipped_models():
    """``python -m repose_warp.pretrained list`` (the command the README gives) runs and names every shipped model."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "repose_warp.pretrained", "list"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    for name in pretrained.available():
        assert name in out.stderr + out.stdout
