"""Pixel rectangles per object: where a render can have drawn, so that the per-pixel stages skip the rest.

A rectangle is a ``wp.vec4i`` ``(x0, y0, x1, y1)`` of inclusive pixel bounds (pixel centres at integer
coordinates); it is empty when ``x0 > x1`` or ``y0 > y1`` (:data:`EMPTY_RECT`). A bounded render
(:class:`repose_warp.render.RenderBuffers` with ``bounded=True``) keeps two per object: the current render's
(:func:`object_pixel_bounds`: the projected vertices in front of the near plane, clamped to the image, which
contains every pixel the rasteriser can write) and the previous render's. Its resolve pass rewrites the pixels of
their union, so that outside the current rectangle every pixel holds the background: whatever reads the render
(the whole image) sees a full render, while the stages that only need the object's pixels enumerate its rectangle
(:func:`rect_pixel`) instead of the image.
"""

import warp as wp

EMPTY_RECT = wp.constant(wp.vec4i(0, 0, -1, -1))
BOUNDS_BLOCK = 256  # threads per object of object_pixel_bounds


@wp.func
def rect_empty(r: wp.vec4i):
    return r[0] > r[2] or r[1] > r[3]


@wp.func
def rect_area(r: wp.vec4i):
    """Number of pixels of ``r`` (0 when empty)."""
    if rect_empty(r):
        return 0
    return (r[2] - r[0] + 1) * (r[3] - r[1] + 1)


@wp.func
def rect_union(a: wp.vec4i, b: wp.vec4i):
    """The smallest rectangle holding ``a`` and ``b``."""
    if rect_empty(a):
        return b
    if rect_empty(b):
        return a
    return wp.vec4i(wp.min(a[0], b[0]), wp.min(a[1], b[1]), wp.max(a[2], b[2]), wp.max(a[3], b[3]))


@wp.func
def rect_dilate(r: wp.vec4i, margin: int, height: int, width: int):
    """``r`` grown by ``margin`` pixels on every side, clipped to the image (an empty ``r`` stays empty)."""
    if rect_empty(r):
        return r
    return wp.vec4i(wp.max(r[0] - margin, 0), wp.max(r[1] - margin, 0), wp.min(r[2] + margin, width - 1),
                    wp.min(r[3] + margin, height - 1))


@wp.func
def rect_pixel(r: wp.vec4i, q: int, width: int):
    """Flat in-image index ``y * width + x`` of the ``q``-th pixel of ``r`` (row-major, ``0 <= q < rect_area``)."""
    w = r[2] - r[0] + 1
    return (r[1] + q // w) * width + r[0] + q % w


@wp.func
def full_rect(height: int, width: int):
    return wp.vec4i(0, 0, width - 1, height - 1)


@wp.kernel
def object_pixel_bounds(
    vertices_px: wp.array(dtype=wp.vec3),
    vertex_offsets: wp.array(dtype=wp.int32),
    near: float,
    height: int,
    width: int,
    bounds: wp.array(dtype=wp.vec4i),
    previous: wp.array(dtype=wp.vec4i),
):
    """Per object (one block each; launch with ``wp.launch_tiled(dim=[B], block_dim=BOUNDS_BLOCK)``): the pixel
    rectangle of its projected vertices with ``z >= near`` (those the rasteriser keeps), clamped to the image, into
    ``bounds[b]``, after moving the old ``bounds[b]`` to ``previous[b]``.

    Every face the rasteriser draws has its three vertices at ``z >= near``, and it writes only pixel centres
    inside its vertices' bounding box, so the rectangle holds every pixel the render writes. Not differentiable
    (integer output); launch it off the tape."""
    b, lane = wp.tid()
    x_lo = float(1.0e30)
    y_lo = float(1.0e30)
    x_hi = float(-1.0e30)
    y_hi = float(-1.0e30)
    for v in range(vertex_offsets[b] + lane, vertex_offsets[b + 1], wp.block_dim()):
        p = vertices_px[v]
        if p[2] >= near and wp.isfinite(p):
            x_lo = wp.min(x_lo, p[0])
            y_lo = wp.min(y_lo, p[1])
            x_hi = wp.max(x_hi, p[0])
            y_hi = wp.max(y_hi, p[1])
    x_lo_all = wp.tile_min(wp.tile(x_lo))
    y_lo_all = wp.tile_min(wp.tile(y_lo))
    x_hi_all = wp.tile_max(wp.tile(x_hi))
    y_hi_all = wp.tile_max(wp.tile(y_hi))
    if lane == 0:
        previous[b] = bounds[b]
        # clamp in floating point before int(), as the rasteriser does (coordinates beyond 2^31 stay safe)
        x0 = wp.max(x_lo_all[0], 0.0)
        y0 = wp.max(y_lo_all[0], 0.0)
        x1 = wp.min(x_hi_all[0], float(width - 1))
        y1 = wp.min(y_hi_all[0], float(height - 1))
        r = EMPTY_RECT
        if x0 <= x1 and y0 <= y1:
            r = wp.vec4i(int(wp.ceil(x0)), int(wp.ceil(y0)), int(wp.floor(x1)), int(wp.floor(y1)))
        bounds[b] = r
