"""LineMOD: the camera, the BOP object ids and names, and loading the meshes of a BOP ``models/`` folder.

A BOP models folder holds ``obj_NNNNNN.ply`` (millimetres) and ``models_info.yml`` (or ``models_info.json``)
with each object's diameter and, for symmetric objects, ``symmetries_discrete`` / ``symmetries_continuous``.
LineMOD's object names and its ADD-S objects (eggbox, glue) are the protocol's own and live here; a project's
``objects.json`` beside the folder (``{"objects": {"id": {"name", "symmetric"}}}``) is read if present.
"""

from __future__ import annotations

import json
import os

import torch

__all__ = ["LINEMOD_K", "LINEMOD_NAMES", "LINEMOD_SYMMETRIC", "default_models_dir", "read_models_info",
           "linemod_objects", "linemod_meshes"]

# intrinsics of the LineMOD camera (640 x 480), pixels
LINEMOD_K = torch.tensor([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])

# BOP 'lm' object ids -> names (all 15; 3 bowl and 7 cup are not in the usual 13-object protocol)
LINEMOD_NAMES = {1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup", 8: "driller",
                 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"}
LINEMOD_SYMMETRIC = frozenset({"eggbox", "glue"})  # scored with ADD-S by the LineMOD protocol


def default_models_dir() -> str:
    """``$REPOSE_WARP_DATA/linemod/models`` if that variable is set, else ``../shared/data/linemod/models``
    relative to a source checkout (the project's test data); the folder may not exist."""
    env = os.environ.get("REPOSE_WARP_DATA")
    if env:
        return os.path.join(env, "linemod", "models")
    here = os.path.dirname(os.path.abspath(__file__))
    return os.path.normpath(os.path.join(here, "..", "..", "..", "shared", "data", "linemod", "models"))


def read_models_info(models_dir: str | os.PathLike) -> dict[int, dict]:
    """``{obj_id: info}`` from a BOP ``models_info.yml`` or ``models_info.json`` (diameters in mm)."""
    models_dir = os.fspath(models_dir)
    for name in ("models_info.json", "models_info.yml", "models_info.yaml"):
        path = os.path.join(models_dir, name)
        if os.path.isfile(path):
            break
    else:
        raise FileNotFoundError(f"{models_dir}: no models_info.yml or models_info.json (is this a BOP models folder?)")
    try:
        with open(path) as f:
            if path.endswith(".json"):
                info = json.load(f)
            else:
                import yaml

                info = yaml.safe_load(f)
        return {int(k): dict(v) for k, v in info.items()}
    except Exception as exc:
        raise ValueError(f"{path}: not a BOP models_info file ({exc})") from None


def linemod_objects(models_dir: str | os.PathLike) -> dict[str, tuple[int, bool]]:
    """``{name: (obj_id, symmetric)}`` of the objects present in ``models_dir``.

    Names and symmetry from ``../objects.json`` if present, else from LineMOD's table (an id it does not know
    is named ``obj_NNNNNN``) and the models_info symmetry entries."""
    models_dir = os.fspath(models_dir)
    info = read_models_info(models_dir)
    present = {k: v for k, v in info.items() if os.path.isfile(os.path.join(models_dir, f"obj_{k:06d}.ply"))}
    project = os.path.join(os.path.dirname(os.path.abspath(models_dir)), "objects.json")
    names = {}
    if os.path.isfile(project):
        with open(project) as f:
            names = {int(k): (v["name"], bool(v.get("symmetric", False))) for k, v in json.load(f)["objects"].items()}
    out = {}
    for k, v in sorted(present.items()):
        name, sym = names.get(k, (LINEMOD_NAMES.get(k, f"obj_{k:06d}"), None))
        if sym is None:
            sym = name in LINEMOD_SYMMETRIC or bool(v.get("symmetries_continuous") or v.get("symmetries_discrete"))
        out[name] = (k, sym)
    return out


def linemod_meshes(models_dir: str | os.PathLike, names=None) -> tuple[dict, set]:
    """Load LineMOD meshes (metres) from a BOP ``models`` folder.

    Returns ``({name: Mesh}, symmetric names)``; ``names`` selects objects by name (default: all present).

    Raises:
        FileNotFoundError: no such folder or no models_info file. ValueError: an unknown name.
    """
    from ..mesh import load_mesh

    models_dir = os.fspath(models_dir)
    if not os.path.isdir(models_dir):
        raise FileNotFoundError(f"LineMOD models folder not found: {models_dir} (pass --data, or set "
                                f"REPOSE_WARP_DATA to a folder holding linemod/models)")
    objects = linemod_objects(models_dir)
    names = list(names) if names else sorted(objects)
    unknown = [n for n in names if n not in objects]
    if unknown:
        raise ValueError(f"unknown LineMOD object(s) {unknown}; known here: {sorted(objects)}")
    meshes = {n: load_mesh(os.path.join(models_dir, f"obj_{objects[n][0]:06d}.ply"), scale=0.001) for n in names}
    return meshes, {n for n in names if objects[n][1]}
