"""Barycentric interpolation of per-vertex attributes (features of any width, surface points)."""

import warp as wp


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
    """``pixel_features[i, c] = sum_k bary[i][k] * vertex_features[faces[f][k], c]`` for the features (width
    ``channels``), and the same of the object-frame vertices into ``pixel_points``, in one launch (dim =
    pixels). Pixels with ``face_id < 0`` get ``background`` features and zero points. Differentiable in
    ``vertex_features`` and ``bary``."""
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
