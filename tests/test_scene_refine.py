"""repose-warp refine on a small BOP scene written here: a CSV -> refine -> CSV round trip, inputs untouched,
outputs never replaced, and malformed inputs as clear errors with nothing written."""

import hashlib
import json
import math

import numpy as np
import pytest
import torch

from repose_warp import bop
from repose_warp import geometry as G
from repose_warp.training.checkpoint import load_checkpoint

from conftest import LINEMOD, TEST_DEVICE, linemod_path, train_tiny_checkpoint


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Scene 000003: two 480x640 images of the ape and the duck (LineMOD camera), initial estimates perturbed by
    3 deg / 5 mm, plus a tiny checkpoint that knows only the ape."""
    from repose_warp.data.linemod import LINEMOD_K, linemod_meshes
    from repose_warp.images import write_png
    from repose_warp.render import render

    linemod_path(1)
    root = tmp_path_factory.mktemp("bop")
    folder = root / "000003"
    (folder / "rgb").mkdir(parents=True)
    meshes, _ = linemod_meshes(str(LINEMOD), ["ape", "duck"])
    gen = torch.Generator().manual_seed(3)
    cameras, rows = {}, []
    for im_id in (0, 7):
        poses = []
        for k, (name, x) in enumerate((("ape", -0.06), ("duck", 0.07))):
            T_ = G.look_at_pose([0.3 * math.cos(im_id + k), 0.3 * math.sin(im_id + k), 0.6], up=(0.0, 0.0, 1.0))
            T_[:3, 3] = torch.tensor([x, 0.02, 0.75])
            poses.append(T_)
        poses = torch.stack(poses).float()
        ms = [meshes["ape"], meshes["duck"]]
        r = render(ms, [torch.from_numpy(m.colors.copy()) for m in ms], poses, LINEMOD_K, (480, 640))
        bg = torch.tensor([0.4, 0.45, 0.5])  # both objects in one image (apart, so no depth order is needed)
        img = torch.where(r.mask[0, ..., None], r.features[0], torch.where(r.mask[1, ..., None], r.features[1], bg))
        write_png(str(folder / "rgb" / f"{im_id:06d}.png"), (img.clamp(0, 1).numpy() * 255).astype(np.uint8))
        cameras[str(im_id)] = {"cam_K": LINEMOD_K.flatten().tolist(), "depth_scale": 1.0}
        init = G.perturb_poses(poses.double(), 3.0, 0.005, generator=gen)
        for obj_id, p in zip((1, 9), init):
            rows.append(bop.Estimate(3, im_id, obj_id, 0.9, p.numpy(), 0.05))
    (folder / "scene_camera.json").write_text(json.dumps(cameras))
    csv_path = root / "initial.csv"
    bop.write_results(csv_path, rows)
    return folder, csv_path, train_tiny_checkpoint(root / "run"), rows


def digest(folder):
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_results_csv_round_trip(scene, tmp_path):
    _, csv_path, _, rows = scene
    back = bop.read_results(csv_path)
    assert [(e.scene_id, e.im_id, e.obj_id) for e in back] == [(e.scene_id, e.im_id, e.obj_id) for e in rows]
    for a, b in zip(back, rows):
        assert np.allclose(a.pose, b.pose, atol=1e-8) and a.time == pytest.approx(0.05)
    with pytest.raises(FileExistsError):
        bop.write_results(csv_path, rows)


def test_refine_bop_scene_writes_new_outputs_and_leaves_inputs(scene, tmp_path):
    from repose_warp import scene_refine

    folder, csv_path, ckpt, rows = scene
    before = digest(folder.parent)
    out = tmp_path / "out"
    code = scene_refine.main(["--bop", str(folder), "--estimates", str(csv_path), "--model", str(ckpt),
                              "--models", str(LINEMOD), "--out", str(out), "--overlays", "--device", TEST_DEVICE])
    assert code == 0
    assert digest(folder.parent) == before  # inputs byte for byte unchanged
    refined = bop.read_results(out / "refined.csv")
    trained_crop = load_checkpoint(str(ckpt), map_location="cpu")["config"]["crop"]
    assert json.loads((out / "refined.json").read_text())["crop"] == trained_crop  # --crop defaults to it
    assert [(e.im_id, e.obj_id) for e in refined] == [(e.im_id, e.obj_id) for e in rows]
    summary = json.loads((out / "refined.json").read_text())
    by_obj = {(r["im_id"], r["obj_id"]): r for r in summary["results"]}
    for e, r in zip(rows, refined):
        entry = by_obj[(e.im_id, e.obj_id)]
        assert r.time > 0 and entry["time_per_image_s"] == pytest.approx(r.time, rel=1e-5)
        if e.obj_id == 9:  # the model does not know the duck: passed through
            assert entry["status"] == "unknown-object" and np.allclose(r.pose, e.pose, atol=1e-6)
        else:
            assert entry["status"] in ("ok", "clipped", "singular", "empty")
            assert np.isfinite(r.pose).all() and np.allclose(entry["pose_initial"], e.pose)
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000003_000000.png", "000003_000007.png"]
    # a second run into the same folder replaces nothing
    with pytest.raises(FileExistsError):
        scene_refine.refine_bop_scene(str(folder), str(csv_path), None, str(LINEMOD), str(out))


def test_malformed_inputs_are_clear_errors_and_write_nothing(scene, tmp_path):
    from repose_warp import pretrained, scene_refine

    folder, csv_path, ckpt, rows = scene
    model = pretrained.from_checkpoint(str(ckpt), TEST_DEVICE, str(LINEMOD))
    out = tmp_path / "out"

    def run(scene_dir=folder, estimates=csv_path):
        return scene_refine.refine_bop_scene(str(scene_dir), str(estimates), model, str(LINEMOD), str(out),
                                             progress=False)

    bad = tmp_path / "bad.csv"
    text = csv_path.read_text().splitlines()
    fields = text[1].split(",")
    fields[4] = "1 0 0 0 1 0 0 0 2"  # not a rotation
    bad.write_text("\n".join([text[0], ",".join(fields)]) + "\n")
    with pytest.raises(ValueError, match="line 2: R is not a rotation"):
        run(estimates=bad)
    bad.write_text("scene_id,im_id,obj_id\n3,0,1\n")
    with pytest.raises(ValueError, match="missing column"):
        run(estimates=bad)
    fields = text[1].split(",")
    fields[2] = "42"  # an object id the models folder lacks
    bad.write_text("\n".join([text[0], ",".join(fields)]) + "\n")
    with pytest.raises(ValueError, match="object id 42"):
        run(estimates=bad)
    fields = text[1].split(",")
    fields[1] = "5"  # an image without a camera entry
    bad.write_text("\n".join([text[0], ",".join(fields)]) + "\n")
    with pytest.raises(ValueError, match="image 5 has no entry"):
        run(estimates=bad)
    import shutil

    broken = tmp_path / "000003"
    shutil.copytree(folder, broken)
    (broken / "rgb" / "000007.png").unlink()
    with pytest.raises(FileNotFoundError, match="no image 000007"):
        run(scene_dir=broken)
    (broken / "scene_camera.json").unlink()
    with pytest.raises(FileNotFoundError, match="no scene_camera.json"):
        run(scene_dir=broken)
    (broken / "scene_camera.json").write_text('{"0": {"cam_K": [1, 2, 3]}}')
    with pytest.raises(ValueError, match="cam_K must be 9 numbers"):
        run(scene_dir=broken)
    assert not out.exists()  # nothing was written by any failed run


def test_tracking_starts_from_the_previous_pose_unless_lost(scene, tmp_path):
    """--track: the second image's ape starts from the first image's refined ape; with a loss threshold no
    result can meet (IoU > 1), every tracked start is judged lost and restarts from the image's estimate."""
    from repose_warp import pretrained, scene_refine

    folder, csv_path, ckpt, rows = scene
    model = pretrained.from_checkpoint(str(ckpt), TEST_DEVICE, str(LINEMOD))
    kept = scene_refine.refine_bop_scene(str(folder), str(csv_path), model, str(LINEMOD), str(tmp_path / "a"),
                                         crop=128, progress=False, track=True, lost_iou=0.0)
    ape = [r for r in kept["results"] if r["obj_id"] == 1]
    assert kept["tracking"] and [r["start"] for r in ape] == ["estimate", "previous"]
    assert all(0.0 <= r["mask_agreement"] <= 1.0 for r in ape)
    lost = scene_refine.refine_bop_scene(str(folder), str(csv_path), model, str(LINEMOD), str(tmp_path / "b"),
                                         crop=128, progress=False, track=True, lost_iou=1.01)
    ape_lost = [r for r in lost["results"] if r["obj_id"] == 1]
    assert [r["start"] for r in ape_lost] == ["estimate", "estimate (lost)"]
    # the residual rule: a final cost above lost_cost also restarts (every cost is above 0); a loose one does not
    by_cost = scene_refine.refine_bop_scene(str(folder), str(csv_path), model, str(LINEMOD), str(tmp_path / "d"),
                                            crop=128, progress=False, track=True, lost_iou=0.0, lost_cost=0.0)
    assert [r["start"] for r in by_cost["results"] if r["obj_id"] == 1] == ["estimate", "estimate (lost)"]
    loose = scene_refine.refine_bop_scene(str(folder), str(csv_path), model, str(LINEMOD), str(tmp_path / "e"),
                                          crop=128, progress=False, track=True, lost_iou=0.0, lost_cost=1e30)
    assert [r["start"] for r in loose["results"] if r["obj_id"] == 1] == ["estimate", "previous"]
    # restarted from the estimate, the second image's result is the untracked run's
    plain = scene_refine.refine_bop_scene(str(folder), str(csv_path), model, str(LINEMOD), str(tmp_path / "c"),
                                          crop=128, progress=False, batch_images=1)
    second = [r for r in plain["results"] if r["obj_id"] == 1][1]
    assert np.allclose(ape_lost[1]["pose_refined"], second["pose_refined"], atol=1e-5)


