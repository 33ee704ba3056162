"""USD scenes in and out: meshes, a camera and object poses -> OpenCV K and object-to-camera T, and back.

Conventions converted here:

* USD cameras look down -Z with +Y up; OpenCV cameras look down +Z with +Y down:
  ``X_cv = diag(1, -1, -1) X_usd_camera``.
* Intrinsics from ``focalLength`` and the apertures (the same units; USD's convention is tenths of a scene
  unit, but only their ratios matter): ``fx = focalLength / horizontalAperture * W``,
  ``fy = focalLength / verticalAperture * H``, principal point at the image centre moved by the aperture
  offsets, with the centre of the top-left pixel at (0, 0). ``H`` defaults to ``W * vAp / hAp`` (square pixels).
* Stage units: ``metersPerUnit`` scales points and translations to metres.
* Gf matrices act on row vectors (``p' = p M``): a column-vector pose ``T`` is ``M = T^T``.

Outputs are written to a new file through a temporary file and a rename; the input stage is never modified.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch

from .files import atomic_output
from .mesh import Mesh, make_mesh

__all__ = ["UsdScene", "load_scene", "write_refined_poses", "write_pose_layer", "write_pose_samples", "sequence_times",
           "repose_attributes", "camera_intrinsics", "load_usd_mesh", "open_usd_stage", "find_usd_prim"]

_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def _usd_error_text(exc) -> str:
    """The messages of a ``Tf.ErrorException`` (USD quotes each after its C++ location), joined."""
    found = []
    for chunk in str(exc).split("Error in ")[1:]:
        _, sep, message = chunk.partition(" : '")
        if sep:
            found.append(message.strip().removesuffix("'").strip())
    return "; ".join(found) if found else str(exc).strip()


def open_usd_stage(path: str | os.PathLike):
    """Open a USD stage with clear errors: FileNotFoundError for a missing file, ValueError naming the file for
    an empty file, a file of another format or a syntax error (USD's own ``Tf.ErrorException`` is not leaked)."""
    from pxr import Sdf, Tf, Usd

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"USD file not found: {path}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: empty file, not a USD stage")
    if Sdf.FileFormat.FindByExtension(os.path.splitext(path)[1].lstrip(".")) is None:
        raise ValueError(f"{path}: not a USD file (expected .usd, .usda, .usdc or .usdz)")
    try:
        stage = Usd.Stage.Open(path)
    except Tf.ErrorException as exc:
        raise ValueError(f"{path}: could not read the USD stage: {_usd_error_text(exc)}") from None
    if stage is None:
        raise ValueError(f"{path}: could not open the USD stage")
    return stage


def find_usd_prim(stage, prim_path: str | None, kind: str):
    """The prim at ``prim_path`` (checked to be a ``UsdGeom.<kind>``), or the first such prim when None."""
    from pxr import UsdGeom

    schema = getattr(UsdGeom, kind)
    where = stage.GetRootLayer().identifier
    if prim_path is None:
        prim = next((p for p in stage.Traverse() if p.IsA(schema)), None)
        if prim is None:
            raise ValueError(f"{where}: no UsdGeom.{kind} prim in the stage: no {kind} to use (pass its path)")
        return prim
    prim = stage.GetPrimAtPath(prim_path)
    if not prim.IsValid():
        raise ValueError(f"{where}: no prim at {prim_path}")
    if not prim.IsA(schema):
        raise ValueError(f"{where}: prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a {kind}")
    return prim


def mesh_from_usd_prim(prim, scale: float, time=None) -> Mesh:
    """A ``UsdGeom.Mesh`` prim's local points and faces as a :class:`Mesh` (polygons fan-triangulated)."""
    from pxr import Usd, UsdGeom

    tc = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    mesh = UsdGeom.Mesh(prim)
    where = f"{prim.GetStage().GetRootLayer().identifier}:{prim.GetPath()}"
    points = np.asarray(mesh.GetPointsAttr().Get(tc) or [], dtype=np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(tc) or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], dtype=np.int64)
    if points.size == 0 or counts.size == 0:
        raise ValueError(f"{where}: mesh has no points or faces")
    if counts.sum() != indices.size or counts.min() < 3:
        raise ValueError(f"{where}: inconsistent faceVertexCounts/faceVertexIndices")
    if (counts == 3).all():
        faces = indices.reshape(-1, 3)
    else:  # fan-triangulate polygons: (i0, i1, i2), (i0, i2, i3), ...
        starts = np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts - 2)
        corner = np.arange(starts.size) - np.repeat(np.cumsum(counts - 2) - (counts - 2), counts - 2)
        faces = np.stack([indices[starts], indices[starts + corner + 1], indices[starts + corner + 2]], 1)
    return make_mesh(points, faces, name=str(prim.GetPath()), scale=scale)


