"""Pretrained RePOSE models shipped with the package.

Each model is a float16 state dict split into parts of at most 16 MiB (``<name>.pt.000``, ``.001``, ...) and
an entry in ``manifest.json`` (objects, architecture, SHA-256 of the joined bytes, how it was trained). The
meshes are not shipped: a model's textures are per vertex of the BOP LineMOD meshes, read from a models folder
at load time (``$REPOSE_WARP_DATA/linemod/models`` or ``../shared/data/linemod/models`` by default).

>>> from repose_warp import pretrained
>>> pretrained.available()                       # doctest: +SKIP
['linemod4_cpu96', 'linemod4_h100']
>>> pretrained.default("cuda")                   # the model meant for that kind of device  # doctest: +SKIP
'linemod4_h100'
>>> model = pretrained.load("ape", device="cuda")  # the model that knows the ape  # doctest: +SKIP

A manifest entry's ``training.device`` ("cpu" or "cuda") says which kind of device a model is meant for: the
CUDA models refine larger crops with a wider encoder (more accurate, too slow for a small CPU). Where several
shipped models know an object, naming the object picks the one meant for the device.

``python -m repose_warp.pretrained export RUN/last.pt --name NAME`` writes a training checkpoint in this format.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import os
import sys

import torch

__all__ = ["available", "default", "objects", "info", "load", "from_checkpoint", "export"]

HERE = os.path.dirname(os.path.abspath(__file__))
PART_BYTES = 16 * 2**20  # each file of a model stays within 16 MiB
logger = logging.getLogger("repose_warp.pretrained")


def _manifest(folder: str = HERE) -> dict:
    path = os.path.join(folder, "manifest.json")
    if not os.path.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


def available(folder: str = HERE) -> list[str]:
    """Names of the shipped models (sorted)."""
    return sorted(_manifest(folder))


def _device_type(device) -> str:
    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device).type


def _meant_for(entry: dict, device_type: str) -> bool:
    return entry.get("training", {}).get("device") == device_type


def default(device=None, folder: str = HERE) -> str:
    """The name of the shipped model meant for ``device``'s kind (``"cpu"`` or ``"cuda"``; default: CUDA when
    available, else the CPU): the first in :func:`available` whose manifest entry says so, else the first
    shipped model. Raises ValueError when none is shipped."""
    manifest = _manifest(folder)
    if not manifest:
        raise ValueError("pretrained: this installation ships no model (repose_warp/pretrained/manifest.json)")
    kind = _device_type(device)
    return next((name for name in sorted(manifest) if _meant_for(manifest[name], kind)), sorted(manifest)[0])


def objects(folder: str = HERE, device=None) -> dict[str, str]:
    """``{object name: model name}`` of every object a shipped model refines; where several models know an
    object, the one meant for ``device``'s kind (see :func:`default`), else the first by name."""
    manifest, kind, owners = _manifest(folder), _device_type(device), {}
    for name, entry in sorted(manifest.items()):
        for obj in entry["architecture"]["objects"]:
            if obj not in owners or (_meant_for(entry, kind) and not _meant_for(manifest[owners[obj]], kind)):
                owners[obj] = name
    return owners


def info(name: str, folder: str = HERE, device=None) -> dict:
    """The manifest entry of a model (or of the model that knows object ``name``, see :func:`objects`): objects,
    architecture, files, sha256, training (command, steps, card, date, device) and its held-out evaluation where
    recorded."""
    manifest = _manifest(folder)
    if name not in manifest:
        owners = objects(folder, device)
        if name not in owners:
            raise ValueError(f"pretrained: no model or object named {name!r}; models: {sorted(manifest)}, "
                             f"objects: {sorted(owners)}")
        name = owners[name]
    return dict(manifest[name], name=name)


def _read_parts(entry: dict, folder: str) -> bytes:
    blob = b"".join(open(os.path.join(folder, f), "rb").read() for f in entry["files"])
    digest = hashlib.sha256(blob).hexdigest()
    if digest != entry["sha256"]:
        raise ValueError(f"pretrained {entry['name']}: the weight files do not match the manifest's checksum "
                         f"(sha256 {digest[:12]}... vs {entry['sha256'][:12]}...): damaged or incomplete files")
    return blob


