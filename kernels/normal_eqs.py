"""Residuals, per-pixel feature Jacobians and per-object Gauss-Newton normal equations.

Pose increment ``xi = (omega, tau)`` (rotation first, radians then metres) of the left-multiplicative update
``R <- exp([omega]_x) R``, ``t <- t + tau``. For a surface point ``X_c`` (camera frame) of an object whose
pose has translation ``t``::

    dX_c / d omega = -[X_c - t]_x,      dX_c / d tau = I
    du / dX_c = [fx/z, s/z, -(fx x + s y)/z^2],   dv / dX_c = [0, fy/z, -fy y/z^2]

The rendered image moves with the surface, so the feature Jacobian carries a minus sign::

    J_c = d F_rend,c / d xi = -(g_u,c du/dxi + g_v,c dv/dxi)

with ``(g_u, g_v)`` the central-difference image gradient of :mod:`.gradient`. With ``e = F_inp - F_rend``
the Gauss-Newton step solves ``(J^T J) xi = J^T e``.

Region rules (which pixels enter the sums; ``target_mask``, when given, is intersected with each):

* ``REGION_MASK`` (0): every pixel of the rendered mask (the paper's wording).
* ``REGION_MASK_RING`` (1): the rendered mask and its 1-pixel 4-neighbour ring, i.e. every pixel where the
  zero-padded central differences see the object (the published code). A ring pixel borrows the surface
  point of its first masked neighbour (right, left, below, above).
* ``REGION_INTERIOR`` (2, the default of :func:`repose_warp.refine`): pixels whose whole 5-point stencil lies
  inside the rendered mask, so every gradient is a clean difference of surface features.

Per object the kernel reduces, over the selected pixels, a 29-vector: the 21 upper-triangular entries of
``H = sum J^T J`` (row-major), the 6 entries of ``g = sum J^T e``, the cost ``sum |e|^2`` and the pixel count.
"""

import functools

import warp as wp

REGION_MASK = 0
REGION_MASK_RING = 1
REGION_INTERIOR = 2

NORMAL_EQ_SIZE = 29
vec29 = wp.types.vector(length=NORMAL_EQ_SIZE, dtype=wp.float32)
vec6 = wp.types.vector(length=6, dtype=wp.float32)


@wp.func
def pose_translation(T: wp.mat44):
    return wp.vec3(T[0, 3], T[1, 3], T[2, 3])


@wp.func
def object_to_camera(T: wp.mat44, x: wp.vec3):
    return wp.vec3(
        T[0, 0] * x[0] + T[0, 1] * x[1] + T[0, 2] * x[2] + T[0, 3],
        T[1, 0] * x[0] + T[1, 1] * x[1] + T[1, 2] * x[2] + T[1, 3],
        T[2, 0] * x[0] + T[2, 1] * x[1] + T[2, 2] * x[2] + T[2, 3],
    )


@wp.func
def projection_pose_jacobian(xc: wp.vec3, t: wp.vec3, K: wp.mat33):
    """Rows ``du/dxi`` and ``dv/dxi`` (each a 6-vector, rotation first) at camera-frame point ``xc``."""
    inv_z = 1.0 / xc[2]
    a_u = wp.vec3(K[0, 0] * inv_z, K[0, 1] * inv_z, -(K[0, 0] * xc[0] + K[0, 1] * xc[1]) * inv_z * inv_z)
    a_v = wp.vec3(0.0, K[1, 1] * inv_z, -K[1, 1] * xc[1] * inv_z * inv_z)
    q = xc - t
    r_u = wp.cross(q, a_u)
    r_v = wp.cross(q, a_v)
    ju = vec6(r_u[0], r_u[1], r_u[2], a_u[0], a_u[1], a_u[2])
    jv = vec6(r_v[0], r_v[1], r_v[2], a_v[0], a_v[1], a_v[2])
    return ju, jv


@wp.func
def rendered_at(face_id: wp.array(dtype=wp.int32), base: int, x: int, y: int, height: int, width: int):
    if x < 0 or y < 0 or x >= width or y >= height:
        return False
    return face_id[base + y * width + x] >= 0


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
    if region == 0:
        if inside:
            src = i
    elif region == 1:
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
    else:
        if (
            inside
            and rendered_at(face_id, base, x + 1, y, height, width)
            and rendered_at(face_id, base, x - 1, y, height, width)
            and rendered_at(face_id, base, x, y + 1, height, width)
            and rendered_at(face_id, base, x, y - 1, height, width)
        ):
            src = i
    return src


