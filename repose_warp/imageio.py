"""Minimal dependency-free PNG output and overlays (for demos, debugging and training curves)."""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import zlib

import numpy as np

__all__ = ["write_png", "atomic_write_bytes", "contour", "draw_polyline"]


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, overwrite: bool = False, suffix: str | None = None):
    """Context yielding a temporary path beside ``path``; on success it is renamed to ``path`` (never a
    half-written file; permissions as for a plain new file under the umask), on error it is removed.
    ``suffix`` ends the temporary name (default: ``path``'s base name), for writers that go by extension.

    Raises FileExistsError if ``path`` exists and ``overwrite`` is False.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; choose another output path (nothing was overwritten)")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path) if suffix is None else suffix)
    os.close(fd)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> str:
    """Write ``data`` to ``path`` through a temporary file and a rename (never a half-written file).

    Raises FileExistsError if ``path`` exists and ``overwrite`` is False.
    """
    with atomic_output(path, overwrite) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return os.fspath(path)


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


def contour_panels(images: np.ndarray, outlines) -> np.ndarray:
    """Side-by-side panels of ``images`` (B, H, W, 3) uint8, each with 2 px of white around it and the contours
    of ``outlines``, a sequence of ``(masks (B, H, W) bool, (r, g, b))`` drawn in order; (H+4, B*(W+4), 3)."""
    outlines, panels = list(outlines), []
    for b in range(images.shape[0]):
        img = images[b].copy()
        for masks, colour in outlines:
            img[contour(masks[b])] = colour
        panels.append(np.pad(img, ((2, 2), (2, 2), (0, 0)), constant_values=255))
    return np.concatenate(panels, 1)


def draw_polyline(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, color) -> None:
    """Draw a polyline (float pixel coordinates) into an (H, W, 3) uint8 image in place."""
    h, w = img.shape[:2]
    for x0, y0, x1, y1 in zip(xs[:-1], ys[:-1], xs[1:], ys[1:]):
        n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
        px = np.round(np.linspace(x0, x1, n)).astype(int)
        py = np.round(np.linspace(y0, y1, n)).astype(int)
        ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        img[py[ok], px[ok]] = color


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit grey, RGB or RGBA PNG (non-interlaced) as an (H, W, 3) uint8 array."""
    data = open(path, "rb").read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    pos, idat, header = 8, [], None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        tag = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat.append(body)
        pos += 12 + length
    if header is None:
        raise ValueError(f"{path}: PNG without IHDR")
    w, h, depth, ctype, _, _, interlace = header
    channels = {0: 1, 2: 3, 6: 4, 4: 2}.get(ctype)
    if depth != 8 or channels is None or interlace:
        raise ValueError(f"{path}: only 8-bit non-interlaced grey/RGB/RGBA PNGs are supported")
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + w * channels)
    out = np.zeros((h, w * channels), np.int32)
    bpp = channels
    prev = np.zeros(w * channels, np.int32)
    for y in range(h):
        f, row = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 0:
            cur = row
        elif f == 2:
            cur = (row + prev) & 255
        else:
            cur = row.copy()
            for x in range(len(cur)):
                a = cur[x - bpp] if x >= bpp else 0
                if f == 1:
                    cur[x] = (cur[x] + a) & 255
                elif f == 3:
                    cur[x] = (cur[x] + ((a + prev[x]) >> 1)) & 255
                else:
                    b, c = prev[x], prev[x - bpp] if x >= bpp else 0
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    cur[x] = (cur[x] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        out[y] = cur
        prev = cur
    img = out.reshape(h, w, channels).astype(np.uint8)
    if channels in (1, 2):
        img = np.repeat(img[..., :1], 3, -1)
    return img[..., :3]