def test_refine_usd_stage_writes_a_layer_over_the_input(scene, tmp_path):
    """A stage in centimetres, Z up: the LineMOD ape as a Mesh with repose:object, a camera with repose:image.
    The refined layer sublayers the input (left byte for byte), and opening it places the ape at the refined
    pose reported in refined.json; a stage without the attributes is a clear error."""
    pytest.importorskip("pxr")
    from pxr import Gf, Sdf, UsdGeom, Usd

    from repose_warp import pretrained, scene_refine, usd
    from repose_warp.data.linemod import linemod_meshes
    from repose_warp.images import write_png
    from repose_warp.render import render

    _, _, ckpt, _ = scene
    model = pretrained.from_checkpoint(str(ckpt), TEST_DEVICE, str(LINEMOD))
    ape = linemod_meshes(str(LINEMOD), ["ape"])[0]["ape"]
    path = tmp_path / "in" / "ape.usda"
    path.parent.mkdir()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    m = UsdGeom.Mesh.Define(stage, "/World/ape")
    m.CreatePointsAttr([Gf.Vec3f(*map(float, v * 100)) for v in ape.vertices])
    m.CreateFaceVertexCountsAttr([3] * ape.num_faces)
    m.CreateFaceVertexIndicesAttr(ape.faces.ravel().tolist())
    m.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    m.AddRotateXYZOp().Set(Gf.Vec3f(80.0, 5.0, 30.0))
    cam = UsdGeom.Camera.Define(stage, "/World/camera")
    cam.CreateFocalLengthAttr(30.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(27.0)
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(0.0, -60.0, 30.0), Gf.Vec3d(1.0, 2.0, 3.0), Gf.Vec3d(0, 0, 1))
    cam.AddTransformOp().Set(view.GetInverse())
    stage.GetRootLayer().Save()
    with pytest.raises(ValueError, match="no repose:image"):
        scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "x"))
    truth = usd.load_scene(str(path))
    r = render([ape], [torch.from_numpy(ape.colors.copy())], truth.poses.float(), truth.K.float(), truth.image_size)
    img = torch.where(r.mask[0, ..., None], r.features[0], torch.tensor([0.4, 0.45, 0.5]))
    write_png(str(path.parent / "frame.png"), (img.clamp(0, 1).numpy() * 255).astype(np.uint8))
    cam.GetPrim().CreateAttribute(usd.IMAGE_ATTRIBUTE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("frame.png"))
    with pytest.raises(ValueError, match="no Mesh prim has a repose:object"):
        stage.GetRootLayer().Save()
        scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "x"))
    m.GetPrim().CreateAttribute(usd.OBJECT_ATTRIBUTE, Sdf.ValueTypeNames.String).Set("ape")
    stage.GetRootLayer().Save()
    before = path.read_bytes()
    out = tmp_path / "out"
    summary = scene_refine.refine_usd_stage(str(path), model, str(out), overlays=True)
    assert path.read_bytes() == before and not (tmp_path / "x").exists()
    layer = out / "ape_refined.usda"
    assert "subLayers" in layer.read_text() and (out / "overlay.png").is_file()
    refined = usd.load_scene(str(layer))
    assert np.allclose(refined.poses[0].numpy(), summary["results"][0]["pose_refined"], atol=1e-5)
    assert np.allclose(usd.load_scene(str(path)).poses.numpy(), truth.poses.numpy())
    with pytest.raises(FileExistsError):
        scene_refine.refine_usd_stage(str(path), model, str(out))
    with pytest.raises(ValueError, match="layer_name"):
        scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "z"), layer_name="../up.usda")
    named = scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "z"), layer_name="mine.usda")
    assert named["layer"].endswith("mine.usda") and (tmp_path / "z" / "mine.usda").is_file()
    with pytest.raises(ValueError, match="--track needs a sequence"):
        scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "y"), track=True)
    assert not (tmp_path / "y").exists()