@wp.kernel
def pixel_jacobians(
    face_id: wp.array(dtype=wp.int32),
    target_mask: wp.array(dtype=wp.uint8),
    use_target_mask: int,
    region: int,
    points_obj: wp.array2d(dtype=float),
    rendered: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    grad_u: wp.array2d(dtype=float),
    grad_v: wp.array2d(dtype=float),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    height: int,
    width: int,
    jacobian: wp.array3d(dtype=float),
    residual: wp.array2d(dtype=float),
    selected: wp.array(dtype=wp.int32),
):
    """Per-pixel ``J`` (pixels, d, 6), ``e`` (pixels, d) and selection flag; launch dim (pixels, d).

    The inspection twin of :func:`make_normal_equations_kernel` (same functions, nothing reduced); unselected
    pixels get zeros.
    """
    i, c = wp.tid()
    hw = height * width
    b = i // hw
    p = i - b * hw
    src = select_pixel(face_id, target_mask, use_target_mask, region, b, p % width, p // width, height, width)
    if src < 0:
        for k in range(6):
            jacobian[i, c, k] = 0.0
        residual[i, c] = 0.0
        if c == 0:
            selected[i] = 0
        return
    T = poses[b]
    xc = object_to_camera(T, wp.vec3(points_obj[src, 0], points_obj[src, 1], points_obj[src, 2]))
    ju, jv = projection_pose_jacobian(xc, pose_translation(T), intrinsics[b])
    j = -(grad_u[i, c] * ju + grad_v[i, c] * jv)
    for k in range(6):
        jacobian[i, c, k] = j[k]
    residual[i, c] = target[i, c] - rendered[i, c]
    if c == 0:
        selected[i] = 1


@functools.lru_cache(maxsize=None)
def make_normal_equations_kernel(channels: int):
    """Kernel reducing per-object normal equations for feature width ``channels`` (unrolled at compile time).

    Launch with ``dim = B * pixels_padded`` and ``block_dim = block``, where ``pixels_padded`` is ``H * W``
    rounded up to a multiple of ``block`` so that no thread block straddles two objects; each block sums its
    29-vectors in shared memory (``wp.tile_sum``) and adds them to ``normal_eqs[b]`` with one atomic per entry.
    ``normal_eqs`` must be zeroed first.
    """

    @wp.kernel(module="unique")
    def accumulate_normal_equations(
        face_id: wp.array(dtype=wp.int32),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        region: int,
        points_obj: wp.array2d(dtype=float),
        rendered: wp.array2d(dtype=float),
        target: wp.array2d(dtype=float),
        grad_u: wp.array2d(dtype=float),
        grad_v: wp.array2d(dtype=float),
        poses: wp.array(dtype=wp.mat44),
        intrinsics: wp.array(dtype=wp.mat33),
        height: int,
        width: int,
        pixels_padded: int,
        normal_eqs: wp.array(dtype=vec29),
    ):
        tid = wp.tid()
        b = tid // pixels_padded
        p = tid - b * pixels_padded
        out = vec29()
        src = int(-1)
        if p < height * width:
            src = select_pixel(face_id, target_mask, use_target_mask, region, b, p % width, p // width, height, width)
        if src >= 0:
            i = b * height * width + p
            T = poses[b]
            xc = object_to_camera(T, wp.vec3(points_obj[src, 0], points_obj[src, 1], points_obj[src, 2]))
            ju, jv = projection_pose_jacobian(xc, pose_translation(T), intrinsics[b])
            s_uu = float(0.0)
            s_uv = float(0.0)
            s_vv = float(0.0)
            r_u = float(0.0)
            r_v = float(0.0)
            cost = float(0.0)
            for c in range(wp.static(channels)):
                gu = grad_u[i, c]
                gv = grad_v[i, c]
                e = target[i, c] - rendered[i, c]
                s_uu += gu * gu
                s_uv += gu * gv
                s_vv += gv * gv
                r_u += gu * e
                r_v += gv * e
                cost += e * e
            for r in range(6):
                for q in range(6):
                    if q >= r:  # upper triangle, row-major: index r * (11 - r) / 2 + q
                        h = s_uu * ju[r] * ju[q] + s_uv * (ju[r] * jv[q] + jv[r] * ju[q]) + s_vv * jv[r] * jv[q]
                        out[r * (11 - r) // 2 + q] = h
            for r in range(6):
                out[21 + r] = -(r_u * ju[r] + r_v * jv[r])
            out[27] = cost
            out[28] = 1.0
        block_sum = wp.tile_sum(wp.tile(out, preserve_type=True))
        wp.tile_atomic_add(normal_eqs, block_sum, offset=b)

    return accumulate_normal_equations
