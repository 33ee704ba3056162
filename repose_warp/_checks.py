"""Argument validation shared by the public functions: every error names the argument."""

from __future__ import annotations

import math

import numpy as np
import torch

from .mesh import Mesh


class Pending:
    """Value checks decided with one host synchronisation.

    Two kinds: device booleans (``add``: e.g. a feature map is finite, reduced on the device), and small tensors
    read back whole (``add_host``: poses, intrinsics, damping, checked with numpy on the host, where a check
    costs no device operations). ``flush`` brings both back in one transfer and raises the first failure.

    ``enabled=False``: the value checks are skipped altogether (not computed, no synchronisation); the checks
    of shapes, dtypes and devices, which need no device work, still run."""

    def __init__(self, enabled: bool = True):
        self.enabled = bool(enabled)
        self.items: list[tuple[torch.Tensor, str]] = []
        self.host: list[tuple[torch.Tensor, object]] = []
        self._seen: set = set()

    def add(self, ok: torch.Tensor, message, key=None):
        """``ok``: a 0-d (or one-element) bool tensor; ``message``: a string, or a callable returning one."""
        if not self.enabled:
            return
        if key is not None:
            if key in self._seen:
                return
            self._seen.add(key)
        self.items.append((ok.reshape(()), message))

    def add_host(self, tensor: torch.Tensor, check):
        """``check(values)``: ``values`` the tensor as a float64 numpy array of its shape; returns an error
        message or None."""
        if self.enabled:
            self.host.append((tensor.detach(), check))

    def flush(self):
        if not self.items and not self.host:
            return
        items, host = self.items, self.host
        self.items, self.host, self._seen = [], [], set()
        parts = ([ok.reshape(1).to(torch.float64) for ok, _ in items]
                 + [t.reshape(-1).to(torch.float64) for t, _ in host])
        values = (torch.cat(parts) if len(parts) > 1 else parts[0]).cpu().numpy()
        for k, (_, message) in enumerate(items):
            if values[k] == 0:
                raise ValueError(message() if callable(message) else message)
        at = len(items)
        for t, check in host:
            n = t.numel()
            message = check(values[at: at + n].reshape(tuple(t.shape)))
            at += n
            if message:
                raise ValueError(message)


def as_mesh_list(meshes, batch: int | None, arg: str = "meshes") -> list[Mesh]:
    if isinstance(meshes, Mesh):
        meshes = [meshes] * (batch or 1)
    elif isinstance(meshes, (list, tuple)):
        meshes = list(meshes)
        if not meshes:
            raise ValueError(f"{arg}: empty list")
        for k, m in enumerate(meshes):
            if not isinstance(m, Mesh):
                raise ValueError(f"{arg}[{k}]: expected a repose_warp.Mesh, got {type(m).__name__}")
        if batch is not None and len(meshes) == 1 and batch > 1:
            meshes = meshes * batch
    else:
        raise ValueError(f"{arg}: expected a Mesh or a list of Mesh, got {type(meshes).__name__}")
    if batch is not None and len(meshes) != batch:
        raise ValueError(f"{arg}: {len(meshes)} meshes for a batch of {batch} poses")
    return meshes


