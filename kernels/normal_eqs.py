"""Residuals, per-pixel feature Jacobians and per-object Gauss-Newton normal equations.

For a selected pixel with surface point ``X_c`` (camera frame), the projection's pose Jacobian
``(du/dxi, dv/dxi)`` comes from :func:`.camera.projection_pose_jacobian`. The rendered image moves with the
surface, so the feature Jacobian of channel ``c`` carries a minus sign::

    J_c = d F_rend,c / d xi = -(g_u,c du/dxi + g_v,c dv/dxi)

with ``(g_u, g_v)`` the central-difference image gradient of :mod:`.gradient`. With ``e = F_inp - F_rend`` the
Gauss-Newton step solves ``(J^T J) xi = J^T e``.

Region rules (which pixels enter the sums; ``target_mask``, when used, is intersected with each):

* ``REGION_MASK`` (0): every pixel of the rendered mask (the paper's wording).
* ``REGION_MASK_RING`` (1): the rendered mask and its 1-pixel 4-neighbour ring, i.e. every pixel where the
  zero-padded central differences see the object (the published code). A ring pixel borrows the surface
  point of its first masked neighbour (right, left, below, above).
* ``REGION_INTERIOR`` (2): pixels whose whole 5-point stencil lies inside the rendered mask and on one surface,
  so every gradient is a clean difference of surface features: each of the four neighbours' surface points lies
  within ``max_gap`` pixel footprints (the pixel's camera depth over the focal length ``fx``) of the pixel's
  own. A stencil across a self-occlusion edge (a handle in front of the body behind it) fails that test: its
  central difference is a jump between two surfaces, not a gradient of either, and its huge ``J^T J`` would
  shorten every step (measured: the finest level then crawled in depth, BENCHMARKS.md "One surface per
  stencil").

Any other code selects no pixel.

Robust weights (:mod:`.robust`): each selected pixel's terms are weighted by ``w(|e|)`` (iteratively reweighted
least squares), and its robust cost ``c(|e|)`` (``|e|^2`` for plain least squares) is summed.

Per object the reduction writes a ``NORMAL_EQ_SIZE``-vector laid out as ``[H upper triangle (HESSIAN_SIZE
entries, row-major; slot of (r, q) from hessian_slot) | g (6) | cost | count | informative]``: ``H = sum w J^T
J``, ``g = sum w J^T e``, ``cost = sum c(|e|)``, the number of selected pixels and the number of informative ones
(interior pixels, away from the silhouette, whose image gradient norm over all channels exceeds
``min_gradient``: the texture's own information).

Beside it, in float64, the *image cost* ``(sum, count)``: the robust cost summed over every pixel of the object's
image (inside the target mask when one is used), and their number. It is what step control compares between
poses: unlike the selected pixels, that pixel set does not move with the pose, so a pose cannot lower it by
rendering fewer pixels.

The reduction visits only the pixels of the render's rectangle (:mod:`.bounds`) grown by one pixel, which holds
every pixel a region rule can select. The image cost is split the same way: a pixel the render does not cover
has ``e = F_inp`` whatever the pose, so its cost ``c(|F_inp|)`` is summed once per call over the whole image
(:func:`make_image_baseline_kernel`, the *baseline*, which also counts the pixels), and the reduction adds, for each
covered pixel, ``c(|e|) - c(|F_inp|)``: the same sum, over the pixels the pose changes. Both are summed in
float64, so that the baseline cancels to float64 rounding: near convergence the image cost is far smaller than
the baseline.
"""

import functools

import warp as wp

from .bounds import rect_area, rect_dilate, rect_pixel
from .gradient import image_gradient
from .camera import object_to_camera, pose_translation, projection_pose_jacobian, vec6
from .robust import robust_weight_cost

REGION_MASK = wp.constant(0)
REGION_MASK_RING = wp.constant(1)
REGION_INTERIOR = wp.constant(2)