def load(name: str, device=None, models_dir: str | None = None, folder: str = HERE):
    """A shipped model as a :class:`repose_warp.models.RePOSE` in eval mode (float32 weights).

    Args:
        name: a model name from :func:`available`, an object name (the model that refines it; the one meant for
            ``device`` where several do, see :func:`objects`), or the path of a ``repose-warp train`` checkpoint
            (see :func:`from_checkpoint`).
        device: torch device (default: CUDA when available, else the CPU).
        models_dir: BOP LineMOD models folder holding the objects' meshes (default: the data folder).

    The weights are read with ``torch.load(..., weights_only=True)`` after their SHA-256 is checked; a mesh
    whose vertex count differs from the one the model was trained on raises ValueError."""
    if os.path.isfile(name):
        return from_checkpoint(name, device, models_dir)
    entry = info(name, folder, device)
    arch = entry["architecture"]
    blob = _read_parts(entry, folder)  # ValueError on a checksum mismatch
    try:
        state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"pretrained {entry['name']}: not a plain state dict (refused without running it): "
                         f"{str(exc).splitlines()[0][:200]}") from None
    return _build(arch, state, device, models_dir, f"pretrained {entry['name']}", entry.get("config", {}))


def _build(arch: dict, state: dict, device, models_dir, what: str, config: dict):
    from ..data.linemod import default_models_dir, linemod_meshes
    from ..models import RePOSE

    meshes, _ = linemod_meshes(models_dir or default_models_dir(), list(arch["objects"]))
    for obj, count in arch["objects"].items():
        if meshes[obj].num_vertices != count:
            raise ValueError(f"{what}: the mesh of {obj} has {meshes[obj].num_vertices} vertices, the model was "
                             f"trained on {count} (a different mesh file)")
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model = RePOSE(meshes, channels=arch["channels"], iterations=arch["iterations"], width=arch["width"],
                   amp=device.type == "cuda", texture_init=arch.get("texture_init", "coordinates"),
                   depth_head=bool(arch.get("depth_head", False)),
                   depth_head_window=int(arch.get("depth_head_window", 0)),
                   depth_head_views=int(arch.get("depth_head_views", 1)), **arch.get("refine_options", {}))
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except RuntimeError as exc:
        raise ValueError(f"{what}: weights do not fit the model: {str(exc).splitlines()[0][:300]}") from None
    model.input_crop = int(config.get("crop", model.input_crop))
    model.input_image_scale = float(config.get("image_scale", model.input_image_scale))
    return model.to(device).eval()


def from_checkpoint(path: str, device=None, models_dir: str | None = None):
    """The model of a ``repose-warp train`` checkpoint (``last.pt``) as a :class:`~repose_warp.models.RePOSE` in
    eval mode; read with ``weights_only=True`` like :func:`load`."""
    from ..training.checkpoint import load_checkpoint

    state = load_checkpoint(path, map_location="cpu")
    if "architecture" not in state:
        raise ValueError(f"{path}: a checkpoint without the model's architecture (written before 0.3)")
    if state.get("step_gain_fitted") is False:
        logger.warning("%s: written before its step gains were fitted (a training call that is still fitting "
                       "them, or stopped before): its poses are the LM's own; wait for the call to end, or run "
                       "repose-warp calibrate", path)
    return _build(state["architecture"], state["model"], device, models_dir, str(path), state.get("config", {}))


