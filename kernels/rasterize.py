"""Z-buffer rasterisation: face id, perspective-correct barycentrics and depth per pixel.

Two passes:

1. :func:`rasterize_faces` - one thread per face; every pixel centre inside the projected triangle gets an
   ``atomic_min`` of a packed 64-bit key ``(quantised depth << 32) | face``: nearest face wins, ties go to the
   lower face index, so the result is deterministic.
2. :func:`resolve_pixels` - threads over each object's pixel rectangle (:mod:`.bounds`; the whole image for an
   unbounded render); decodes the winning face, recomputes exact perspective-correct barycentrics and depth in
   float32 from the projected vertices, and interpolates the per-vertex features and object-frame points there
   (:mod:`.interpolate`), in the same launch.

Both passes read the projected vertices either from ``vertices_px`` (written by
:func:`.project.transform_and_project`, the path under Warp's tape, whose adjoint flows through them) or, with
``project_here``, project each triangle's object-frame vertices themselves at the object's pose
(:func:`projected_vertex`): a render without a tape then needs no projection launch of its own.

Near plane: a triangle with any vertex at ``z < near`` is discarded whole (not clipped). Objects behind the
camera therefore render empty instead of wrapping around. A triangle's pixel bounding box is clamped to the image
in floating point before it becomes an integer, so triangles far larger than the image (or than 2^31 pixels)
cannot overflow it.
"""

import warp as wp

from .bounds import rect_area, rect_pixel, rect_union
from .camera import object_to_camera, project
from .interpolate import background_pixel, interpolate_pixel

EMPTY_KEY = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))
DEPTH_QUANTUM = wp.constant(1048576.0)  # key units per metre (~1 um); depths are clamped below 2000 m
MAX_KEY_DEPTH = wp.constant(2000.0)
INSIDE_EPS = wp.constant(1.0e-6)  # tolerance on normalised edge functions, keeps shared edges watertight
RESOLVE_PIXELS_PER_THREAD = 4  # pixels of its rectangle each thread of resolve_pixels / clear_depth_keys visits
PASS_PIXELS = 256 * 256  # pixels of a rectangle that one object's threads cover at once; larger ones take passes


def pixel_threads(pixels: int) -> int:
    """Threads per object of :func:`resolve_pixels` and :func:`clear_depth_keys` for ``H * W`` pixels: with
    :data:`RESOLVE_PIXELS_PER_THREAD` pixels each they cover the whole image or :data:`PASS_PIXELS` of it,
    whichever is smaller; a larger rectangle takes several passes (so that a full frame whose objects cover a
    small part of it does not start threads for all of its pixels)."""
    return -(-min(pixels, PASS_PIXELS) // RESOLVE_PIXELS_PER_THREAD)


@wp.func
def edge_function(a: wp.vec3, b: wp.vec3, px: float, py: float):
    """Twice the signed area of (a, b, p) in the image plane."""
    return (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])


@wp.func
def screen_weights(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, px: float, py: float, inv_area: float):
    """Screen-space barycentric weights ``(l0, l1, l2)`` of the pixel centre ``(px, py)`` (sum 1), with
    ``inv_area = 1 / edge_function(p0, p1, p2)``; used by both passes so that they agree on coverage."""
    l0 = edge_function(p1, p2, px, py) * inv_area
    l1 = edge_function(p2, p0, px, py) * inv_area
    return wp.vec3(l0, l1, 1.0 - l0 - l1)


@wp.func
def projected_vertex(i: int, b: int, project_here: int, vertices_px: wp.array(dtype=wp.vec3),
                     vertices: wp.array(dtype=wp.vec3), poses: wp.array(dtype=wp.mat44),
                     intrinsics: wp.array(dtype=wp.mat33)):
    """``(u, v, z)`` of vertex ``i`` of object ``b``: ``vertices_px[i]``, or with ``project_here`` its object-frame
    position ``vertices[i]`` transformed by ``poses[b]`` and projected by ``intrinsics[b]`` (the same functions as
    :func:`.project.transform_and_project`, so the same values)."""
    p = wp.vec3()
    if project_here != 0:
        p = project(intrinsics[b], object_to_camera(poses[b], vertices[i]))
    else:
        p = vertices_px[i]
    return p