# layout of one object's reduced normal equations
HESSIAN_SIZE = wp.constant(21)  # upper triangle of the symmetric 6x6 H
GRADIENT_OFFSET = wp.constant(21)  # g = J^T e, 6 entries
COST_INDEX = wp.constant(27)  # sum |e|^2
COUNT_INDEX = wp.constant(28)  # selected pixels
INFORMATIVE_INDEX = wp.constant(29)  # selected pixels with a non-vanishing image gradient
NORMAL_EQ_SIZE = 30
neq_vector = wp.types.vector(length=NORMAL_EQ_SIZE, dtype=wp.float32)
IMAGE_COST_SIZE = 2  # (sum c(|e|) over every pixel of the image, inside the target mask if used; those pixels)

__all__ = ["REGION_MASK", "REGION_MASK_RING", "REGION_INTERIOR", "HESSIAN_SIZE", "GRADIENT_OFFSET", "COST_INDEX",
           "COUNT_INDEX", "INFORMATIVE_INDEX", "NORMAL_EQ_SIZE", "IMAGE_COST_SIZE", "neq_vector", "vec6",
           "hessian_slot", "select_pixel", "stencil_on_one_surface", "pixel_pose_jacobian",
           "channel_terms", "pixel_jacobians", "reduction_threads",
           "make_normal_equations_kernel", "make_image_baseline_kernel"]


@wp.func
def hessian_slot(r: int, q: int):
    """Index of ``H[r, q]`` (``r <= q``) in the row-major upper triangle."""
    return r * (11 - r) // 2 + q


@wp.func
def rendered_at(face_id: wp.array(dtype=wp.int32), base: int, x: int, y: int, height: int, width: int):
    if x < 0 or y < 0 or x >= width or y >= height:
        return False
    return face_id[base + y * width + x] >= 0


@wp.func
def interior_pixel(face_id: wp.array(dtype=wp.int32), base: int, x: int, y: int, height: int, width: int):
    """The pixel and its four neighbours are rendered: its central differences see only surface features."""
    return (
        rendered_at(face_id, base, x, y, height, width)
        and rendered_at(face_id, base, x + 1, y, height, width)
        and rendered_at(face_id, base, x - 1, y, height, width)
        and rendered_at(face_id, base, x, y + 1, height, width)
        and rendered_at(face_id, base, x, y - 1, height, width)
    )


@wp.func
def select_pixel(
    face_id: wp.array(dtype=wp.int32),
    target_mask: wp.array(dtype=wp.uint8),
    use_target_mask: int,
    region: int,
    b: int,
    x: int,
    y: int,
    height: int,
    width: int,
):
    """Flat index of the pixel whose surface point serves pixel (b, x, y), or -1 if it is not selected."""
    base = b * height * width
    i = base + y * width + x
    if use_target_mask != 0:
        if target_mask[i] == wp.uint8(0):
            return -1
    inside = rendered_at(face_id, base, x, y, height, width)
    src = int(-1)
    if region == REGION_MASK:
        if inside:
            src = i
    elif region == REGION_MASK_RING:
        if inside:
            src = i
        elif rendered_at(face_id, base, x + 1, y, height, width):
            src = i + 1
        elif rendered_at(face_id, base, x - 1, y, height, width):
            src = i - 1
        elif rendered_at(face_id, base, x, y + 1, height, width):
            src = i + width
        elif rendered_at(face_id, base, x, y - 1, height, width):
            src = i - width
    elif region == REGION_INTERIOR:
        if interior_pixel(face_id, base, x, y, height, width):
            src = i
    return src


@wp.func
def surface_point(points_obj: wp.array2d(dtype=float), i: int):
    return wp.vec3(points_obj[i, 0], points_obj[i, 1], points_obj[i, 2])


@wp.func
def stencil_on_one_surface(points_obj: wp.array2d(dtype=float), i: int, width: int, limit: float):
    """The surface points of pixel ``i``'s four neighbours (all rendered) lie within ``limit`` metres of its own
    (squared distances: no square root, no undefined adjoint at a zero distance)."""
    x = surface_point(points_obj, i)
    limit_sq = limit * limit
    return (
        wp.length_sq(surface_point(points_obj, i + 1) - x) <= limit_sq
        and wp.length_sq(surface_point(points_obj, i - 1) - x) <= limit_sq
        and wp.length_sq(surface_point(points_obj, i + width) - x) <= limit_sq
        and wp.length_sq(surface_point(points_obj, i - width) - x) <= limit_sq
    )