def load_usd_mesh(path: str | os.PathLike, prim_path: str | None = None, scale: float | None = None) -> Mesh:
    """Load one ``UsdGeom.Mesh`` prim (its local points, not its transform) as a triangle mesh.

    Args:
        path: USD layer (.usd, .usda, .usdc).
        prim_path: the mesh prim; by default the first ``Mesh`` prim found in the stage.
        scale: factor to metres; by default the stage's ``metersPerUnit``.

    Polygons with more than three vertices are fan-triangulated.

    Raises:
        FileNotFoundError, ValueError: missing file, missing or non-mesh prim, invalid geometry.
    """
    from pxr import UsdGeom

    stage = open_usd_stage(path)
    prim = find_usd_prim(stage, prim_path, "Mesh")
    if scale is None:
        scale = float(UsdGeom.GetStageMetersPerUnit(stage))
    return mesh_from_usd_prim(prim, scale)


@dataclass
class UsdScene:
    """A camera view of mesh objects read from a USD stage.

    Attributes:
        path: the stage file. camera: the camera prim path. time: the time code read.
        objects: mesh prim paths, in batch order. meshes: their meshes (local frame, metres).
        poses: (B, 4, 4) float64 object-to-camera (OpenCV) poses, metres.
        K: (3, 3) float64 intrinsics for ``image_size``; image_size: (H, W).
        meters_per_unit: the stage's unit.
    """

    path: str
    camera: str
    time: float | None
    objects: list
    meshes: list
    poses: torch.Tensor
    K: torch.Tensor
    image_size: tuple
    meters_per_unit: float
    camera_to_world: np.ndarray = field(repr=False, default=None)  # 4x4, column-vector, stage units


def _time_code(time):
    from pxr import Usd

    return Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)


def _column(m) -> np.ndarray:
    return np.array(m, dtype=np.float64).T  # Gf row-vector matrix -> column-vector matrix


def camera_intrinsics(gf_camera, width: int, height: int | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """(K, (H, W)) of a ``Gf.Camera`` for an image ``width`` pixels wide (OpenCV pixel convention)."""
    from pxr import Gf

    if gf_camera.projection != Gf.Camera.Perspective:
        raise ValueError("camera: only perspective cameras are supported")
    h_ap, v_ap = gf_camera.horizontalAperture, gf_camera.verticalAperture
    if not (h_ap > 0 and v_ap > 0 and gf_camera.focalLength > 0):
        raise ValueError("camera: focalLength and apertures must be positive")
    W = int(width)
    H = int(round(W * v_ap / h_ap)) if height is None else int(height)
    fx = gf_camera.focalLength / h_ap * W
    fy = gf_camera.focalLength / v_ap * H
    cx = W / 2 - 0.5 - gf_camera.horizontalApertureOffset / h_ap * W
    cy = H / 2 - 0.5 + gf_camera.verticalApertureOffset / v_ap * H
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), (H, W)


