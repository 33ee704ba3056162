"""Barycentric interpolation of per-vertex attributes (features of any width, surface points).

Called per pixel by the rasteriser's resolve pass (:func:`.rasterize.resolve_pixels`), so that one launch turns
the z-buffer into the rendered features and surface points.
"""

import warp as wp


@wp.func
def interpolate_pixel(
    i: int,
    tri: wp.vec3i,
    w: wp.vec3,
    vertex_features: wp.array2d(dtype=float),
    vertices: wp.array(dtype=wp.vec3),
    channels: int,
    pixel_features: wp.array2d(dtype=float),
    pixel_points: wp.array2d(dtype=float),
):
    """``pixel_features[i, c] = sum_k w[k] * vertex_features[tri[k], c]`` for the ``channels`` features, and the
    same of the object-frame vertices into ``pixel_points[i]``. Differentiable in ``vertex_features`` and ``w``."""
    for c in range(channels):
        pixel_features[i, c] = (
            w[0] * vertex_features[tri[0], c] + w[1] * vertex_features[tri[1], c] + w[2] * vertex_features[tri[2], c]
        )
    p = w[0] * vertices[tri[0]] + w[1] * vertices[tri[1]] + w[2] * vertices[tri[2]]
    for k in range(3):
        pixel_points[i, k] = p[k]


@wp.func
def background_pixel(i: int, channels: int, background: float, pixel_features: wp.array2d(dtype=float),
                     pixel_points: wp.array2d(dtype=float)):
    """A pixel no face covers: ``background`` features, zero surface point."""
    for c in range(channels):
        pixel_features[i, c] = background
    for k in range(3):
        pixel_points[i, k] = 0.0
