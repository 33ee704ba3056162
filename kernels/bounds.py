"""Pixel rectangles per object: where a render can have drawn, so that the per-pixel stages skip the rest.

A rectangle is a ``wp.vec4i`` ``(x0, y0, x1, y1)`` of inclusive pixel bounds (pixel centres at integer
coordinates); it is empty when ``x0 > x1`` or ``y0 > y1`` (:data:`EMPTY_RECT`). A bounded render
(:class:`repose_warp.render.RenderBuffers` with ``bounded=True``) keeps two per object: the current render's
(:func:`object_rects`: the projection of boxes that bound the object's vertices, clamped to the image, which
contains every pixel the rasteriser can write) and the previous render's. Its resolve pass rewrites the pixels of
their union, so that outside the current rectangle every pixel holds the background: whatever reads the render
(the whole image) sees a full render, while the stages that only need the object's pixels enumerate its rectangle
(:func:`rect_pixel`) instead of the image.
"""

import warp as wp

from .camera import object_to_camera, project

EMPTY_RECT = wp.constant(wp.vec4i(0, 0, -1, -1))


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


RECT_BLOCK = 32  # threads per object of object_rects (one per box; the meshes' cell boxes number <= 27)


@wp.kernel
def object_rects(
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    boxes: wp.array(dtype=wp.vec3),
    box_offsets: wp.array(dtype=wp.int32),
    near: float,
    height: int,
    width: int,
    rects: wp.array(dtype=wp.vec4i),
    previous: wp.array(dtype=wp.vec4i),
):
    """Per object (one block each: ``wp.launch_tiled(dim=[B], block_dim=RECT_BLOCK)``): move ``rects[b]`` to
    ``previous[b]``, then write the pixel rectangle of the object at ``poses[b]``: the projection of the corners
    of its object-frame boxes (``boxes[2 k]`` = lo, ``boxes[2 k + 1]`` = hi for its boxes ``k`` in
    ``box_offsets[b] .. box_offsets[b + 1]``, which hold every vertex) grown by one pixel (float rounding),
    clamped to the image.

    The projection of a box in front of the camera is the convex hull of its projected corners, and it holds the
    projection of every vertex inside the box, so the rectangle holds every pixel the render can write. Corners on
    both sides of the near plane give the whole image; all of them behind it (or a non-finite pose) an empty
    rectangle: the rasteriser discards every face there. Not differentiable (integer output); launch it off the
    tape."""
    b, lane = wp.tid()
    T = poses[b]
    K = intrinsics[b]
    x_lo = float(1.0e30)
    y_lo = float(1.0e30)
    x_hi = float(-1.0e30)
    y_hi = float(-1.0e30)
    in_front = int(0)
    behind = int(0)
    for k in range(box_offsets[b] + lane, box_offsets[b + 1], wp.block_dim()):
        lo = boxes[2 * k]
        hi = boxes[2 * k + 1]
        for c in range(8):
            corner = wp.vec3(wp.where((c & 1) != 0, hi[0], lo[0]), wp.where((c & 2) != 0, hi[1], lo[1]),
                             wp.where((c & 4) != 0, hi[2], lo[2]))
            p = project(K, object_to_camera(T, corner))
            if p[2] >= near:  # false for NaN
                in_front += 1
                x_lo = wp.min(x_lo, p[0])
                y_lo = wp.min(y_lo, p[1])
                x_hi = wp.max(x_hi, p[0])
                y_hi = wp.max(y_hi, p[1])
            else:
                behind += 1
    # every thread reads the block's results, outside the branch (the rule of every tile kernel here: on CUDA
    # the adjoint of a tile read synchronises the block)
    x_lo_all = wp.tile_min(wp.tile(x_lo))[0]
    y_lo_all = wp.tile_min(wp.tile(y_lo))[0]
    x_hi_all = wp.tile_max(wp.tile(x_hi))[0]
    y_hi_all = wp.tile_max(wp.tile(y_hi))[0]
    front_all = wp.tile_sum(wp.tile(in_front))[0]
    behind_all = wp.tile_sum(wp.tile(behind))[0]
    if lane == 0:
        previous[b] = rects[b]
        r = EMPTY_RECT
        if behind_all == 0 and front_all > 0:
            # clamp in floating point before int(), as the rasteriser does (coordinates beyond 2^31 stay safe)
            x0 = wp.max(x_lo_all - 1.0, 0.0)
            y0 = wp.max(y_lo_all - 1.0, 0.0)
            x1 = wp.min(x_hi_all + 1.0, float(width - 1))
            y1 = wp.min(y_hi_all + 1.0, float(height - 1))
            if x0 <= x1 and y0 <= y1:
                r = wp.vec4i(int(wp.ceil(x0)), int(wp.ceil(y0)), int(wp.floor(x1)), int(wp.floor(y1)))
        elif front_all > 0:
            r = full_rect(height, width)
        rects[b] = r
