"""Image gradient of rendered features.

Rule: 1-pixel central differences ``g_u = (F[x+1] - F[x-1]) / 2``, ``g_v = (F[y+1] - F[y-1]) / 2`` over
every pixel of every channel. At the image border, with ``replicate_border`` the missing neighbour repeats the
border pixel (a half one-sided difference): the border of a crop is not an edge of the object, and zero padding
there (the published code's rule, ``replicate_border = 0``) invents one wherever the object is cut by the crop. Background pixels of
``F_rend`` hold the renderer's background value (0), so a stencil that straddles the silhouette differences
against it. Which of these gradients enter the normal equations is decided by the region rule of
:mod:`.normal_eqs`, not here.
"""

import warp as wp


@wp.func
def image_gradient(
    features: wp.array2d(dtype=float),
    i: int,
    c: int,
    x: int,
    y: int,
    height: int,
    width: int,
    replicate_border: int,
):
    """``(g_u, g_v)`` of channel ``c`` at flat pixel ``i`` (image column ``x``, row ``y``), the rule above;
    feature units per pixel. The normal-equation kernels call it directly (no gradient images are stored)."""
    here = float(0.0)  # zero padding (the published code's rule)
    if replicate_border != 0:
        here = features[i, c]
    right = here
    left = here
    down = here
    up = here
    if x + 1 < width:
        right = features[i + 1, c]
    if x > 0:
        left = features[i - 1, c]
    if y + 1 < height:
        down = features[i + width, c]
    if y > 0:
        up = features[i - width, c]
    return 0.5 * (right - left), 0.5 * (down - up)


@wp.kernel
def central_differences(
    features: wp.array2d(dtype=float),
    height: int,
    width: int,
    replicate_border: int,
    grad_u: wp.array2d(dtype=float),
    grad_v: wp.array2d(dtype=float),
):
    """Launch dim (pixels, d): the gradient images (for inspection and tests). Units: feature units per pixel."""
    i, c = wp.tid()
    gu, gv = image_gradient(features, i, c, i % width, (i // width) % height, height, width, replicate_border)
    grad_u[i, c] = gu
    grad_v[i, c] = gv