@wp.func
def pixel_pose_jacobian(
    face_id: wp.array(dtype=wp.int32),
    target_mask: wp.array(dtype=wp.uint8),
    use_target_mask: int,
    region: int,
    max_gap: float,
    points_obj: wp.array2d(dtype=float),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    b: int,
    p: int,
    height: int,
    width: int,
):
    """``(selected, du/dxi, dv/dxi)`` of pixel ``p`` of object ``b``: the region rule (``REGION_INTERIOR`` with
    its one-surface test, ``max_gap`` pixel footprints), then the projection Jacobian at the surface point that
    serves the pixel (zeros when it is not selected)."""
    src = select_pixel(face_id, target_mask, use_target_mask, region, b, p % width, p // width, height, width)
    ju = vec6()
    jv = vec6()
    if src >= 0:
        T = poses[b]
        K = intrinsics[b]
        xc = object_to_camera(T, surface_point(points_obj, src))
        if region == REGION_INTERIOR:
            if not stencil_on_one_surface(points_obj, src, width, max_gap * xc[2] / K[0, 0]):
                src = -1
        if src >= 0:
            ju, jv = projection_pose_jacobian(xc, pose_translation(T), K)
    return src >= 0, ju, jv


@wp.func
def channel_terms(
    rendered: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    i: int,
    c: int,
    x: int,
    y: int,
    height: int,
    width: int,
    replicate_border: int,
):
    """``(e, g_u, g_v)`` of channel ``c`` at flat pixel ``i`` (column ``x``, row ``y`` of its image): residual
    ``F_inp - F_rend`` and the render's image gradient (:func:`.gradient.image_gradient`, computed here from the
    render, not read from a gradient image); the channel's Jacobian is ``-(g_u du/dxi + g_v dv/dxi)``."""
    gu, gv = image_gradient(rendered, i, c, x, y, height, width, replicate_border)
    return target[i, c] - rendered[i, c], gu, gv


@wp.kernel
def pixel_jacobians(
    face_id: wp.array(dtype=wp.int32),
    target_mask: wp.array(dtype=wp.uint8),
    use_target_mask: int,
    region: int,
    max_gap: float,
    points_obj: wp.array2d(dtype=float),
    rendered: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    height: int,
    width: int,
    replicate_border: int,
    channels: int,
    robust: int,
    robust_scale: float,
    jacobian: wp.array3d(dtype=float),
    residual: wp.array2d(dtype=float),
    weight: wp.array(dtype=float),
):
    """Per-pixel ``J`` (pixels, d, 6), ``e`` (pixels, d) and robust weight (pixels,; -1 where not selected);
    launch dim = pixels.

    The inspection twin of :func:`make_normal_equations_kernel` (same functions, nothing reduced); unselected
    pixels get zeros.
    """
    i = wp.tid()
    hw = height * width
    b = i // hw
    p = i - b * hw
    ok, ju, jv = pixel_pose_jacobian(face_id, target_mask, use_target_mask, region, max_gap, points_obj, poses,
                                     intrinsics, b, p, height, width)
    r2 = float(0.0)
    for c in range(channels):
        e, gu, gv = channel_terms(rendered, target, i, c, p % width, p // width, height, width, replicate_border)
        j = -(gu * ju + gv * jv)
        if not ok:
            j = vec6()
            e = 0.0
        for k in range(6):
            jacobian[i, c, k] = j[k]
        residual[i, c] = e
        r2 += e * e
    w, cost = robust_weight_cost(r2, robust, robust_scale)
    if not ok:
        w = -1.0
    weight[i] = w


def reduction_threads(pixels: int, block: int, pixels_per_thread: int, max_pixels: int | None = None) -> int:
    """Threads per object of the reduction: ``pixels`` (at most ``max_pixels``, where given: the strided kernel
    of :func:`make_normal_equations_kernel` goes over larger rectangles in passes) split into blocks of ``block *
    pixels_per_thread`` pixels, rounded up to whole blocks (so that no thread block straddles two objects)."""
    span = block * pixels_per_thread
    if max_pixels is not None:
        pixels = min(pixels, max_pixels)
    return -(-pixels // span) * block


@wp.func
def image_cost_term(target: wp.array2d(dtype=float), i: int, channels: int, robust: int, robust_scale: float):
    """``c(|F_inp|)`` at flat pixel ``i``: its image cost where nothing is rendered (the render is 0 there)."""
    r2 = float(0.0)
    for c in range(channels):
        r2 += target[i, c] * target[i, c]
    w, cost = robust_weight_cost(r2, robust, robust_scale)
    return cost


@functools.lru_cache(maxsize=None)
def make_image_baseline_kernel(channels: int, pixels_per_thread: int = 1):
    """Kernel summing the image cost of an empty render, ``sum c(|F_inp|)``, and the number of pixels (inside
    the target mask when used) per object, in float64, and adding both into every row of ``rows`` (``(R, B,
    IMAGE_COST_SIZE)`` float64: the image costs a level's reductions accumulate into, zeroed first).

    Launch like :func:`make_normal_equations_kernel` (``dim = B * threads``, ``block_dim = block``). Once per
    call and level: the target does not change during the loop."""

    @wp.kernel(module="unique")
    def image_baseline(
        target: wp.array2d(dtype=float),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        pixels: int,
        threads_per_object: int,
        block: int,
        robust: int,
        robust_scale: float,
        rows: wp.array3d(dtype=wp.float64),
    ):
        tid = wp.tid()
        b = tid // threads_per_object
        t = tid - b * threads_per_object
        lane = t % block
        first = (t - lane) * wp.static(pixels_per_thread) + lane
        cost = wp.float64(0.0)
        count = wp.float64(0.0)
        for k in range(wp.static(pixels_per_thread)):
            p = first + k * block
            if p < pixels:
                i = b * pixels + p
                if use_target_mask == 0 or target_mask[i] != wp.uint8(0):
                    cost += wp.float64(image_cost_term(target, i, wp.static(channels), robust, robust_scale))
                    count += wp.float64(1.0)
        # every thread reads the block's sums (on CUDA the adjoint of a tile read synchronises the block)
        cost_sum = wp.tile_sum(wp.tile(cost))[0]
        count_sum = wp.tile_sum(wp.tile(count))[0]
        if t % wp.block_dim() == 0:  # one thread of each launched block (on the CPU a block is one thread)
            for r in range(rows.shape[0]):
                wp.atomic_add(rows, r, b, 0, cost_sum)
                wp.atomic_add(rows, r, b, 1, count_sum)

    return image_baseline


@functools.lru_cache(maxsize=None)
def make_pixel_terms(channels: int):
    """``pixel_terms(...) -> (neq_vector, float64)``: the normal-equation terms and the image cost's change of one
    pixel of a rectangle, for feature width ``channels`` (the reductions' per-pixel work)."""

    @wp.func
    def pixel_terms(
        face_id: wp.array(dtype=wp.int32),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        region: int,
        max_gap: float,
        points_obj: wp.array2d(dtype=float),
        rendered: wp.array2d(dtype=float),
        target: wp.array2d(dtype=float),
        poses: wp.array(dtype=wp.mat44),
        intrinsics: wp.array(dtype=wp.mat33),
        rect: wp.vec4i,
        n: int,
        b: int,
        height: int,
        width: int,
        replicate_border: int,
        robust: int,
        robust_scale: float,
        min_gradient: float,
    ):
        """The normal-equation terms and the image cost's change of pixel ``n`` of ``rect`` (object ``b``)."""
        out = neq_vector()
        cost_change = wp.float64(0.0)
        p = rect_pixel(rect, n, width)
        i = b * height * width + p
        if face_id[i] >= 0 and (use_target_mask == 0 or target_mask[i] != wp.uint8(0)):
            # the image cost's change where the render covers the pixel (elsewhere e = F_inp: baseline)
            r2_image = float(0.0)
            r2_empty = float(0.0)  # what the pixel's residual is where nothing is rendered: F_inp
            for c in range(wp.static(channels)):
                f_inp = target[i, c]
                e_image = f_inp - rendered[i, c]
                r2_image += e_image * e_image
                r2_empty += f_inp * f_inp
            w_image, cost_image = robust_weight_cost(r2_image, robust, robust_scale)
            w_empty, cost_empty = robust_weight_cost(r2_empty, robust, robust_scale)
            cost_change += wp.float64(cost_image) - wp.float64(cost_empty)
        ok, ju, jv = pixel_pose_jacobian(face_id, target_mask, use_target_mask, region, max_gap,
                                         points_obj, poses, intrinsics, b, p, height, width)
        if ok:
            # sum over channels of the 2x2 gradient products, then one outer product per pixel:
            # sum_c J_c^T J_c = s_uu ju ju^T + s_uv (ju jv^T + jv ju^T) + s_vv jv jv^T
            s_uu = float(0.0)
            s_uv = float(0.0)
            s_vv = float(0.0)
            r_u = float(0.0)
            r_v = float(0.0)
            r2 = float(0.0)
            x = p % width
            y = p // width
            for c in range(wp.static(channels)):
                e, gu, gv = channel_terms(rendered, target, i, c, x, y, height, width, replicate_border)
                s_uu += gu * gu
                s_uv += gu * gv
                s_vv += gv * gv
                r_u += gu * e
                r_v += gv * e
                r2 += e * e
            w, cost = robust_weight_cost(r2, robust, robust_scale)
            for r in range(6):
                for q in range(6):
                    if q >= r:
                        h = s_uu * ju[r] * ju[q] + s_uv * (ju[r] * jv[q] + jv[r] * ju[q]) + s_vv * jv[r] * jv[q]
                        out[hessian_slot(r, q)] += w * h
            for r in range(6):
                out[GRADIENT_OFFSET + r] += -w * (r_u * ju[r] + r_v * jv[r])
            out[COST_INDEX] += cost
            out[COUNT_INDEX] += 1.0
            # texture information: a non-vanishing gradient away from the silhouette (a featureless
            # texture has none, whatever its silhouette shows)
            if s_uu + s_vv > min_gradient * min_gradient:
                if interior_pixel(face_id, b * height * width, x, y, height, width):
                    out[INFORMATIVE_INDEX] += 1.0
        return out, cost_change

    return pixel_terms


@functools.lru_cache(maxsize=None)
def make_strided_terms(channels: int, pixels_per_thread: int):
    """``strided_terms(...) -> (neq_vector, float64)``: one thread's sums over its pixels of a rectangle of ``area``
    pixels, from pixel ``first``, in passes of ``threads_per_object * pixels_per_thread`` pixels (``pixels_per_thread``
    pixels ``block`` apart in each pass): the per-thread part of the strided reduction
    (:func:`make_normal_equations_kernel`) and of :func:`repose_warp.kernels.reduce_step.make_reduce_and_step_kernel`.
    A dynamic loop that accumulates, hence no adjoint."""
    pixel_terms = make_pixel_terms(channels)

    @wp.func
    def strided_terms(
        face_id: wp.array(dtype=wp.int32),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        region: int,
        max_gap: float,
        points_obj: wp.array2d(dtype=float),
        rendered: wp.array2d(dtype=float),
        target: wp.array2d(dtype=float),
        poses: wp.array(dtype=wp.mat44),
        intrinsics: wp.array(dtype=wp.mat33),
        rect: wp.vec4i,
        area: int,
        first: int,
        b: int,
        height: int,
        width: int,
        replicate_border: int,
        threads_per_object: int,
        block: int,
        robust: int,
        robust_scale: float,
        min_gradient: float,
    ):
        out = neq_vector()
        cost_change = wp.float64(0.0)
        for base in range(first, area, threads_per_object * wp.static(pixels_per_thread)):
            for k in range(wp.static(pixels_per_thread)):
                n = base + k * block
                if n < area:
                    terms, change = pixel_terms(face_id, target_mask, use_target_mask, region, max_gap, points_obj,
                                                rendered, target, poses, intrinsics, rect, n, b, height, width,
                                                replicate_border, robust, robust_scale, min_gradient)
                    out += terms
                    cost_change += change
        return out, cost_change

    return strided_terms


@functools.lru_cache(maxsize=None)
def make_normal_equations_kernel(channels: int, pixels_per_thread: int = 1, strided: bool = False):
    """Kernel reducing per-object normal equations for feature width ``channels`` (unrolled at compile time).

    Launch with ``dim = B * threads`` and ``block_dim = block``, where ``threads`` is
    :func:`reduction_threads` ``(H * W, block, pixels_per_thread)``. The pixels visited are those of the render's
    rectangle ``rects[b]`` grown by one pixel (:mod:`.bounds`), numbered row-major: block ``k`` of an object covers
    its pixels ``[k * block * pixels_per_thread, (k + 1) * block * pixels_per_thread)`` (blocks past the
    rectangle return at once); each thread adds ``pixels_per_thread`` pixels, ``block`` apart (neighbouring
    threads read neighbouring pixels), in registers, then the block sums its vectors in shared memory
    (``wp.tile_sum``) and adds them to ``normal_eqs[b]`` with one atomic per entry: the shared-memory reduction,
    the costly part, runs once per ``pixels_per_thread`` pixels. ``normal_eqs`` must be zeroed first, and
    ``image_cost`` ((B, IMAGE_COST_SIZE) float64) hold the image baseline (:func:`make_image_baseline_kernel`):
    the reduction adds the covered pixels' change of the image cost.

    ``strided`` (no adjoint: refiners without Warp's tape): the object's threads may cover fewer pixels than its
    rectangle (:func:`reduction_threads` with ``max_pixels``); they then go over it in passes of ``threads *
    pixels_per_thread`` pixels, block ``k`` adding its span of each pass in registers before its one tile sum. A
    rectangle that one pass covers is summed exactly as without ``strided``; launches over large images (full
    frames with small objects) then start far fewer blocks that would find nothing to do.
    """
    pixel_terms = make_pixel_terms(channels)
    strided_terms = make_strided_terms(channels, pixels_per_thread) if strided else None

    @wp.kernel(module="unique", enable_backward=not strided)
    def accumulate_normal_equations(
        face_id: wp.array(dtype=wp.int32),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        region: int,
        max_gap: float,
        points_obj: wp.array2d(dtype=float),
        rendered: wp.array2d(dtype=float),
        target: wp.array2d(dtype=float),
        poses: wp.array(dtype=wp.mat44),
        intrinsics: wp.array(dtype=wp.mat33),
        rects: wp.array(dtype=wp.vec4i),
        height: int,
        width: int,
        replicate_border: int,
        threads_per_object: int,
        block: int,
        robust: int,
        robust_scale: float,
        min_gradient: float,
        normal_eqs: wp.array(dtype=neq_vector),
        image_cost: wp.array2d(dtype=wp.float64),
    ):
        tid = wp.tid()
        b = tid // threads_per_object
        t = tid - b * threads_per_object
        lane = t % block
        start = (t - lane) * wp.static(pixels_per_thread)  # the block's first pixel of the rectangle
        # a ring pixel (REGION_MASK_RING) lies one pixel outside the rendered pixels
        rect = rect_dilate(rects[b], 1, height, width)
        area = rect_area(rect)
        if start >= area:
            return  # the whole block is past the rectangle (uniform over the block, before its tile sum)
        first = start + lane
        out = neq_vector()
        cost_change = wp.float64(0.0)
        if wp.static(strided):
            # passes of the object's threads over its rectangle (one where they cover it at once)
            out, cost_change = strided_terms(face_id, target_mask, use_target_mask, region, max_gap, points_obj,
                                             rendered, target, poses, intrinsics, rect, area, first, b, height, width,
                                             replicate_border, threads_per_object, block, robust, robust_scale,
                                             min_gradient)
        else:
            for k in range(wp.static(pixels_per_thread)):
                n = first + k * block
                if n < area:
                    terms, change = pixel_terms(face_id, target_mask, use_target_mask, region, max_gap, points_obj,
                                                rendered, target, poses, intrinsics, rect, n, b, height, width,
                                                replicate_border, robust, robust_scale, min_gradient)
                    out += terms
                    cost_change += change
        block_sum = wp.tile_sum(wp.tile(out, preserve_type=True))
        wp.tile_atomic_add(normal_eqs, block_sum, offset=b)
        # every thread reads the block's sum: on CUDA the adjoint of a tile read synchronises the block, so a
        # read inside the branch below hung the taped loop's backward (H200, 2026-12-21)
        change_sum = wp.tile_sum(wp.tile(cost_change))[0]
        if t % wp.block_dim() == 0:  # one thread of each launched block (on the CPU a block is one thread)
            wp.atomic_add(image_cost, b, 0, change_sum)

    return accumulate_normal_equations
