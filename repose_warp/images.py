"""Images in and out (Pillow) and overlays: silhouette contours over an image, with a legend.

Images are (H, W, 3) uint8 RGB arrays. PNGs are written atomically (:mod:`repose_warp.files`).
"""

from __future__ import annotations

import io
import os

import numpy as np

from .files import atomic_write_bytes

__all__ = ["read_image", "image_size", "write_png", "encode_png", "contour", "overlay_panels", "draw_legend", "OVERLAY_COLORS"]

# one colour per pose in every overlay the package draws
OVERLAY_COLORS = {"truth": (60, 120, 255), "initial": (255, 40, 40), "refined": (40, 220, 40)}


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file (PNG, JPEG, ... anything Pillow reads) as (H, W, 3) uint8 RGB.

    Raises FileNotFoundError for a missing file and ValueError naming the file for an unreadable one."""
    from PIL import Image, UnidentifiedImageError

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image not found: {path}")
    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB")).copy()
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of an image file, from its header (the pixels are not decoded); errors as :func:`read_image`."""
    from PIL import Image, UnidentifiedImageError

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image not found: {path}")
    try:
        with Image.open(path) as img:
            return img.height, img.width
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) or (H, W) uint8 -> PNG bytes."""
    from PIL import Image

    img = np.ascontiguousarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 pixels, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3), got {img.shape}")
    buf = io.BytesIO()
    Image.fromarray(img, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def write_png(path: str | os.PathLike, rgb: np.ndarray, overwrite: bool = False) -> str:
    """Write an (H, W, 3) uint8 image as PNG, atomically; FileExistsError if ``path`` exists and not
    ``overwrite``."""
    return atomic_write_bytes(path, encode_png(rgb), overwrite=overwrite)


def _shift_or(mask: np.ndarray, radius: int) -> np.ndarray:
    """Dilation by a (2 radius + 1)^2 square."""
    out = mask.copy()
    h, w = mask.shape
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            ys, yd = (slice(max(dy, 0), h), slice(0, h - max(dy, 0))) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
            xs, xd = (slice(max(dx, 0), w), slice(0, w - max(dx, 0))) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
            out[yd, xd] |= mask[ys, xs]
    return out


def contour(mask: np.ndarray, thickness: int = 1) -> np.ndarray:
    """(H, W) bool -> (H, W) bool: the mask's outline, ``thickness`` pixels wide, drawn inside the mask."""
    m = np.pad(mask, 1)
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    edge = mask & ~inner
    if thickness > 1:
        edge = _shift_or(edge, thickness - 1) & mask
    return edge


def draw_legend(width: int, entries, height: int = 18) -> np.ndarray:
    """A white (height, width, 3) strip with a coloured swatch and a label per ``(label, (r, g, b))``."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    x = 4
    for label, colour in entries:
        draw.rectangle([x, 4, x + 10, height - 5], fill=tuple(colour))
        draw.text((x + 14, 3), label, fill=(0, 0, 0))
        x += 24 + int(draw.textlength(label))
    return np.asarray(strip).copy()


def overlay_panels(images: np.ndarray, outlines, thickness: int = 2, legend: bool = True) -> np.ndarray:
    """Side-by-side panels of ``images`` (B, H, W, 3) uint8, each framed with 2 white pixels and the
    contours of ``outlines`` drawn over it, a sequence of ``(label, masks (B, H, W) bool, (r, g, b))`` drawn in
    order; with ``legend``, a strip naming the colours below. Returns (H + 4 [+ 18], B * (W + 4), 3)."""
    outlines, panels = list(outlines), []
    for b in range(images.shape[0]):
        img = images[b].copy()
        for _, masks, colour in outlines:
            img[contour(masks[b], thickness)] = colour
        panels.append(np.pad(img, ((2, 2), (2, 2), (0, 0)), constant_values=255))
    out = np.concatenate(panels, 1)
    if legend:
        out = np.concatenate([out, draw_legend(out.shape[1], [(label, colour) for label, _, colour in outlines])], 0)
    return out