def export(checkpoint: str, name: str, folder: str = HERE, training: dict | None = None,
           evaluation: dict | None = None) -> dict:
    """Write the model of a training checkpoint as shipped weights: float16 state dict in parts of at most
    16 MiB into ``folder`` and its manifest entry (replacing one of the same name). ``training`` (how it was
    trained) is added to the checkpoint's own record where it has one (a ``repose-warp train-depth`` output keeps
    its source model's). Files are written atomically; returns the entry."""
    from ..files import atomic_write_bytes
    from ..training.checkpoint import load_checkpoint

    if not name.isidentifier():
        raise ValueError(f"name: use letters, digits and underscores, got {name!r}")
    state = load_checkpoint(checkpoint, map_location="cpu")
    if "architecture" not in state:
        raise ValueError(f"{checkpoint}: a checkpoint without the model's architecture (written before 0.3)")
    half = {k: v.half() if v.is_floating_point() else v for k, v in state["model"].items()}
    buf = io.BytesIO()
    torch.save(half, buf)
    blob = buf.getvalue()
    os.makedirs(folder, exist_ok=True)
    files = []
    for k, start in enumerate(range(0, len(blob), PART_BYTES)):
        files.append(f"{name}.pt.{k:03d}")
        atomic_write_bytes(os.path.join(folder, files[-1]), blob[start : start + PART_BYTES], overwrite=True)
    for stale in os.listdir(folder):  # parts of an earlier, larger export of this name
        if stale.startswith(f"{name}.pt.") and stale not in files:
            os.remove(os.path.join(folder, stale))
    entry = {"architecture": state["architecture"], "files": files, "bytes": len(blob),
             "sha256": hashlib.sha256(blob).hexdigest(), "steps": int(state["step"]),
             "config": state.get("config", {}), "training": {**state.get("training", {}), **(training or {})},
             "evaluation": evaluation or {}}
    manifest = _manifest(folder)
    manifest[name] = entry
    atomic_write_bytes(os.path.join(folder, "manifest.json"), (json.dumps(manifest, indent=1) + "\n").encode(),
                       overwrite=True)
    return entry


def _json_object(ap, option: str, value: str, file_only: bool) -> dict:
    """The JSON object ``value`` holds (its text, or a file's path; only a path where ``file_only``), or exit
    through ``ap.error`` with a message that names ``option``."""
    if os.path.isfile(value):
        try:
            with open(value, encoding="utf-8") as f:
                text, source = f.read(), f"file {value}"
        except (OSError, UnicodeDecodeError) as e:
            ap.error(f"{option}: cannot read {value}: {e}")
    elif file_only:
        ap.error(f"{option}: no such file: {value}")
    else:
        text, source = value, "text"
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        ap.error(f"{option}: the {source} is not JSON ({e}); give a JSON object or a file holding one")
    if not isinstance(obj, dict):
        ap.error(f"{option}: expected a JSON object, got {type(obj).__name__} from the {source}")
    return obj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m repose_warp.pretrained",
                                 description="List the shipped models, or export a training checkpoint as one.")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the shipped models and their objects")
    ex = sub.add_parser("export", help="write RUN/last.pt as float16 parts of <= 16 MiB and a manifest entry")
    ex.add_argument("checkpoint")
    ex.add_argument("--name", required=True, help="model name (letters, digits, underscores)")
    ex.add_argument("--folder", default=HERE, help="where the parts and manifest.json go (default: the package)")
    ex.add_argument("--training", default="{}",
                    help="how it was trained (command, card, date): a JSON object, or a file holding one")
    ex.add_argument("--evaluation", default="", help="an eval.json of the run to record")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.command == "list":
        for name in available():
            entry = info(name)
            meant = entry.get("training", {}).get("device")
            logger.info("%s: %s (%d steps, %.1f MB%s)", name, ", ".join(entry["architecture"]["objects"]),
                        entry["steps"], entry["bytes"] / 1e6, f", for {meant}" if meant else "")
        return 0
    training = _json_object(ap, "--training", args.training, file_only=False)
    evaluation = _json_object(ap, "--evaluation", args.evaluation, file_only=True) if args.evaluation else None
    entry = export(args.checkpoint, args.name, args.folder, training, evaluation)
    logger.info("wrote %s: %s (%.1f MB)", args.name, ", ".join(entry["files"]), entry["bytes"] / 1e6)
    return 0


if __name__ == "__main__":
    sys.exit(main())
