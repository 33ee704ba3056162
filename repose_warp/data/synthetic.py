"""Synthetic RePOSE training data rendered on the fly from real meshes, deterministic by seed.

Each sample: a mesh with per-vertex colours (the LineMOD PLYs) at a ground-truth pose 0.6-1.2 m away, seen
from the upper view hemisphere with in-plane rotation, shaded (ambient + Lambertian, random light) over a
random background (procedural textures or crops of a real frame), with random occluders, noise, blur and
colour jitter; an initial pose drawn from an error preset; and a 256 x 256 crop (full resolution, no zoom)
centred on the initial pose's projection, with the shifted K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .. import geometry as G
from ..mesh import Mesh
from .linemod import LINEMOD_K


@dataclass(frozen=True)
class PerturbationPreset:
    """Initial-pose error model: a log-normal core plus a fraction of gross errors.

    Core: rotation angle ``rot_median_deg * exp(sigma N)`` about a uniform axis; translation magnitude
    ``trans_median * diameter * exp(sigma N)`` along a direction whose depth component is ``depth_factor``
    times larger (monocular estimators err most in depth). Gross errors (probability ``outliers``): rotation
    uniform in ``outlier_rot_deg``, translation uniform in ``outlier_trans`` diameters.
    """

    rot_median_deg: float
    trans_median: float
    sigma: float
    outliers: float = 0.0
    outlier_rot_deg: tuple = (8.0, 40.0)
    outlier_trans: tuple = (0.25, 0.8)
    depth_factor: float = 2.0
    occlusion: tuple = (0.0, 0.3)  # occluded fraction of the object's box, uniform range


# Calibrated (Monte Carlo over LineMOD meshes) so that the initial ADD(-S)@0.1d is PVNet's published figure:
# lm ~86% (median 1.3 deg, 0.05 d); lmo ~41% (median about 5 deg; translation median 0.12-0.13 d: with
# these error shapes 0.18 d and 41% cannot both hold, and the accuracy is what we match).
PRESETS = {
    "lm": PerturbationPreset(rot_median_deg=1.3, trans_median=0.05, sigma=0.63, occlusion=(0.0, 0.2)),
    "lmo": PerturbationPreset(rot_median_deg=2.6, trans_median=0.07, sigma=0.6, outliers=0.44,
                              occlusion=(0.2, 0.6)),
}


def perturb_with_preset(poses: torch.Tensor, diameters, preset: PerturbationPreset | str,
                        generator: torch.Generator) -> torch.Tensor:
    """(B, 4, 4) poses -> perturbed initial poses (float64 internally)."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
        preset = PRESETS[preset]
    B = poses.shape[0]
    kw = dict(generator=generator, dtype=torch.float64)
    d = torch.as_tensor(diameters, dtype=torch.float64).expand(B)
    out = torch.rand(B, **kw) < preset.outliers
    theta = torch.where(out, torch.deg2rad(preset.outlier_rot_deg[0] + (preset.outlier_rot_deg[1] - preset.outlier_rot_deg[0]) * torch.rand(B, **kw)),
                        math.radians(preset.rot_median_deg) * torch.exp(preset.sigma * torch.randn(B, **kw)))
    theta = theta.clamp(max=math.pi / 2)
    mag = torch.where(out, preset.outlier_trans[0] + (preset.outlier_trans[1] - preset.outlier_trans[0]) * torch.rand(B, **kw),
                      preset.trans_median * torch.exp(preset.sigma * torch.randn(B, **kw))) * d
    axis = torch.nn.functional.normalize(torch.randn(B, 3, **kw), dim=1)
    dirn = torch.nn.functional.normalize(torch.randn(B, 3, **kw) * torch.tensor([1.0, 1.0, preset.depth_factor], dtype=torch.float64), dim=1)
    p = poses.detach().double().cpu().clone()
    p[:, :3, :3] = G.so3_exp(axis * theta[:, None]) @ p[:, :3, :3]
    p[:, :3, 3] += dirn * mag[:, None]
    return p.to(poses.dtype)


