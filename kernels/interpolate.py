"""Barycentric interpolation of per-vertex attributes (features of any width, surface points)."""

import warp as wp


@wp.kernel
def interpolate_attributes(
    face_id: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    vertex_attributes: wp.array2d(dtype=float),
    background: float,
    pixel_attributes: wp.array2d(dtype=float),
):
    """``pixel_attributes[i, c] = sum_k bary[i][k] * vertex_attributes[faces[f][k], c]``; launch dim (pixels, d).

    Pixels with ``face_id < 0`` get ``background``. Differentiable in ``vertex_attributes`` and ``bary``.
    """
    i, c = wp.tid()
    f = face_id[i]
    if f < 0:
        pixel_attributes[i, c] = background
        return
    tri = faces[f]
    w = bary[i]
    pixel_attributes[i, c] = (
        w[0] * vertex_attributes[tri[0], c]
        + w[1] * vertex_attributes[tri[1], c]
        + w[2] * vertex_attributes[tri[2], c]
    )
