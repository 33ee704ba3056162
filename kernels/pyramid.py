"""Coarse-to-fine levels: a feature map and its target mask average-pooled by an integer factor.

Pooled pixel ``(x, y)`` of object ``b`` averages the ``factor x factor`` block of full-resolution pixels
``(x * factor + dx, y * factor + dy)``; the pooled image is ``(H // factor) x (W // factor)`` (a remainder at the
right and bottom is dropped, as ``torch.nn.functional.avg_pool2d`` does). The pooled mask keeps the blocks that
are at least half inside. The repose-warp loop launches this inside its captured graph, so a call's inputs are
copied once, at full resolution; under Warp's tape the adjoint spreads each pooled pixel's gradient evenly
over its block.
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
        for c in range(wp.static(channels)):
            total = float(0.0)
            for dy in range(wp.static(factor)):
                for dx in range(wp.static(factor)):
                    total += features[base + dy * width + dx, c]
            pooled_features[j, c] = total * wp.static(inv_area)
        if use_mask != 0:
            inside = int(0)
            for dy in range(wp.static(factor)):
                for dx in range(wp.static(factor)):
                    if mask[base + dy * width + dx] != wp.uint8(0):
                        inside += 1
            keep = wp.uint8(0)
            if 2 * inside >= wp.static(factor * factor):
                keep = wp.uint8(1)
            pooled_mask[j] = keep

    return pool_level