@wp.kernel
def clear_depth_keys(depth_keys: wp.array(dtype=wp.int64), rects: wp.array(dtype=wp.vec4i),
                     threads_per_object: int, height: int, width: int):
    """Empty the z-buffer over each object's rectangle ``rects[b]`` (where the last render wrote its keys);
    launch dim = ``B * threads_per_object`` (:func:`pixel_threads`)."""
    tid = wp.tid()
    b = tid // threads_per_object
    t = tid - b * threads_per_object
    r = rects[b]
    area = rect_area(r)
    for base in range(t, area, threads_per_object * wp.static(RESOLVE_PIXELS_PER_THREAD)):  # passes
        for k in range(wp.static(RESOLVE_PIXELS_PER_THREAD)):
            q = base + k * threads_per_object
            if q < area:
                depth_keys[b * height * width + rect_pixel(r, q, width)] = EMPTY_KEY


@wp.kernel
def rasterize_faces(
    faces: wp.array(dtype=wp.vec3i),
    face_object: wp.array(dtype=wp.int32),
    vertices_px: wp.array(dtype=wp.vec3),
    project_here: int,
    vertices: wp.array(dtype=wp.vec3),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    near: float,
    height: int,
    width: int,
    depth_keys: wp.array(dtype=wp.int64),
):
    """Scatter each face into the z-buffer of its object (pixel centres at integer coordinates); the projected
    vertices from ``vertices_px`` or, with ``project_here``, projected here (:func:`projected_vertex`)."""
    f = wp.tid()
    tri = faces[f]
    b = face_object[f]
    p0 = projected_vertex(tri[0], b, project_here, vertices_px, vertices, poses, intrinsics)
    p1 = projected_vertex(tri[1], b, project_here, vertices_px, vertices, poses, intrinsics)
    p2 = projected_vertex(tri[2], b, project_here, vertices_px, vertices, poses, intrinsics)
    if wp.min(wp.min(p0[2], p1[2]), p2[2]) < near:
        return
    area = edge_function(p0, p1, p2[0], p2[1])
    if wp.abs(area) < 1.0e-12:
        return
    # clamp in floating point first: int() of a coordinate beyond 2^31 would overflow
    x_lo = wp.max(wp.min(wp.min(p0[0], p1[0]), p2[0]), 0.0)
    x_hi = wp.min(wp.max(wp.max(p0[0], p1[0]), p2[0]), float(width - 1))
    y_lo = wp.max(wp.min(wp.min(p0[1], p1[1]), p2[1]), 0.0)
    y_hi = wp.min(wp.max(wp.max(p0[1], p1[1]), p2[1]), float(height - 1))
    if not (x_lo <= x_hi and y_lo <= y_hi):  # also false for NaN coordinates
        return
    x_min = int(wp.ceil(x_lo))
    x_max = int(wp.floor(x_hi))
    y_min = int(wp.ceil(y_lo))
    y_max = int(wp.floor(y_hi))
    inv_area = 1.0 / area
    base = b * height * width
    for y in range(y_min, y_max + 1):
        py = float(y)
        for x in range(x_min, x_max + 1):
            l = screen_weights(p0, p1, p2, float(x), py, inv_area)
            if l[0] >= -INSIDE_EPS and l[1] >= -INSIDE_EPS and l[2] >= -INSIDE_EPS:
                inv_z = l[0] / p0[2] + l[1] / p1[2] + l[2] / p2[2]
                z = wp.min(1.0 / inv_z, MAX_KEY_DEPTH)
                key = (wp.int64(z * DEPTH_QUANTUM) << wp.int64(32)) | wp.int64(f)
                wp.atomic_min(depth_keys, base + y * width + x, key)


