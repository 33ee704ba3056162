"""BOP scene folders and BOP results files (https://bop.felk.cvut.cz/challenges/ format).

* A scene folder holds ``scene_camera.json`` (per image id: ``cam_K``, 9 numbers row-major, pixels) and
  ``rgb/<im_id:06d>.png`` (or ``.jpg``).
* A results CSV has the header ``scene_id,im_id,obj_id,score,R,t,time``; ``R`` is 9 numbers row-major separated
  by spaces (object to camera rotation), ``t`` 3 numbers in millimetres, ``time`` seconds per image (-1: unknown).

Poses are returned as (4, 4) float64 object-to-camera transforms in metres (OpenCV camera: x right, y down,
z forward), the convention of the rest of repose-warp. Every malformed entry raises ValueError naming the file
and the line or image id.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = ["BopScene", "Estimate", "read_scene", "read_results", "format_results", "write_results"]

RESULTS_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass(frozen=True)
class BopScene:
    """scene_id (from the folder name, or -1); images ``{im_id: path}``; cameras ``{im_id: (3,3) float64 K}``."""

    folder: str
    scene_id: int
    images: dict
    cameras: dict


@dataclass
class Estimate:
    """One row of a results file: pose (4,4) float64 object to camera in metres; time in seconds (-1: unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: np.ndarray
    time: float = -1.0


def read_scene(folder: str | os.PathLike) -> BopScene:
    """Read a BOP scene folder's cameras and image paths (images are not loaded).

    Raises FileNotFoundError (no folder, no ``scene_camera.json``) or ValueError (bad JSON, a ``cam_K`` that is
    not 9 finite numbers of a pinhole camera)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"BOP scene folder not found: {folder}")
    cam_path = os.path.join(folder, "scene_camera.json")
    if not os.path.isfile(cam_path):
        raise FileNotFoundError(f"{folder}: no scene_camera.json (not a BOP scene folder)")
    try:
        with open(cam_path) as f:
            raw = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{cam_path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{cam_path}: expected an object of image ids")
    cameras, images = {}, {}
    for key, entry in raw.items():
        try:
            im_id = int(key)
        except ValueError:
            raise ValueError(f"{cam_path}: image id {key!r} is not an integer") from None
        K = entry.get("cam_K") if isinstance(entry, dict) else None
        try:
            K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise ValueError(f"{cam_path}: image {im_id}: cam_K must be 9 numbers, got {K!r}") from None
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise ValueError(f"{cam_path}: image {im_id}: cam_K is not a pinhole camera matrix: {K.tolist()}")
        cameras[im_id] = K
        for ext in (".png", ".jpg"):
            path = os.path.join(folder, "rgb", f"{im_id:06d}{ext}")
            if os.path.isfile(path):
                images[im_id] = path
                break
    name = os.path.basename(os.path.normpath(folder))
    return BopScene(folder, int(name) if name.isdigit() else -1, images, cameras)


def _numbers(text: str, count: int, what: str, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: {what} must be {count} numbers separated by spaces, got {text!r}") from None
    if values.size != count or not np.isfinite(values).all():
        raise ValueError(f"{where}: {what} must be {count} finite numbers, got {text!r}")
    return values


def read_results(path: str | os.PathLike) -> list[Estimate]:
    """Read a BOP results CSV. Raises FileNotFoundError, or ValueError naming the line: a missing column, a
    non-integer id, a rotation that is not orthonormal with determinant 1 (tolerance 1e-3), a non-finite
    translation or score."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"results file not found: {path}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in RESULTS_HEADER if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a BOP results file: missing column(s) {missing} (header: "
                             f"{','.join(RESULTS_HEADER)})")
        out = []
        for line, row in enumerate(reader, start=2):
            where = f"{path}, line {line}"
            try:
                ids = [int(row[k]) for k in ("scene_id", "im_id", "obj_id")]
                score, seconds = float(row["score"]), float(row["time"])
            except (TypeError, ValueError):
                raise ValueError(f"{where}: scene_id, im_id, obj_id must be integers and score, time numbers") from None
            if not (math.isfinite(score) and math.isfinite(seconds)):
                raise ValueError(f"{where}: score and time must be finite")
            R = _numbers(row["R"], 9, "R", where).reshape(3, 3)
            t = _numbers(row["t"], 3, "t", where)
            if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1) > 1e-3:
                raise ValueError(f"{where}: R is not a rotation (R R^T != I or det != 1): {R.tolist()}")
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = R, t / 1000.0
            out.append(Estimate(*ids, score, pose, seconds))
    return out


def format_results(estimates: list[Estimate]) -> bytes:
    """The BOP results CSV of ``estimates`` (R with 9 significant digits, t in millimetres)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(RESULTS_HEADER)
    for e in estimates:
        R, t = e.pose[:3, :3], e.pose[:3, 3] * 1000.0
        writer.writerow([e.scene_id, e.im_id, e.obj_id, f"{e.score:.6g}", " ".join(f"{v:.9g}" for v in R.ravel()),
                         " ".join(f"{v:.6f}" for v in t), f"{e.time:.6f}"])
    return buf.getvalue().encode()


def write_results(path: str | os.PathLike, estimates: list[Estimate], overwrite: bool = False) -> str:
    """Write a BOP results CSV atomically (an existing file is kept unless ``overwrite``)."""
    from .files import atomic_write_bytes

    return atomic_write_bytes(path, format_results(estimates), overwrite=overwrite)
