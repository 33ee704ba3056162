"""Minimal dependency-free PNG output and overlays (for demos, debugging and training curves)."""

from __future__ import annotations

import os
import struct
import tempfile
import zlib

import numpy as np

__all__ = ["write_png", "atomic_write_bytes", "contour", "draw_polyline"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> str:
    """Write ``data`` to ``path`` through a temporary file and a rename (never a half-written file).

    Raises FileExistsError if ``path`` exists and ``overwrite`` is False.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; choose another output path (nothing was overwritten)")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) or (H, W) uint8 -> PNG bytes."""
    img = np.ascontiguousarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"write_png: expected uint8 pixels, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"write_png: expected (H, W, 3), got {img.shape}")
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_png(path: str | os.PathLike, rgb: np.ndarray, overwrite: bool = False) -> str:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""
    return atomic_write_bytes(path, encode_png(rgb), overwrite=overwrite)


def contour(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool: mask pixels with a 4-neighbour outside the mask."""
    m = np.pad(mask, 1)
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask & ~inner


def draw_polyline(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, color) -> None:
    """Draw a polyline (float pixel coordinates) into an (H, W, 3) uint8 image in place."""
    h, w = img.shape[:2]
    for x0, y0, x1, y1 in zip(xs[:-1], ys[:-1], xs[1:], ys[1:]):
        n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
        px = np.round(np.linspace(x0, x1, n)).astype(int)
        py = np.round(np.linspace(y0, y1, n)).astype(int)
        ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        img[py[ok], px[ok]] = color
