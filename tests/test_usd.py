"""USD scenes: camera/pose conversion against Gf's own projection, round trips, errors."""

from pathlib import Path

import numpy as np
import pytest
import torch

from repose_warp import geometry as G
from repose_warp import usd

from conftest import DATA

CUBE = DATA / "usd" / "common" / "animated_cube_translation.usda"


def gf_pixels(stage_path, camera, prim, time, size):
    """Project the prim's points with Gf.Frustum's view and projection matrices (row vectors), to pixels."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(stage_path))
    tc = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    frustum = UsdGeom.Camera(stage.GetPrimAtPath(camera)).GetCamera(tc).frustum
    vp = np.array(frustum.ComputeViewMatrix()) @ np.array(frustum.ComputeProjectionMatrix())
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim))
    pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
    world = np.c_[pts, np.ones(len(pts))] @ np.array(UsdGeom.Xformable(mesh.GetPrim()).ComputeLocalToWorldTransform(tc))
    clip = world @ vp
    ndc = clip[:, :3] / clip[:, 3:]
    H, W = size
    return np.stack([(ndc[:, 0] + 1) / 2 * W - 0.5, (1 - ndc[:, 1]) / 2 * H - 0.5], 1)


def make_stage(path: Path, offsets=(0.0, 0.0), meters_per_unit=1.0):
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/World")
    root.AddRotateXYZOp().Set(Gf.Vec3f(10, -20, 5))
    for k, (x, y) in enumerate([(0.0, 0.0), (0.15, -0.05)]):
        m = UsdGeom.Mesh.Define(stage, f"/World/obj{k}")
        m.CreatePointsAttr([(-0.05, -0.04, -0.03), (0.05, -0.04, -0.03), (0.0, 0.06, -0.03), (0.0, 0.0, 0.05)])
        m.CreateFaceVertexCountsAttr([3, 3, 3, 3])
        m.CreateFaceVertexIndicesAttr([0, 2, 1, 0, 1, 3, 1, 2, 3, 2, 0, 3])
        m.AddTranslateOp().Set(Gf.Vec3d(x / meters_per_unit, y / meters_per_unit, 0))
        m.AddRotateXYZOp().Set(Gf.Vec3f(30 * k, 15, -40))
    cam = UsdGeom.Camera.Define(stage, "/World/cam")
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateHorizontalApertureOffsetAttr(offsets[0])
    cam.CreateVerticalApertureOffsetAttr(offsets[1])
    eye = Gf.Vec3d(0.1, -0.2, 0.9) / meters_per_unit
    view = Gf.Matrix4d().SetLookAt(eye, Gf.Vec3d(0, 0, 0), Gf.Vec3d(0, 1, 0))
    cam.AddTransformOp().Set(view.GetInverse())
    stage.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("offsets, mpu", [((0.0, 0.0), 1.0), ((1.5, -0.8), 0.01)])
def test_intrinsics_and_poses_match_gf_projection(tmp_path, offsets, mpu):
    path = make_stage(tmp_path / "scene.usda", offsets, mpu)
    scene = usd.load_scene(path, width=480)
    assert scene.image_size == (320, 480) and scene.objects == ["/World/obj0", "/World/obj1"]
    for b, prim in enumerate(scene.objects):
        ours = G.project_points(torch.tensor(scene.meshes[b].vertices, dtype=torch.float64)[None], scene.poses[b : b + 1],
                                scene.K)[0].numpy()
        ref = gf_pixels(path, scene.camera, prim, None, scene.image_size)
        assert np.abs(ours - ref).max() < 1e-3, f"{prim}: {np.abs(ours - ref).max():.2e} px off Gf's projection"
        assert (scene.poses[b, 2, 3] > 0).all()  # in front of the OpenCV camera
        assert abs(np.linalg.det(scene.poses[b, :3, :3].numpy()) - 1) < 1e-9


def test_real_stage_with_animation_and_centimetres():
    if not CUBE.is_file():
        pytest.skip(f"USD data not found at {CUBE}")
    for time in (0.0, 50.0):
        scene = usd.load_scene(CUBE, time=time)
        ours = G.project_points(torch.tensor(scene.meshes[0].vertices, dtype=torch.float64)[None], scene.poses, scene.K)[0]
        ref = gf_pixels(CUBE, scene.camera, scene.objects[0], time, scene.image_size)
        assert np.abs(ours.numpy() - ref).max() < 1e-3
    assert scene.meters_per_unit == 0.01 and abs(float(scene.poses[0, 2, 3]) - 11.29) < 0.01  # metres


def test_round_trip_and_no_overwrite(tmp_path):
    path = make_stage(tmp_path / "scene.usda", (0.5, 0.2), 0.01)
    before = path.read_bytes()
    scene = usd.load_scene(path)
    moved = G.perturb_poses(scene.poses, 3.0, 0.01, generator=torch.Generator().manual_seed(0))
    out = usd.write_refined_poses(scene, moved, tmp_path / "refined.usda")
    again = usd.load_scene(out)
    assert torch.allclose(again.poses, moved, atol=1e-9)
    assert path.read_bytes() == before, "the input stage must not change"
    with pytest.raises(FileExistsError):
        usd.write_refined_poses(scene, moved, out)
    with pytest.raises(ValueError, match="input stage"):
        usd.write_refined_poses(scene, moved, path, overwrite=True)
    with pytest.raises(ValueError, match="poses"):
        usd.write_refined_poses(scene, moved[:1], tmp_path / "x.usda")


def test_scene_errors(tmp_path):
    path = make_stage(tmp_path / "scene.usda")
    with pytest.raises(FileNotFoundError):
        usd.load_scene(tmp_path / "missing.usda")
    with pytest.raises(ValueError, match="not a Camera"):
        usd.load_scene(path, camera="/World/obj0")
    with pytest.raises(ValueError, match="not a Mesh"):
        usd.load_scene(path, objects=["/World/cam"])
    with pytest.raises(ValueError, match="no prim"):
        usd.load_scene(path, objects=["/World/nothing"])
    empty = tmp_path / "empty.usda"
    empty.write_text('#usda 1.0\ndef Xform "root"\n{\n}\n')
    with pytest.raises(ValueError, match="no Camera"):
        usd.load_scene(empty)
