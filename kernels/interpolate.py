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


@wp.kernel
def interpolate_features_and_points(
    face_id: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    vertex_features: wp.array2d(dtype=float),
    vertices: wp.array(dtype=wp.vec3),
    channels: int,
    background: float,
    pixel_features: wp.array2d(dtype=float),
    pixel_points: wp.array2d(dtype=float),
):
    """:func:`interpolate_attributes` of the features (width ``channels``) and of the object-frame vertices in
    one launch (dim = pixels). Background pixels get ``background`` features and zero points."""
    i = wp.tid()
    f = face_id[i]
    if f < 0:
        for c in range(channels):
            pixel_features[i, c] = background
        for k in range(3):
            pixel_points[i, k] = 0.0
        return
    tri = faces[f]
    w = bary[i]
    for c in range(channels):
        pixel_features[i, c] = (
            w[0] * vertex_features[tri[0], c] + w[1] * vertex_features[tri[1], c] + w[2] * vertex_features[tri[2], c]
        )
    p = w[0] * vertices[tri[0]] + w[1] * vertices[tri[1]] + w[2] * vertices[tri[2]]
    for k in range(3):
        pixel_points[i, k] = p[k]