@wp.kernel
def resolve_pixels(
    depth_keys: wp.array(dtype=wp.int64),
    faces: wp.array(dtype=wp.vec3i),
    vertices_px: wp.array(dtype=wp.vec3),
    vertex_features: wp.array2d(dtype=float),
    vertices: wp.array(dtype=wp.vec3),
    project_here: int,
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    rects: wp.array(dtype=wp.vec4i),
    previous_rects: wp.array(dtype=wp.vec4i),
    threads_per_object: int,
    height: int,
    width: int,
    reset_keys: int,
    channels: int,
    background: float,
    face_id: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    pixel_features: wp.array2d(dtype=float),
    pixel_points: wp.array2d(dtype=float),
):
    """Per pixel of the rectangle holding ``rects[b]`` and ``previous_rects[b]`` (launch dim = ``B *
    threads_per_object``, :func:`pixel_threads`; full-image rectangles resolve the whole image): winning face
    (``-1`` = background), perspective-correct barycentrics, depth (metres), and the interpolated features (width
    ``channels``) and object-frame surface point.

    Barycentrics ``b_k = (l_k / z_k) / sum_j (l_j / z_j)`` from the screen-space weights ``l_k``; depth
    ``z = sum_k b_k z_k``. Background pixels get ``bary = 0``, ``depth = 0``, ``background`` features and a
    zero point. Differentiable in the projected vertices (through the barycentrics; ``project_here`` 0) and in
    ``vertex_features``. With ``project_here`` the winning face's vertices are projected here at the object's
    pose, as :func:`rasterize_faces` did (:func:`projected_vertex`). With ``reset_keys`` the
    z-buffer is cleared behind the read, ready for the next render (saves :func:`clear_depth_keys`; not under
    Warp's tape, whose adjoint replay reads the keys again).

    Pixels outside both rectangles are not written: a bounded render relies on them holding the background
    already (the previous render's rectangle is rewritten, so they do by induction; see :mod:`.bounds`).
    """
    tid = wp.tid()
    b = tid // threads_per_object
    t = tid - b * threads_per_object
    r = rect_union(rects[b], previous_rects[b])
    area = rect_area(r)
    whole = area == height * width  # then the q-th pixel of the rectangle is pixel q (saves the index arithmetic)
    # passes of the object's threads over the rectangle (one where they cover it at once)
    for base in range(t, area, threads_per_object * wp.static(RESOLVE_PIXELS_PER_THREAD)):
        for k in range(wp.static(RESOLVE_PIXELS_PER_THREAD)):
            q = base + k * threads_per_object
            if q < area:
                p = q
                if not whole:
                    p = rect_pixel(r, q, width)
                i = b * height * width + p
                key = depth_keys[i]
                if reset_keys != 0:
                    depth_keys[i] = EMPTY_KEY
                if key == EMPTY_KEY:
                    face_id[i] = -1
                    bary[i] = wp.vec3(0.0)
                    depth[i] = 0.0
                    background_pixel(i, channels, background, pixel_features, pixel_points)
                else:
                    f = int(key & wp.int64(0xFFFFFFFF))
                    tri = faces[f]
                    p0 = projected_vertex(tri[0], b, project_here, vertices_px, vertices, poses, intrinsics)
                    p1 = projected_vertex(tri[1], b, project_here, vertices_px, vertices, poses, intrinsics)
                    p2 = projected_vertex(tri[2], b, project_here, vertices_px, vertices, poses, intrinsics)
                    l = screen_weights(p0, p1, p2, float(p % width), float(p // width),
                                       1.0 / edge_function(p0, p1, p2[0], p2[1]))
                    q0 = l[0] / p0[2]
                    q1 = l[1] / p1[2]
                    q2 = l[2] / p2[2]
                    inv_sum = 1.0 / (q0 + q1 + q2)
                    w = wp.vec3(q0 * inv_sum, q1 * inv_sum, q2 * inv_sum)
                    face_id[i] = f
                    bary[i] = w
                    depth[i] = w[0] * p0[2] + w[1] * p1[2] + w[2] * p2[2]
                    interpolate_pixel(i, tri, w, vertex_features, vertices, channels, pixel_features, pixel_points)