def _positive_int(value, arg: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{arg}: expected a positive integer (pixels), got {value!r}")
    return int(value)


def load_scene(path: str | os.PathLike, camera: str | None = None, objects: list | None = None,
               width: int = 640, height: int | None = None, time: float | None = None, K=None,
               camera_to_world=None) -> UsdScene:
    """Read meshes, a camera and the object poses relative to it.

    Args:
        path: USD stage.
        camera: camera prim path (default: the first Camera prim).
        objects: mesh prim paths (default: every Mesh prim).
        width, height: image size in pixels (height default: from the camera's aperture ratio, or ``width``'s
            image when ``K`` is given and no height: then it is required).
        time: time code (default: the default time).
        K: (3, 3) intrinsics in pixels, for a stage without a camera (or to override its intrinsics).
        camera_to_world: 4x4 column-vector transform (stage units, USD camera axes: -Z forward, +Y up) of the
            camera, for a stage without a camera; default identity (the camera at the world origin).

    Raises:
        FileNotFoundError / ValueError: missing or unreadable file, no camera (and no ``K``), bad sizes, missing or
        non-mesh prims, invalid meshes, sheared transforms.
    """
    from pxr import UsdGeom

    width = _positive_int(width, "width")
    if height is not None:
        height = _positive_int(height, "height")
    stage = open_usd_stage(path)
    path = os.fspath(path)
    tc = _time_code(time)
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    has_camera = camera is not None or any(p.IsA(UsdGeom.Camera) for p in stage.Traverse())
    if has_camera:
        cam_prim = find_usd_prim(stage, camera, "Camera")
        gf_cam = UsdGeom.Camera(cam_prim).GetCamera(tc)
        K_cam, size = camera_intrinsics(gf_cam, width, height)
        cam_to_world = _column(gf_cam.transform) if camera_to_world is None else np.asarray(camera_to_world, float)
        camera_name = str(cam_prim.GetPath())
    elif K is None:
        raise ValueError(f"{path}: no Camera prim (UsdGeom.Camera) in the stage; pass K (3x3 pixels) and the image size "
                         f"(and camera_to_world if the camera is not at the world origin)")
    else:
        if height is None:
            raise ValueError("height: required with K for a stage without a camera")
        size, K_cam, camera_name = (height, width), None, ""
        cam_to_world = np.eye(4) if camera_to_world is None else np.asarray(camera_to_world, dtype=np.float64)
    if cam_to_world.shape != (4, 4) or not np.isfinite(cam_to_world).all():
        raise ValueError(f"camera_to_world: expected a finite 4x4 matrix, got shape {cam_to_world.shape}")
    if K is not None:
        from ._checks import check_intrinsics

        K = check_intrinsics(torch.as_tensor(K, dtype=torch.float64), 1)[0].numpy()
    else:
        K = K_cam
    world_to_cv = _FLIP @ np.linalg.inv(cam_to_world)
    if objects is None:
        prims = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
        if not prims:
            raise ValueError(f"{path}: no Mesh prims in the stage")
    else:
        prims = [find_usd_prim(stage, o, "Mesh") for o in objects]
    meshes, poses = [], []
    for p in prims:
        local = mesh_from_usd_prim(p, mpu, time)
        obj_to_world = _column(UsdGeom.Xformable(p).ComputeLocalToWorldTransform(tc))
        T = world_to_cv @ obj_to_world  # stage units; the mesh's points were scaled to metres
        R, t = T[:3, :3], T[:3, 3] * mpu
        scale = np.cbrt(abs(np.linalg.det(R)))
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"{path}: {p.GetPath()} has a degenerate transform")
        # scaled xforms: bake the scale into the mesh, keep a rigid pose
        if abs(scale - 1) > 1e-6:
            local = make_mesh(local.vertices.astype(np.float64) * scale, local.faces, local.colors, local.name)
        Rn = R / scale
        if np.abs(Rn @ Rn.T - np.eye(3)).max() > 1e-4:
            raise ValueError(f"{path}: {p.GetPath()} has a sheared or non-uniformly scaled transform")
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Rn, t
        meshes.append(local)
        poses.append(pose)
    return UsdScene(path=path, camera=camera_name, time=time, objects=[str(p.GetPath()) for p in prims],
                    meshes=meshes, poses=torch.tensor(np.stack(poses)), K=torch.tensor(K), image_size=size,
                    meters_per_unit=mpu, camera_to_world=cam_to_world)


def _local_transform(prim, pose, scene: UsdScene, tc) -> np.ndarray:
    """The 4x4 column-vector local transform (stage units) that puts ``prim`` at the object-to-camera ``pose``
    (metres, OpenCV) of ``scene``'s camera at time ``tc``, keeping the prim's current world scale."""
    from pxr import UsdGeom

    old = _column(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc))
    scale = np.cbrt(abs(np.linalg.det(old[:3, :3])))
    T = np.array(pose, dtype=np.float64)
    T[:3, 3] = T[:3, 3] / scene.meters_per_unit
    T[:3, :3] = T[:3, :3] * scale
    world = scene.camera_to_world @ _FLIP @ T
    parent = prim.GetParent()
    parent_m = _column(UsdGeom.Xformable(parent).ComputeLocalToWorldTransform(tc)) \
        if parent and parent.IsA(UsdGeom.Xformable) else np.eye(4)
    return np.linalg.inv(parent_m) @ world