def viewpoint_poses(eyes: torch.Tensor, rolls: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """Batched ground-truth poses of the synthetic views (float64).

    Args:
        eyes: (B, 3) camera centres in the object frame (metres), looking at the object's origin with the object's
            +z up (:func:`~repose_warp.geometry.look_at_pose`).
        rolls: (B,) rotations about the camera's optical axis (radians), applied after the look-at.
        shifts: (B, 2) translations added to the pose's x and y (camera frame, metres).
    Returns:
        (B, 4, 4) float64 object-to-camera poses (OpenCV camera)."""
    T = G.look_at_pose(eyes, up=(0.0, 0.0, 1.0), dtype=torch.float64)
    roll = G.so3_exp(torch.stack([torch.zeros_like(rolls), torch.zeros_like(rolls), rolls], dim=1))
    T[:, :3, :3] = roll @ T[:, :3, :3]
    T[:, :3, 3] = (roll @ T[:, :3, 3:])[:, :, 0]
    T[:, :2, 3] += shifts
    return T


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """(N, 3) float32 area-weighted vertex normals (object frame)."""
    v, f = mesh.vertices.astype(np.float64), mesh.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n.astype(np.float32)


def shading_attributes(mesh: Mesh) -> torch.Tensor:
    """(N, 6) float32 per-vertex albedo (the mesh's colours; grey 0.6 where it has none) and object-frame
    normal, the attributes :func:`render_shaded` interpolates."""
    colors = mesh.colors if mesh.colors is not None else np.full((mesh.num_vertices, 3), 0.6, np.float32)
    return torch.from_numpy(np.concatenate([colors, vertex_normals(mesh)], 1).astype(np.float32))


def render_shaded(meshes: list, attributes: list, poses: torch.Tensor, K: torch.Tensor, size, light: torch.Tensor,
                  ambient: torch.Tensor, diffuse: torch.Tensor, validate: bool = True):
    """The training images' shading: albedo x (ambient + diffuse x Lambert) under a directional light.

    Args:
        meshes: B meshes; attributes: their :func:`shading_attributes` on the poses' device.
        poses: (B, 4, 4) float32 object-to-camera (OpenCV camera, metres); K: (B, 3, 3) or (3, 3) pixels.
        size: (H, W) or an int for square images.
        light: (B, 3) unit direction the light travels, camera frame; ambient, diffuse: (B,) factors.
        validate: passed to :func:`~repose_warp.render.render` (False: no value checks, no synchronisation).
    Returns:
        ``(image (B, H, W, 3) float in [0, 1], mask (B, H, W) bool, depth (B, H, W) metres, 0 outside)``;
        the image is 0 outside the mask."""
    from ..render import render

    r = render(meshes, attributes, poses, K, size, validate=validate)
    albedo, normal = r.features[..., :3], torch.nn.functional.normalize(r.features[..., 3:], dim=-1)
    n_cam = torch.einsum("bij,bhwj->bhwi", poses[:, :3, :3], normal)
    lambert = (-(n_cam * light[:, None, None, :]).sum(-1, keepdim=True)).clamp(min=0)
    shade = ambient.view(-1, 1, 1, 1) + diffuse.view(-1, 1, 1, 1) * lambert
    return (albedo * shade).clamp(0, 1) * r.mask[..., None], r.mask, r.depth


@dataclass
class SyntheticBatch:
    """images (B,3,S,S) float in [0,1]; names (B); poses_gt, poses_init (B,4,4); K (B,3,3) of the crops;
    masks (B,S,S) visible object pixels; diameters (B,) metres; symmetric (B,) bool; symmetric_names: the
    batch's objects scored with ADD-S, on the host, so that a loss picks ADD or ADD-S per object without reading
    ``symmetric`` back from a GPU (None: not known; read ``symmetric``)."""

    images: torch.Tensor
    names: list
    poses_gt: torch.Tensor
    poses_init: torch.Tensor
    K: torch.Tensor
    masks: torch.Tensor
    diameters: torch.Tensor
    symmetric: torch.Tensor
    symmetric_names: frozenset | None = None


class SyntheticGenerator:
    """Deterministic generator: ``batch(index, size)`` always returns the same samples for the same seed.

    Args:
        meshes: ``{name: Mesh}`` with per-vertex colours (grey is used where a mesh has none).
        preset: initial-pose error preset name or :class:`PerturbationPreset`.
        backgrounds: list of (H, W, 3) uint8 images to crop backgrounds from (procedural textures otherwise).
        symmetric: names scored with ADD-S.
        crop: crop size in pixels; seed: base seed (training and held-out sets use different seeds).
        image_scale: scales the LineMOD camera's focal length and principal point (0.5: a 320x240 camera,
            objects half as large in pixels; for small CPU configurations).
        balanced: every batch holds the objects in one fixed order, cycling through the sorted names (a batch size
            that is a multiple of their number gives each the same share), instead of drawing each sample's
            object; every other draw is the unbalanced stream's. A model then meets one batch layout, so its
            cached refiners and their CUDA graphs (``repose-warp train --lm-graph``) are reused, not rebuilt for
            each new mix of objects.
    """

    def __init__(self, meshes: dict, preset="lm", backgrounds=(), symmetric=(), crop: int = 256, seed: int = 0,
                 device: str | torch.device = "cpu", image_scale: float = 1.0, balanced: bool = False):
        if not image_scale > 0:
            raise ValueError(f"image_scale: must be positive, got {image_scale}")
        self.camera = LINEMOD_K.double().clone()
        self.camera[:2] *= image_scale
        if not meshes:
            raise ValueError("meshes: at least one mesh is needed")
        self.names = sorted(meshes)
        self.meshes = meshes
        self.preset = PRESETS[preset] if isinstance(preset, str) else preset
        if isinstance(preset, str) and preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
        self.backgrounds = [np.asarray(b) for b in backgrounds]
        for k, b in enumerate(self.backgrounds):
            if b.ndim != 3 or b.shape[2] != 3 or b.dtype != np.uint8 or min(b.shape[:2]) < 1:
                raise ValueError(f"backgrounds[{k}]: expected an (H, W, 3) uint8 RGB image, got shape {b.shape} "
                                 f"and dtype {b.dtype}")
        self.symmetric = set(symmetric)
        self.crop, self.seed, self.device = crop, seed, torch.device(device)
        # the frames in one zero-padded (n, h_max, w_max, 3) uint8 tensor on the device, so that every crop of a
        # batch is one gather (each crop reads only its own frame's extent); their (h, w) on the host
        self._background_sizes = torch.tensor([b.shape[:2] for b in self.backgrounds], dtype=torch.int64)
        if self.backgrounds:
            h_max, w_max = self._background_sizes.amax(0).tolist()
            stack = np.zeros((len(self.backgrounds), h_max, w_max, 3), np.uint8)
            for k, b in enumerate(self.backgrounds):
                stack[k, : b.shape[0], : b.shape[1]] = b
            self._background_stack = torch.from_numpy(stack).to(self.device)
        self._attrs = {n: shading_attributes(meshes[n]).to(self.device) for n in self.names}
        self.balanced = bool(balanced)
        self._args = (meshes, preset, self.backgrounds, sorted(self.symmetric), crop, seed, str(self.device),
                      image_scale, self.balanced)

    def __reduce__(self):
        # pickled as its arguments (host arrays): a worker process builds its own device copies
        return (type(self), self._args)

    def batch(self, index: int, size: int) -> SyntheticBatch:
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + index)
        # every random draw first, on the host, in one fixed order (the batch's generator) ...
        drawn = torch.randint(len(self.names), (size,), generator=gen).tolist()  # drawn also when balanced
        names = [self.names[i % len(self.names) if self.balanced else k] for i, k in enumerate(drawn)]
        meshes = [self.meshes[n] for n in names]
        # per sample: distance, azimuth, elevation and roll (float32), then the shift across the view (float64); one
        # draw of four equals four draws of one (the CPU generator fills a tensor in order), so the samples are
        # those of the per-sample draws they replace
        eyes, rolls, shifts, depths = [], [], [], []
        for _ in range(size):
            r_z, r_az, r_el, r_roll = torch.rand(4, generator=gen).tolist()
            z, az, el = 0.6 + 0.6 * r_z, 2 * math.pi * r_az, math.radians(10 + 75 * r_el)
            eyes.append([z * math.cos(el) * math.cos(az), z * math.cos(el) * math.sin(az), z * math.sin(el)])
            rolls.append((r_roll - 0.5) * math.pi / 2)
            shifts.append(torch.rand(2, generator=gen, dtype=torch.float64))
            depths.append(z)
        poses_gt = viewpoint_poses(torch.tensor(eyes, dtype=torch.float64), torch.tensor(rolls, dtype=torch.float64),
                                   (torch.stack(shifts) - 0.5) * 0.3 * torch.tensor(depths, dtype=torch.float64)[:, None])
        diameters = torch.tensor([m.diameter for m in meshes], dtype=torch.float64)
        poses_init = perturb_with_preset(poses_gt, diameters, self.preset, gen)
        # crop centred on the initial pose's projected origin, full resolution
        centre = G.project_points(torch.zeros(size, 1, 3, dtype=torch.float64), poses_init, self.camera)[:, 0]
        offset = (centre - self.crop / 2).round()
        K = G.crop_intrinsics(self.camera.expand(size, 3, 3), offset)
        draws = {
            "poses_gt": poses_gt.float(), "poses_init": poses_init.float(), "K": K.float(),
            "diameters": diameters.float(),
            "symmetric": torch.tensor([n in self.symmetric for n in names]),
            "light": torch.nn.functional.normalize(torch.randn(size, 3, generator=gen) * torch.tensor([1.0, 1.0, 0.3])
                                                   - torch.tensor([0.0, 0.0, 1.0]), dim=1),
            "ambient": 0.3 + 0.4 * torch.rand(size, generator=gen),
            "diffuse": 0.4 + 0.6 * torch.rand(size, generator=gen),
        }
        draws.update(self._draw_backgrounds(size, gen))
        draws.update(self._draw_occluders(size, gen))
        draws.update(self._draw_jitter(size, gen))
        # ... then one transfer of all of them, and the images built on the device without waiting for it
        d = upload(draws, self.device)
        obj, mask, _ = render_shaded(meshes, [self._attrs[n] for n in names], d["poses_gt"], d["K"],
                                     (self.crop, self.crop), d["light"], d["ambient"], d["diffuse"], validate=False)
        img = torch.where(mask[..., None], obj, self._backgrounds(d))
        img, mask = self._occlude(img, mask, d)
        img = self._jitter(img, d, self._device_generator(index))
        return SyntheticBatch(
            images=img.permute(0, 3, 1, 2).contiguous(), names=names, poses_gt=d["poses_gt"],
            poses_init=d["poses_init"], K=d["K"], masks=mask, diameters=d["diameters"], symmetric=d["symmetric"],
            symmetric_names=frozenset(n for n in names if n in self.symmetric))

    def _device_generator(self, index: int) -> torch.Generator:
        """The generator for full-image random tensors: the batch's own (CPU) generator on the CPU; on
        another device one of that device, seeded from the batch, so that per-pixel noise is drawn where the
        images are instead of being drawn on the host and copied (deterministic per device type)."""
        if self.device.type == "cpu":
            return None
        return torch.Generator(device=self.device).manual_seed(self.seed * 1_000_003 + index + 7_777_777)

    # --- image synthesis: the small random draws come from the batch's (CPU) generator (``_draw_*``, in a fixed
    # order); the images are built from their device copies with batched tensor operations (no per-sample loop
    # over image-sized work, no host synchronisation) ---
    def _draw_backgrounds(self, size, gen) -> dict:
        B = size
        out = {"bg_kind": torch.randint(3 if self.backgrounds else 2, (B,), generator=gen),
               # stripes / checker of two random colours
               "bg_c0": torch.rand(B, 3, generator=gen), "bg_c1": torch.rand(B, 3, generator=gen),
               "bg_period": (4 + torch.randint(40, (B,), generator=gen)).float()}
        angle = torch.rand(B, generator=gen) * math.pi
        out.update(bg_cos=angle.cos(), bg_sin=angle.sin(), bg_checker=torch.rand(B, generator=gen) >= 0.5,
                   bg_low=torch.rand(B, 3, 8, 8, generator=gen))  # smooth colour noise
        if self.backgrounds:  # crops of real frames: source frame and corner
            source = torch.randint(len(self.backgrounds), (B,), generator=gen)
            corner = torch.rand(B, 2, generator=gen)
            rows = torch.nonzero(out["bg_kind"] == 2).flatten()
            # each crop's pixel rows and columns in its frame: from the corner's fraction of the frame's free
            # span, truncated; a crop past the frame's end repeats its last row or column
            size = self._background_sizes[source[rows]]  # (n, 2)
            start = (corner[rows] * ((size - self.crop).clamp(min=0) + 1)).long()
            steps = torch.arange(self.crop)
            out["bg_source"] = source[rows]
            out["bg_y"] = torch.minimum(start[:, :1] + steps, size[:, :1] - 1)  # (n, S)
            out["bg_x"] = torch.minimum(start[:, 1:] + steps, size[:, 1:] - 1)
            out["bg_rows"], out["bg_rows_host"] = rows, rows.tolist()  # index_copy's index; whether any
        return out

    def _backgrounds(self, d) -> torch.Tensor:
        S, dev = self.crop, self.device
        yy, xx = torch.meshgrid(torch.arange(S, device=dev, dtype=torch.float32),
                                torch.arange(S, device=dev, dtype=torch.float32), indexing="ij")
        per = d["bg_period"][:, None, None]
        stripes = torch.floor((xx * d["bg_cos"][:, None, None] + yy * d["bg_sin"][:, None, None]) / per) % 2
        squares = (torch.floor(xx / per) + torch.floor(yy / per)) % 2
        pattern = torch.where(d["bg_checker"][:, None, None], squares, stripes)[..., None]
        out = d["bg_c0"][:, None, None] * (1 - pattern) + d["bg_c1"][:, None, None] * pattern
        noise = torch.nn.functional.interpolate(d["bg_low"], size=(S, S), mode="bicubic", align_corners=False)
        out = torch.where((d["bg_kind"] == 1)[:, None, None, None], noise.permute(0, 2, 3, 1).clamp(0, 1), out)
        if d.get("bg_rows_host"):
            crops = self._background_stack[d["bg_source"][:, None, None], d["bg_y"][:, :, None], d["bg_x"][:, None, :]]
            out = out.index_copy(0, d["bg_rows"], crops.float() / 255)
        return out

    def _draw_occluders(self, size, gen) -> dict:
        lo, hi = self.preset.occlusion
        B = size
        return {"occ_frac": lo + (hi - lo) * torch.rand(B, generator=gen),
                "occ_side": torch.randint(4, (B,), generator=gen),
                "occ_r1": torch.rand(B, generator=gen), "occ_r2": torch.rand(B, generator=gen),
                "occ_colour": torch.rand(B, 3, generator=gen)}

    def _occlude(self, img, mask, d):
        """An elliptic occluder of a random colour entering the object's box from one side, covering a fraction
        of it drawn from the preset's range (batched)."""
        S, dev = self.crop, img.device
        frac, side, r1, r2 = d["occ_frac"], d["occ_side"], d["occ_r1"], d["occ_r2"]
        idx = torch.arange(S, device=dev, dtype=torch.float32)
        rows, cols = mask.any(2), mask.any(1)  # (B, S)
        y0 = torch.where(rows, idx, float(S)).amin(1)
        y1 = torch.where(rows, idx, -1.0).amax(1)
        x0 = torch.where(cols, idx, float(S)).amin(1)
        x1 = torch.where(cols, idx, -1.0).amax(1)
        h, w = y1 - y0 + 1, x1 - x0 + 1
        vertical = side < 2  # enters from the top (0) or the bottom (1); else from the left (2) or the right (3)
        cut = frac * torch.where(vertical, h, w)
        cy = y0 + torch.where(side == 0, cut / 2, torch.where(side == 1, h - cut / 2, h * r1))
        cx = x0 + torch.where(side == 2, cut / 2, torch.where(side == 3, w - cut / 2, w * r1))
        ry = torch.where(vertical, (cut / 2).clamp(min=2), h * (0.3 + 0.5 * r2))
        rx = torch.where(vertical, w * (0.3 + 0.5 * r2), (cut / 2).clamp(min=2))
        v = lambda t: t[:, None, None]  # noqa: E731
        occ = ((idx[None, :, None] - v(cy)) / v(ry)) ** 2 + ((idx[None, None, :] - v(cx)) / v(rx)) ** 2 <= 1
        occ &= v((frac > 0) & rows.any(1))
        return torch.where(occ[..., None], d["occ_colour"][:, None, None], img), mask & ~occ

    def _draw_jitter(self, size, gen) -> dict:
        B = size
        out = {key: 1 + 0.4 * (torch.rand(B, 1, 1, 1, generator=gen) - 0.5) for key in ("bright", "contrast", "sat")}
        # Gaussian blur of sigma in [0, 1.2) (none below 0.3), separable 7 taps
        sigma = torch.rand(B, generator=gen) * 1.2
        k = torch.arange(-3, 4, dtype=torch.float32)
        taps = torch.exp(-k**2 / (2 * sigma.clamp(min=0.3)[:, None] ** 2))
        taps = torch.where((sigma > 0.3)[:, None], taps / taps.sum(1, keepdim=True), (k == 0).float())
        out["taps"] = taps.repeat_interleave(3, 0)  # (B*3, 7)
        if self.device.type == "cpu":  # the CPU stream: noise first (drawn here), then its amplitude
            out["noise"] = torch.randn(B, 3, self.crop, self.crop, generator=gen)
        out["noise_amplitude"] = 0.03 * torch.rand(B, 1, 1, 1, generator=gen)
        return out

    def _jitter(self, img, d, device_gen=None):
        B, S, dev = img.shape[0], img.shape[1], img.device
        grey = img.mean(-1, keepdim=True)
        img = grey + (img - grey) * d["sat"]
        img = (img - 0.5) * d["contrast"] + 0.5
        img = img * d["bright"]
        # one grouped convolution each way
        taps = d["taps"]
        x = img.permute(0, 3, 1, 2).reshape(1, B * 3, S, S)
        x = torch.nn.functional.conv2d(x, taps.view(B * 3, 1, 1, 7), padding=(0, 3), groups=B * 3)
        x = torch.nn.functional.conv2d(x, taps.view(B * 3, 1, 7, 1), padding=(3, 0), groups=B * 3)
        x = x.view(B, 3, S, S)
        if device_gen is None:
            noise = d["noise"] * d["noise_amplitude"]
        else:
            noise = torch.randn(x.shape, generator=device_gen, device=dev) * d["noise_amplitude"]
        return (x + noise).clamp(0, 1).permute(0, 2, 3, 1)


def upload(tensors: dict, device: torch.device) -> dict:
    """``{name: CPU tensor}`` on ``device``: the same dict on the CPU; to a GPU one pinned, non-blocking copy per
    dtype (the host goes on at once instead of waiting for the stream's earlier work, as one pageable copy per
    tensor would). Values that are not tensors (e.g. ``bg_rows_host``) pass through."""
    from ..batch import host_to_device

    out = dict(tensors)
    if device.type == "cpu":
        return out
    groups: dict = {}
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor):
            groups.setdefault(t.dtype, []).append(name)
    for dtype, names in groups.items():
        flat = host_to_device(torch.cat([tensors[n].reshape(-1) for n in names]), dtype, device)
        at = 0
        for n in names:
            t = tensors[n]
            out[n] = flat[at: at + t.numel()].view(t.shape)
            at += t.numel()
    return out