def test_refine_usd_sequence_tracks_and_writes_time_samples(scene, tmp_path):
    """A stage whose camera's repose:image is time-sampled (three frames, the ape moving, its authored pose a
    perturbed one per time): every time is refined, the layer holds one time sample per frame (opening it at a
    time places the ape at that time's refined pose), --track starts from the previous result (or from the
    stage's pose when lost), and a missing frame image is a clear error that writes nothing."""
    pytest.importorskip("pxr")
    from pxr import Gf, Sdf, UsdGeom, Usd

    from repose_warp import pretrained, scene_refine, usd
    from repose_warp.data.linemod import LINEMOD_K, linemod_meshes
    from repose_warp.images import write_png
    from repose_warp.render import render

    _, _, ckpt, _ = scene
    model = pretrained.from_checkpoint(str(ckpt), TEST_DEVICE, str(LINEMOD))
    ape = linemod_meshes(str(LINEMOD), ["ape"])[0]["ape"]
    folder = tmp_path / "in"
    folder.mkdir()
    path = folder / "seq.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    m = UsdGeom.Mesh.Define(stage, "/World/ape")
    m.CreatePointsAttr([Gf.Vec3f(*map(float, v)) for v in ape.vertices])
    m.CreateFaceVertexCountsAttr([3] * ape.num_faces)
    m.CreateFaceVertexIndicesAttr(ape.faces.ravel().tolist())
    m.GetPrim().CreateAttribute(usd.OBJECT_ATTRIBUTE, Sdf.ValueTypeNames.String).Set("ape")
    op = m.AddTransformOp()
    cam = UsdGeom.Camera.Define(stage, "/World/camera")  # at the origin: USD camera axes = diag(1,-1,-1) OpenCV
    cam.CreateFocalLengthAttr(float(LINEMOD_K[0, 0]) / 640 * 36.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(27.0)
    image_attr = cam.GetPrim().CreateAttribute(usd.IMAGE_ATTRIBUTE, Sdf.ValueTypeNames.Asset)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    gen = torch.Generator().manual_seed(11)
    times = [1.0, 2.0, 3.0]
    for n, t in enumerate(times):
        truth = G.look_at_pose([0.2 * math.cos(n / 4), 0.2 * math.sin(n / 4), 0.6], up=(0.0, 1.0, 0.0)).double()
        truth[:3, 3] = torch.tensor([0.01 * n, 0.0, 0.7], dtype=torch.float64)
        init = G.perturb_poses(truth[None], 3.0, 0.005, generator=gen)[0]
        op.Set(Gf.Matrix4d((flip @ init.numpy()).T.tolist()), Usd.TimeCode(t))
        image_attr.Set(Sdf.AssetPath(f"frame{n}.png"), Usd.TimeCode(t))
        scene_t = usd.load_scene(str(path), time=t) if n == 0 else scene_t
        r = render([ape], [torch.from_numpy(ape.colors.copy())], truth[None].float(), scene_t.K.float(), (480, 640))
        img = torch.where(r.mask[0, ..., None], r.features[0], torch.tensor([0.4, 0.45, 0.5]))
        write_png(str(folder / f"frame{n}.png"), (img.clamp(0, 1).numpy() * 255).astype(np.uint8))
    stage.GetRootLayer().Save()
    assert usd.sequence_times(str(path)) == times
    before = path.read_bytes()

    out = tmp_path / "track"
    summary = scene_refine.refine_usd_stage(str(path), model, str(out), crop=128, track=True, lost_iou=0.0,
                                            overlays=True, progress=False)
    assert path.read_bytes() == before
    assert [r["time"] for r in summary["results"]] == times and summary["times"] == times
    assert [r["start"] for r in summary["results"]] == ["stage", "previous", "previous"]
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    layer = out / "seq_refined.usda"
    for r in summary["results"]:
        refined = usd.load_scene(str(layer), time=r["time"])
        assert np.allclose(refined.poses[0].numpy(), r["pose_refined"], atol=1e-5)
        assert np.allclose(usd.load_scene(str(path), time=r["time"]).poses[0].numpy(), r["pose_initial"], atol=1e-6)
    # the tracked second frame started from the first frame's result, not from its own authored pose
    untracked = scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "plain"), crop=128, progress=False)
    assert [r["start"] for r in untracked["results"]] == ["stage"] * 3
    assert np.allclose(untracked["results"][0]["pose_refined"], summary["results"][0]["pose_refined"], atol=1e-6)
    assert not np.allclose(untracked["results"][1]["pose_refined"], summary["results"][1]["pose_refined"], atol=1e-6)
    lost = scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "lost"), crop=128, track=True,
                                         lost_iou=1.01, progress=False)
    assert [r["start"] for r in lost["results"]] == ["stage", "stage (lost)", "stage (lost)"]
    for a, b in zip(lost["results"], untracked["results"]):  # restarted from the stage: the untracked results
        assert np.allclose(a["pose_refined"], b["pose_refined"], atol=1e-5)
    (folder / "frame2.png").unlink()
    with pytest.raises(FileNotFoundError, match="at time 3"):
        scene_refine.refine_usd_stage(str(path), model, str(tmp_path / "missing"), crop=128, progress=False)
    assert not (tmp_path / "missing").exists()