def write_refined_poses(scene: UsdScene, poses: torch.Tensor, out_path: str | os.PathLike,
                        overwrite: bool = False) -> str:
    """Write a copy of ``scene.path`` with each object's transform set from refined object-to-camera poses.

    The stage is flattened into one new layer at ``out_path`` (the input is never touched); each object gets a
    single ``xformOp:transform`` at the scene's time (default time if None) that places it at
    ``camera_to_world * diag(1,-1,-1) * T_refined`` (keeping its scale). Atomic: temporary file + rename.
    """
    from pxr import Gf, Usd, UsdGeom

    out_path = os.fspath(out_path)
    if os.path.abspath(out_path) == os.path.abspath(scene.path):
        raise ValueError("out_path: refusing to overwrite the input stage")
    if os.path.exists(out_path) and not overwrite:
        raise FileExistsError(f"{out_path} exists; choose another output path (nothing was overwritten)")
    poses = torch.as_tensor(poses, dtype=torch.float64).detach().cpu()
    if tuple(poses.shape) != (len(scene.objects), 4, 4):
        raise ValueError(f"poses: expected shape ({len(scene.objects)}, 4, 4), got {tuple(poses.shape)}")
    from ._checks import check_poses

    check_poses(poses, arg="poses")  # finite and rigid: a scaled or sheared pose would corrupt the stage
    poses = poses.numpy()
    stage = open_usd_stage(scene.path)
    tc = _time_code(scene.time)
    flat = Usd.Stage.Open(stage.Flatten())
    for prim_path, pose in zip(scene.objects, poses):
        prim = flat.GetPrimAtPath(prim_path)
        xf = UsdGeom.Xformable(prim)
        local = _local_transform(prim, pose, scene, tc)
        xf.ClearXformOpOrder()
        for attr in prim.GetAttributes():
            if attr.GetName().startswith("xformOp:"):
                prim.RemoveProperty(attr.GetName())
        xf.AddTransformOp().Set(Gf.Matrix4d(local.T.tolist()), tc if scene.time is not None else Usd.TimeCode.Default())
    # the temporary's extension picks USD's file format
    with atomic_output(out_path, overwrite, suffix=os.path.splitext(out_path)[1] or ".usda") as tmp:
        flat.GetRootLayer().Export(tmp)
    return out_path


# repose-warp's attributes on a stage (the namespaced schema read by `repose-warp refine --usd`)
IMAGE_ATTRIBUTE = "repose:image"  # on the camera prim: asset path of the RGB image it saw (relative to the stage)
OBJECT_ATTRIBUTE = "repose:object"  # on a Mesh prim: the model's object name (e.g. "ape"); others are not refined


def sequence_times(path: str | os.PathLike, camera: str | None = None) -> list:
    """The time codes of a stage's sequence: the time samples of the camera's :data:`IMAGE_ATTRIBUTE` (one image
    per time), sorted; an empty list when that attribute has no time samples (a single view at the default
    time). ``camera``: the camera prim path (default: the first Camera prim)."""
    stage = open_usd_stage(path)
    cam = find_usd_prim(stage, camera, "Camera")
    attr = cam.GetAttribute(IMAGE_ATTRIBUTE)
    return [float(t) for t in attr.GetTimeSamples()] if attr else []


def repose_attributes(path: str | os.PathLike, scene: UsdScene) -> tuple[str, dict]:
    """(image path, ``{mesh prim path: object name}``) from the ``repose:`` attributes of a stage, at
    ``scene.time`` (the image may be time-sampled: one per frame of a sequence).

    Raises ValueError naming the prim when the camera has no ``repose:image``, the image does not exist, or no
    mesh has ``repose:object``."""
    from pxr import Sdf

    stage = open_usd_stage(path)
    tc = _time_code(scene.time)
    at = "" if scene.time is None else f" at time {scene.time:g}"
    cam = stage.GetPrimAtPath(scene.camera) if scene.camera else None
    attr = cam.GetAttribute(IMAGE_ATTRIBUTE) if cam else None
    value = attr.Get(tc) if attr and attr.HasValue() else None
    if value is None:
        raise ValueError(f"{path}: the camera {scene.camera or '(none)'} has no {IMAGE_ATTRIBUTE} attribute{at} (the "
                         "image it saw)")
    text = value.path if isinstance(value, Sdf.AssetPath) else str(value)
    image = text if os.path.isabs(text) else os.path.join(os.path.dirname(os.path.abspath(path)), text)
    if not os.path.isfile(image):
        raise FileNotFoundError(f"{path}: {scene.camera}.{IMAGE_ATTRIBUTE}{at} = {text!r}: no such image ({image})")
    names = {}
    for prim_path in scene.objects:
        a = stage.GetPrimAtPath(prim_path).GetAttribute(OBJECT_ATTRIBUTE)
        if a and a.HasValue():
            names[prim_path] = str(a.Get(tc))
    if not names:
        raise ValueError(f"{path}: no Mesh prim has a {OBJECT_ATTRIBUTE} attribute naming its object")
    return image, names


