"""Checkpoints: written atomically (synced before the rename), read with ``torch.load(weights_only=True)``.

A checkpoint holds only tensors and plain containers (model, optimiser and scheduler state, step, losses, the
run's config), so loading it never runs code: a crafted pickle is refused with a clear error.
"""

from __future__ import annotations

import io
import logging
import os

import torch

from ..files import atomic_write_bytes
from .config import ARCHITECTURE_FIELDS, REFINE_FIELDS, RUN_FIELDS, SCHEDULE_FIELDS

logger = logging.getLogger("repose_warp.train")

__all__ = ["save_checkpoint", "load_checkpoint", "resume_changes"]


def save_checkpoint(state: dict, path: str | os.PathLike) -> str:
    """Write ``state`` to ``path`` atomically (replacing an earlier checkpoint)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    return atomic_write_bytes(path, buf.getvalue(), overwrite=True)


def load_checkpoint(path: str | os.PathLike, map_location=None) -> dict:
    """Read a checkpoint safely (``weights_only=True``).

    Raises:
        FileNotFoundError: no such file. ValueError naming the file: not a checkpoint, or a pickle that would
        run code (refused, nothing of it is executed).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # UnpicklingError for unsafe content, RuntimeError / EOFError for other files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a repose-warp checkpoint, or one holding objects other than tensors and "
                         f"plain data (refused without running it): {first}") from None
    if not isinstance(state, dict) or "model" not in state:
        raise ValueError(f"{path}: not a repose-warp checkpoint (no model state)")
    return state


def resume_changes(saved: dict, config: dict, saved_stage: str = "refine") -> dict:
    """Compare a checkpoint's config with the resuming run's; returns ``{field: (saved, new)}`` of honoured
    schedule changes. Raises ValueError for architecture or loss/data fields that differ (the run would not
    be the one the checkpoint continues). ``saved_stage``: the stage the checkpoint was written in; after the
    dense stage ("features") the end-to-end stage's own options (``REFINE_FIELDS``: pixel rule, loss weights,
    iterations) may still be chosen, since nothing trained so far depended on them."""
    diff = {k: (saved.get(k), v) for k, v in config.items() if k in saved and saved.get(k) != v}
    if saved_stage == "features":
        diff = {k: d for k, d in diff.items() if k not in REFINE_FIELDS}
    arch = {k: d for k, d in diff.items() if k in ARCHITECTURE_FIELDS}
    if arch:
        raise ValueError("resume: the checkpoint's model differs from this run's: " + ", ".join(
            f"{k} {a!r} (checkpoint) vs {b!r}" for k, (a, b) in arch.items()))
    other = {k: d for k, d in diff.items() if k not in SCHEDULE_FIELDS and k not in RUN_FIELDS}
    if other:
        raise ValueError("resume: these options differ from the checkpoint's, so the run would not continue the "
                         "same training; pass the checkpoint's values or start a new run: " + ", ".join(
                             f"--{k.replace('_', '-')} {a!r} (checkpoint) vs {b!r}" for k, (a, b) in other.items()))
    return {k: d for k, d in diff.items() if k in SCHEDULE_FIELDS}
