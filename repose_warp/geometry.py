"""SE(3) and camera helpers (torch, batched; float64-safe): conventions of the package docstring."""

from __future__ import annotations

import math

import torch

__all__ = [
    "so3_exp", "so3_log", "rotation_error_deg", "translation_error", "perturb_poses", "look_at_pose",
    "crop_intrinsics", "window_offsets", "gather_windows", "project_points", "pinhole_intrinsics",
    "sample_look_at_poses",
]


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [torch.stack([z, -w[..., 2], w[..., 1]], -1),
         torch.stack([w[..., 2], z, -w[..., 0]], -1),
         torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) radians -> rotation matrices (..., 3, 3) (Rodrigues)."""
    theta = w.norm(dim=-1, keepdim=True).unsqueeze(-1)
    W = skew(w)
    small = theta < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta**2 / 6, torch.sin(safe) / safe)
    c = torch.where(small, 0.5 - theta**2 / 24, (1 - torch.cos(safe)) / safe**2)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    return eye + a * W + c * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3); accurate away from 180 degrees."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    theta = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(theta)
    scale = torch.where(sin.abs() < 1e-7, 0.5 * torch.ones_like(theta), theta / (2 * sin))
    return v * scale.unsqueeze(-1)


def rotation_error_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations (..., 3, 3) in degrees (float64 internally)."""
    rel = R_a.double().transpose(-1, -2) @ R_b.double()
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def translation_error(T_a: torch.Tensor, T_b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between the translations of poses (..., 4, 4), metres."""
    return (T_a[..., :3, 3].double() - T_b[..., :3, 3].double()).norm(dim=-1)


def perturb_poses(poses: torch.Tensor, rotation_deg: float, translation: float, generator=None,
                  exact: bool = False) -> torch.Tensor:
    """Random perturbations of (B, 4, 4) poses: ``R <- exp(w) R``, ``t <- t + dt``.

    Directions are uniform; magnitudes are uniform in [0, max] (or exactly the max with ``exact=True``), with
    ``rotation_deg`` in degrees and ``translation`` in metres.
    """
    B = poses.shape[0]
    kw = dict(dtype=torch.float64, device="cpu", generator=generator)
    axis = torch.nn.functional.normalize(torch.randn(B, 3, **kw), dim=-1)
    dirn = torch.nn.functional.normalize(torch.randn(B, 3, **kw), dim=-1)
    ra = torch.ones(B, 1, dtype=torch.float64) if exact else torch.rand(B, 1, **kw)
    ta = torch.ones(B, 1, dtype=torch.float64) if exact else torch.rand(B, 1, **kw)
    w = axis * ra * math.radians(rotation_deg)
    out = poses.detach().double().cpu().clone()
    out[:, :3, :3] = so3_exp(w) @ out[:, :3, :3]
    out[:, :3, 3] += dirn * ta * translation
    return out.to(dtype=poses.dtype, device=poses.device)


def look_at_pose(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), dtype=torch.float32) -> torch.Tensor:
    """Object-to-camera pose (4, 4) of a camera at ``eye`` (object frame) looking at ``target``, OpenCV axes;
    ``eye`` (B, 3) gives the (B, 4, 4) poses of B cameras at once."""
    eye, target, up = (torch.as_tensor(v, dtype=torch.float64) for v in (eye, target, up))
    eyes = eye.reshape(-1, 3)
    z = torch.nn.functional.normalize(target - eyes, dim=-1)
    x = torch.linalg.cross(z, up.expand_as(z), dim=-1)
    x = torch.where(x.norm(dim=-1, keepdim=True) < 1e-9,  # looking along up: any other axis will do
                    torch.linalg.cross(z, z.new_tensor([0.0, 1.0, 0.0]).expand_as(z), dim=-1), x)
    x = torch.nn.functional.normalize(x, dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    R = torch.stack([x, y, z], dim=-2)  # rows: camera axes in object coordinates
    T = torch.eye(4, dtype=torch.float64).repeat(eyes.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = -(R @ eyes[:, :, None])[:, :, 0]
    return (T[0] if eye.ndim == 1 else T).to(dtype)


def pinhole_intrinsics(height: int, width: int, focal_px: float) -> torch.Tensor:
    """(3, 3) float32 pinhole K with focal length ``focal_px`` (pixels, both axes) and the principal point at
    the centre of an ``height x width`` image (pixel centres at integers: ``((W - 1) / 2, (H - 1) / 2)``)."""
    return torch.tensor([[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]])


def intrinsics_from_fov(height: int, width: int, focal: float) -> torch.Tensor:
    """Deprecated name of :func:`pinhole_intrinsics` (it takes a focal length in pixels, not a field of view)."""
    import warnings

    warnings.warn("intrinsics_from_fov is renamed pinhole_intrinsics (it takes a focal length in pixels)",
                  DeprecationWarning, stacklevel=2)
    return pinhole_intrinsics(height, width, focal)


def sample_look_at_poses(count: int, generator: torch.Generator, distance=(0.5, 1.0), up=(0.0, 0.0, 1.0),
                         lateral: float = 0.0, dtype=torch.float32) -> torch.Tensor:
    """(count, 4, 4) random object-to-camera poses of cameras looking at the object's origin.

    Per pose, drawn from ``generator`` in this order: the distance uniform in ``distance`` (metres), a
    direction uniform on the sphere (the camera's position in the object frame), the camera's up vector when
    ``up="random"`` (else ``up``), and with ``lateral > 0`` an offset of the object off the optical axis,
    uniform in ``+-lateral / 2`` times the distance in x and y.
    """
    poses = []
    for _ in range(count):
        d = distance[0] + (distance[1] - distance[0]) * torch.rand(1, generator=generator).item()
        eye = torch.nn.functional.normalize(torch.randn(3, generator=generator, dtype=torch.float64), dim=0) * d
        up_vec = up
        if isinstance(up, str):
            if up != "random":
                raise ValueError(f"up: expected a 3-vector or 'random', got {up!r}")
            up_vec = torch.nn.functional.normalize(torch.randn(3, generator=generator, dtype=torch.float64), dim=0).tolist()
        T = look_at_pose(eye.tolist(), up=up_vec, dtype=torch.float64)
        if lateral > 0:
            T[:2, 3] += (torch.rand(2, generator=generator, dtype=torch.float64) - 0.5) * lateral * d
        poses.append(T)
    return torch.stack(poses).to(dtype)


def crop_intrinsics(K: torch.Tensor, offset_xy) -> torch.Tensor:
    """K of a crop whose top-left pixel is ``offset_xy = (x0, y0)`` of the full image (no zoom)."""
    K = K.clone()
    off = torch.as_tensor(offset_xy, dtype=K.dtype, device=K.device)
    K[..., 0, 2] -= off[..., 0]
    K[..., 1, 2] -= off[..., 1]
    return K


def window_offsets(poses: torch.Tensor, K: torch.Tensor, window: int, height: int, width: int,
                   align: int = 1) -> torch.Tensor:
    """(B, 2) int64 top-left corners ``(x0, y0)`` of ``window`` x ``window`` parts of ``height`` x ``width``
    images, centred on the projection of each pose's object origin (poses (B, 4, 4), K (B, 3, 3)), kept inside
    the image and on multiples of ``align`` pixels. No host synchronisation."""
    with torch.no_grad():
        centre = project_points(poses.new_zeros(poses.shape[0], 1, 3), poses.detach(), K.to(poses.dtype))[:, 0]
        corner = (torch.nan_to_num((centre - window / 2) / align).round() * align).clamp(min=0)
        # the upper limits as Python numbers: a tensor made from them would be a host-to-device copy (a sync)
        x0 = corner[:, 0].clamp(max=(width - window) // align * align)
        y0 = corner[:, 1].clamp(max=(height - window) // align * align)
        return torch.stack([x0, y0], 1).long()


def gather_windows(images: torch.Tensor, index: torch.Tensor, offset: torch.Tensor, window: int) -> torch.Tensor:
    """(B, window, window, ...) parts of ``images`` (F, H, W, ...): part b of image ``index[b]`` with its top-left
    pixel at ``offset[b] = (x0, y0)`` (differentiable in ``images``)."""
    ar = torch.arange(window, device=images.device)
    rows = (offset[:, 1:2] + ar)[:, :, None]
    cols = (offset[:, 0:1] + ar)[:, None, :]
    return images[index[:, None, None], rows, cols]


def project_points(points_obj: torch.Tensor, poses: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) or (N, 3) object points, (B, 4, 4) poses, (3, 3)/(B, 3, 3) K -> (B, N, 2) pixels."""
    if points_obj.ndim == 2:
        points_obj = points_obj.expand(poses.shape[0], -1, -1)
    xc = points_obj @ poses[:, :3, :3].transpose(1, 2) + poses[:, None, :3, 3]
    if K.ndim == 2:
        K = K.expand(poses.shape[0], 3, 3)
    p = xc @ K.transpose(1, 2)
    return p[..., :2] / p[..., 2:3]
