"""Vertex transform and pinhole projection, batched over objects."""

import warp as wp


@wp.kernel
def transform_and_project(
    vertices_obj: wp.array(dtype=wp.vec3),
    vertex_object: wp.array(dtype=wp.int32),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    vertices_cam: wp.array(dtype=wp.vec3),
    vertices_px: wp.array(dtype=wp.vec3),
):
    """Object frame -> camera frame (``X_c = R X_o + t``) -> pixels.

    ``vertices_px[i] = (u, v, z)``: pixel coordinates ``u = (K X_c)_0 / z``, ``v = (K X_c)_1 / z`` and the
    camera-frame depth ``z`` (metres). For ``z <= 0`` the pixel coordinates are meaningless; the rasteriser
    discards such triangles through its near plane.
    """
    i = wp.tid()
    b = vertex_object[i]
    T = poses[b]
    x = vertices_obj[i]
    xc = wp.vec3(
        T[0, 0] * x[0] + T[0, 1] * x[1] + T[0, 2] * x[2] + T[0, 3],
        T[1, 0] * x[0] + T[1, 1] * x[1] + T[1, 2] * x[2] + T[1, 3],
        T[2, 0] * x[0] + T[2, 1] * x[1] + T[2, 2] * x[2] + T[2, 3],
    )
    vertices_cam[i] = xc
    p = intrinsics[b] * xc
    z = xc[2]
    inv_z = 0.0
    if z > 0.0:
        inv_z = 1.0 / z
    vertices_px[i] = wp.vec3(p[0] * inv_z, p[1] * inv_z, z)