def check_tensor(x, arg: str, ndim: int | tuple[int, ...], dtype=None, device=None, finite: bool = True,
                 pending: Pending | None = None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{arg}: expected a torch.Tensor, got {type(x).__name__}")
    check_device(x.device, arg)
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if x.ndim not in ndims:
        raise ValueError(f"{arg}: expected {' or '.join(map(str, ndims))} dimensions, got shape {tuple(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{arg}: expected dtype {dtype}, got {x.dtype}")
    if dtype is None and not x.is_floating_point():
        raise ValueError(f"{arg}: expected a floating-point tensor, got {x.dtype}")
    if device is not None and x.device != device:
        raise ValueError(f"{arg}: is on {x.device}, expected {device} (all tensors must share one device)")
    if finite and x.is_floating_point() and (pending is None or pending.enabled):
        ok = torch.isfinite(x).all()
        if pending is not None:
            pending.add(ok, f"{arg}: contains NaN or infinite values", key=(id(x), x.data_ptr()))
        elif not bool(ok):
            raise ValueError(f"{arg}: contains NaN or infinite values")
    return x


def check_poses(poses, device=None, arg: str = "poses", pending: Pending | None = None) -> torch.Tensor:
    own = pending is None
    pending = Pending() if own else pending
    check_tensor(poses, arg, 3, device=device, finite=False)  # finite: with the rigidity check, on the host
    if tuple(poses.shape[1:]) != (4, 4) or poses.shape[0] == 0:
        raise ValueError(f"{arg}: expected shape (B, 4, 4) with B >= 1, got {tuple(poses.shape)}")
    if pending.enabled:
        pending.add_host(poses, lambda p: _pose_problem(p, arg))
        if own:
            pending.flush()
    return poses


def _pose_problem(p: np.ndarray, arg: str):
    """The error message for (B, 4, 4) float64 poses that are not finite rigid transforms, or None."""
    if not np.isfinite(p).all():
        return f"{arg}: contains NaN or infinite values"
    R = p[:, :3, :3]
    ortho = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(p[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = (ortho > 1e-3) | (np.abs(det - 1) > 1e-3) | (bottom > 1e-6)
    if bad.any():
        return f"{arg}[{int(np.flatnonzero(bad)[0])}]: not a rigid transform [R | t; 0 0 0 1] with R a rotation"
    return None


def check_intrinsics(K, batch: int, device=None, arg: str = "K", pending: Pending | None = None) -> torch.Tensor:
    own = pending is None
    pending = Pending() if own else pending
    check_tensor(K, arg, (2, 3), device=device, finite=False)  # finite: with the form check, on the host
    small = K
    if K.ndim == 2 and tuple(K.shape) == (3, 3):
        K = K.unsqueeze(0).expand(batch, 3, 3)
    if tuple(K.shape) != (batch, 3, 3):
        raise ValueError(f"{arg}: expected shape (3, 3) or ({batch}, 3, 3), got {tuple(K.shape)}")
    if pending.enabled:
        pending.add_host(small, lambda k: _intrinsics_problem(k.reshape(-1, 3, 3), arg))
        if own:
            pending.flush()
    return K


def _intrinsics_problem(k: np.ndarray, arg: str):
    if not np.isfinite(k).all():
        return f"{arg}: contains NaN or infinite values"
    bad = ((k[:, 0, 0] <= 0) | (k[:, 1, 1] <= 0) | (k[:, 1, 0] != 0) | (k[:, 2, 0] != 0) | (k[:, 2, 1] != 0)
           | (k[:, 2, 2] != 1))
    if bad.any():
        return f"{arg}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    return None


def check_image_size(image_size, arg: str = "image_size") -> tuple[int, int]:
    try:
        h, w = (int(v) for v in image_size)
    except Exception:
        raise ValueError(f"{arg}: expected (H, W), got {image_size!r}") from None
    if h <= 0 or w <= 0 or (h, w) != tuple(image_size):
        raise ValueError(f"{arg}: expected positive integers (H, W), got {image_size!r}")
    return h, w


def as_feature_list(vertex_features, meshes: list[Mesh], device, arg: str = "vertex_features",
                    pending: Pending | None = None, finite: bool = True) -> list[torch.Tensor]:
    """(N, d) tensor shared by all meshes, or a list of B (N_b, d) tensors; returns a list of B tensors.
    ``finite=False`` leaves the finiteness check to the caller (e.g. one check of the concatenated features)."""
    if isinstance(vertex_features, torch.Tensor):
        feats = [vertex_features] * len(meshes)
    elif isinstance(vertex_features, (list, tuple)):
        feats = list(vertex_features)
        if len(feats) == 1 and len(meshes) > 1:
            feats = feats * len(meshes)
        if len(feats) != len(meshes):
            raise ValueError(f"{arg}: {len(feats)} feature tensors for {len(meshes)} meshes")
    else:
        raise ValueError(f"{arg}: expected a tensor or a list of tensors, got {type(vertex_features).__name__}")
    d = None
    for k, (f, m) in enumerate(zip(feats, meshes)):
        name = f"{arg}[{k}]" if len(feats) > 1 else arg
        check_tensor(f, name, 2, dtype=torch.float32, device=device, pending=pending, finite=finite)
        if f.shape[0] != m.num_vertices:
            raise ValueError(f"{name}: {f.shape[0]} rows for mesh {m.name!r} with {m.num_vertices} vertices")
        if d is None:
            d = f.shape[1]
        if f.shape[1] != d or d == 0:
            raise ValueError(f"{name}: feature width {f.shape[1]} differs from {d} (all objects share one width d >= 1)")
    return feats


def first_nonfinite(tensors: list, arg: str) -> str:
    """The message naming the first of ``tensors`` holding NaN or infinite values (``arg[k]``; for an error
    found on their concatenation)."""
    for k, t in enumerate(tensors):
        if not bool(torch.isfinite(t).all()):
            return f"{arg}[{k}]: contains NaN or infinite values" if len(tensors) > 1 else \
                f"{arg}: contains NaN or infinite values"
    return f"{arg}: contains NaN or infinite values"


def resolve_device(device) -> torch.device:
    """``device`` as a torch.device with its index: "cuda" means the current CUDA device ("cuda:0" unless the
    caller chose another), so that a refiner built for "cuda" accepts tensors on "cuda:0"."""
    device = torch.device(device)
    if device.type == "cuda" and device.index is None and torch.cuda.is_available():
        device = torch.device("cuda", torch.cuda.current_device())
    return device


def check_device(device: torch.device, arg: str) -> torch.device:
    """Warp runs on the CPU and on CUDA; anything else (meta tensors, MPS, ...) is refused by name."""
    if device.type == "meta":
        raise ValueError(f"{arg}: is a meta tensor (shape only, no data); pass a tensor on 'cpu' or 'cuda'")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"{arg}: is on {device}; repose-warp runs on 'cpu' and 'cuda'")
    return device


def _real(value, arg: str) -> float:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{arg}: expected a number, got {type(value).__name__} {value!r}")
    return float(value)


def positive_number(value, arg: str) -> float:
    """A finite number > 0 (TypeError / ValueError naming ``arg`` otherwise)."""
    v = _real(value, arg)
    if not (0 < v < math.inf):
        raise ValueError(f"{arg}: must be a positive finite number, got {value!r}")
    return v


def finite_number(value, arg: str) -> float:
    """A finite number (TypeError / ValueError naming ``arg`` otherwise)."""
    v = _real(value, arg)
    if not math.isfinite(v):
        raise ValueError(f"{arg}: must be finite, got {value!r}")
    return v


def _damping_problem(v: np.ndarray):
    if not np.isfinite(v).all():
        return "damping: contains NaN or infinite values"
    if (v < 0).any():
        return "damping: must be >= 0"
    return None


def damping_value(damping) -> float:
    """A number ``>= 0`` (a Marquardt factor) as a float; ValueError / TypeError otherwise."""
    value = _real(damping, "damping")
    if not (0 <= value < math.inf):
        raise ValueError(f"damping: must be finite and >= 0, got {damping!r}")
    return value


def check_damping(damping, batch: int, device, pending: Pending | None = None) -> torch.Tensor:
    """A float or a scalar / (B,) tensor of Marquardt factors ``>= 0`` -> (B,) float32 on ``device``."""
    if isinstance(damping, torch.Tensor):
        check_tensor(damping, "damping", (0, 1), device=device, finite=False)
        damping_t = damping.to(torch.float32).expand(batch) if damping.ndim == 0 else damping.to(torch.float32)
        if damping_t.shape != (batch,):
            raise ValueError(f"damping: expected a scalar or shape ({batch},), got {tuple(damping.shape)}")
        own = pending is None
        pending = Pending() if own else pending
        pending.add_host(damping, _damping_problem)
        if own:
            pending.flush()
        return damping_t
    return torch.full((batch,), damping_value(damping), dtype=torch.float32, device=device)