def test_torchrun_shards_images_and_writes_the_single_process_outputs(scene, tmp_path):
    """Two gloo processes, one image each: rank 0 gathers and writes refined.csv / refined.json equal to the
    single-process run's except the measured times."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    folder, csv_path, ckpt, _ = scene
    root = Path(__file__).resolve().parents[1]
    args = ["--bop", str(folder), "--estimates", str(csv_path), "--model", str(ckpt), "--models", str(LINEMOD),
            "--crop", "128", "--device", "cpu"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(root))
    one = subprocess.run([sys.executable, "-m", "repose_warp.cli", "refine", *args, "--out", str(tmp_path / "one")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(29900 + (os.getpid() % 90)), "-m", "repose_warp.cli", "refine", *args,
                          "--out", str(tmp_path / "two")], env=env, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]

    a, b = bop.read_results(tmp_path / "one" / "refined.csv"), bop.read_results(tmp_path / "two" / "refined.csv")
    assert [(e.scene_id, e.im_id, e.obj_id, e.score) for e in a] == [(e.scene_id, e.im_id, e.obj_id, e.score) for e in b]
    for x, y in zip(a, b):  # up to floating-point order (one U-Net batch of two frames vs two of one)
        assert np.allclose(x.pose, y.pose, atol=1e-5)
    ja, jb = (json.loads((tmp_path / d / "refined.json").read_text()) for d in ("one", "two"))
    assert ja["images"] == jb["images"] == 2 and len(ja["results"]) == len(jb["results"])
    for x, y in zip(ja["results"], jb["results"]):
        assert {k: v for k, v in x.items() if not k.startswith(("pose", "cost", "time"))} == {
            k: v for k, v in y.items() if not k.startswith(("pose", "cost", "time"))}
        assert np.allclose(x["pose_refined"], y["pose_refined"], atol=1e-5)


def _local_iou_reference(rendered: np.ndarray, predicted: np.ndarray, margin: float) -> float:
    """Brute force: the box from the rendered mask's extreme pixels, grown by int(margin * extent) each side."""
    ys, xs = np.nonzero(rendered)
    if len(ys) == 0:
        return 0.0
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    dy, dx = int((y1 - y0) * margin), int((x1 - x0) * margin)
    box = np.zeros_like(rendered)
    box[max(0, y0 - dy) : y1 + dy, max(0, x0 - dx) : x1 + dx] = True
    inter = (rendered & predicted & box).sum()
    union = ((rendered | predicted) & box).sum()
    return inter / max(union, 1)


