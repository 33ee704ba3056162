"""Coarse-to-fine levels: a feature map and its target mask average-pooled by an integer factor.

Pooled pixel ``(x, y)`` of object ``b`` averages the ``factor x factor`` block of full-resolution pixels
``(x * factor + dx, y * factor + dy)``; the pooled image is ``(H // factor) x (W // factor)`` (a remainder at the
right and bottom is dropped, as ``torch.nn.functional.avg_pool2d`` does).

With a target mask, a block averages only its pixels inside the mask (every pixel where none is), and the pooled
mask keeps the blocks that are more than half inside. Both keep the coarse target consistent with the coarse
render, which samples each block's centre: a plain average blends the background into the object's border
pixels, and a block half inside (its centre on the silhouette) kept in the mask but left uncovered by the render at
the true pose costs ``c(|F_inp|)`` there, the largest term of a small object's image cost (measured: an object cut
by the frame's edge, BENCHMARKS.md "The target pyramid inside the mask"). A pooled mask that leaves out a border
pixel costs nothing: the image cost and the selected pixels count only pixels inside the mask.

The repose-warp loop launches this inside its captured graph, so a call's inputs are copied once, at full
resolution; under Warp's tape the adjoint spreads each pooled pixel's gradient evenly over the pixels it
averaged.
"""

import functools

import warp as wp


@functools.lru_cache(maxsize=None)
def make_pool_kernel(factor: int, channels: int):
    """Kernel pooling ``(B * H * W, channels)`` features and a ``(B * H * W,)`` uint8 mask by ``factor``
    (loops unrolled at compile time). Launch with ``dim = B * (H // factor) * (W // factor)``; ``use_mask == 0``
    leaves the pooled mask as it is."""
    inv_area = 1.0 / float(factor * factor)

    @wp.kernel(module="unique")
    def pool_level(
        features: wp.array2d(dtype=float),
        mask: wp.array(dtype=wp.uint8),
        use_mask: int,
        height: int,
        width: int,
        pooled_features: wp.array2d(dtype=float),
        pooled_mask: wp.array(dtype=wp.uint8),
    ):
        j = wp.tid()
        ph = height // wp.static(factor)
        pw = width // wp.static(factor)
        b = j // (ph * pw)
        q = j - b * ph * pw
        base = b * height * width + (q // pw) * wp.static(factor) * width + (q % pw) * wp.static(factor)
        inside = int(0)
        if use_mask != 0:
            for dy in range(wp.static(factor)):
                for dx in range(wp.static(factor)):
                    if mask[base + dy * width + dx] != wp.uint8(0):
                        inside += 1
        for c in range(wp.static(channels)):
            total = float(0.0)
            for dy in range(wp.static(factor)):
                for dx in range(wp.static(factor)):
                    if use_mask == 0 or inside == 0 or mask[base + dy * width + dx] != wp.uint8(0):
                        total += features[base + dy * width + dx, c]
            if use_mask == 0 or inside == 0:
                pooled_features[j, c] = total * wp.static(inv_area)
            else:
                pooled_features[j, c] = total / float(inside)
        if use_mask != 0:
            keep = wp.uint8(0)
            if 2 * inside > wp.static(factor * factor):
                keep = wp.uint8(1)
            pooled_mask[j] = keep

    return pool_level