def write_pose_layer(scene: UsdScene, poses: dict, out_path: str | os.PathLike, overwrite: bool = False) -> str:
    """Write a new layer over ``scene.path`` (which it sublayers, so the input is referenced, never copied or
    touched) that sets refined object-to-camera poses: for each ``{prim path: (4,4) pose}`` an ``over`` of the
    prim with one ``xformOp:transform:repose`` as its whole op order, at the scene's time (default time if
    None). Objects not in ``poses`` keep the input's transforms. Atomic: temporary file + rename."""
    return write_pose_samples([(scene, poses)], out_path, overwrite)


def write_pose_samples(frames: list, out_path: str | os.PathLike, overwrite: bool = False) -> str:
    """:func:`write_pose_layer` for a sequence: ``frames`` is a list of ``(UsdScene, {prim path: (4,4) pose})``,
    the scenes of one stage read at distinct time codes (each pose relative to that time's camera); each refined
    prim gets one ``xformOp:transform:repose`` with a time sample per frame (USD holds the first and last sample
    outside them and interpolates between). A single frame at the default time writes a default value.

    Raises ValueError for an empty list, scenes of different stages, repeated or mixed default/sampled times,
    unknown prims or non-rigid poses; FileExistsError for an existing ``out_path`` (unless ``overwrite``)."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    out_path = os.fspath(out_path)
    if not frames:
        raise ValueError("frames: nothing to write")
    first = frames[0][0]
    times = [scene.time for scene, _ in frames]
    if any(scene.path != first.path for scene, _ in frames):
        raise ValueError("frames: the scenes come from different stages")
    if len(frames) > 1 and (None in times or len(set(times)) != len(times)):
        raise ValueError(f"frames: a sequence needs distinct time codes, got {times}")
    if os.path.abspath(out_path) == os.path.abspath(first.path):
        raise ValueError("out_path: refusing to overwrite the input stage")
    if os.path.exists(out_path) and not overwrite:
        raise FileExistsError(f"{out_path} exists; choose another output path (nothing was overwritten)")
    from ._checks import check_poses

    for scene, poses in frames:
        for prim_path, pose in poses.items():
            if prim_path not in scene.objects:
                raise ValueError(f"poses: {prim_path} is not an object of the scene")
            check_poses(torch.as_tensor(np.asarray(pose)[None], dtype=torch.float64), arg=f"poses[{prim_path}]")
    folder = os.path.dirname(os.path.abspath(out_path))
    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = open_usd_stage(first.path)  # the composed input, read for the objects' scales and parents
    out_stage = Usd.Stage.Open(layer)
    # stage metadata is read from the root layer only: the layer over the input must repeat its units and axes
    for key in ("metersPerUnit", "upAxis", "timeCodesPerSecond", "framesPerSecond"):
        if stage.HasAuthoredMetadata(key):
            out_stage.SetMetadata(key, stage.GetMetadata(key))
    UsdGeom.SetStageMetersPerUnit(out_stage, UsdGeom.GetStageMetersPerUnit(stage))
    if len(frames) > 1:
        out_stage.SetStartTimeCode(min(times))
        out_stage.SetEndTimeCode(max(times))
    ops = {}
    for scene, poses in frames:
        tc = _time_code(scene.time)
        for prim_path, pose in poses.items():
            local = _local_transform(stage.GetPrimAtPath(prim_path), pose, scene, tc)
            if prim_path not in ops:
                over = UsdGeom.Xformable(out_stage.OverridePrim(prim_path))
                ops[prim_path] = over.AddTransformOp(opSuffix="repose")
                over.SetXformOpOrder([ops[prim_path]])
            ops[prim_path].Set(Gf.Matrix4d(local.T.tolist()), tc)
    del out_stage  # no stage may recompose the anonymous layer once it names its input by a relative path
    layer.subLayerPaths.append(os.path.relpath(os.path.abspath(first.path), folder))  # after authoring: relative
    text = layer.ExportToString()
    with atomic_output(out_path, overwrite, suffix=os.path.splitext(out_path)[1] or ".usda") as tmp:
        with open(tmp, "w") as f:
            f.write(text)
    return out_path