def test_local_mask_iou_matches_a_brute_force_reference_and_ignores_far_false_positives():
    from repose_warp.scene_refine import local_mask_iou

    rng = np.random.default_rng(3)
    rendered = np.zeros((5, 40, 50), bool)
    predicted = rng.random((5, 40, 50)) < 0.3
    rendered[0, 10:20, 15:30] = True
    rendered[1, 0:5, 45:50] = True  # at the corner: the box is clipped
    rendered[2, 12, 7] = True  # one pixel
    rendered[3] = rng.random((40, 50)) < 0.1  # scattered: the box spans most of the image
    # rendered[4] stays empty: agreement 0
    got = local_mask_iou(torch.from_numpy(rendered), torch.from_numpy(predicted)).numpy()
    want = [_local_iou_reference(r, p, 0.25) for r, p in zip(rendered, predicted)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[4] == 0.0
    # a perfect mask plus false positives far from the object: full agreement, where the plain IoU is low
    clean = np.zeros((1, 40, 50), bool)
    clean[0, 10:20, 15:30] = True
    noisy = clean.copy()
    noisy[0, 30:40, 35:50] = True
    iou = local_mask_iou(torch.from_numpy(clean), torch.from_numpy(noisy))
    assert float(iou) == 1.0
    # the silhouette slid off the mask by half its width: the agreement falls
    moved = np.roll(clean, 7, axis=2)
    assert float(local_mask_iou(torch.from_numpy(moved), torch.from_numpy(noisy))) < 0.6
