"""A refinement's result records, gathered from the loop's buffers in one launch (one thread per object).

Reading a result used to take one torch operation per field (selecting rows, dividing, rounding, casting), each
a kernel launch and host time on a GPU. This kernel, the last of the loop (captured with it in the CUDA graph),
writes every derived record into three packed buffers in the result's own dtypes, so that the host only copies
them. With ``T`` iterations and ``B`` objects:

* ``floats`` (3T + 1, B) float32: rows ``0 .. T-1`` the mean robust cost over the selected pixels at the pose
  each iteration started from (``cost / max(count, 1)`` of its normal equations); rows ``T .. 2T`` the mean image
  cost at each pose of the history (``max(sum / max(count, 1), 0)`` of its float64 image-cost record, rounded to
  float32 last); rows ``2T + 1 .. 3T`` the damping each iteration's solve used;
* ``counts`` (2T, B) int64: rows ``0 .. T-1`` the selected pixels at those poses, rows ``T .. 2T-1`` the step
  status;
* ``flags`` (2T + 1, B) uint8 (0 / 1, read as bool): rows ``0 .. T-1`` accepted, ``T .. 2T-1`` gained, ``2T``
  converged.

``result_rows`` (T + 1) names the row of ``neq`` / ``image_costs`` for each pose of the history, ``damping_used``
(T) the row of ``damping_rows`` each iteration's solve read (the refiner's row plan).
"""

import warp as wp

from .normal_eqs import COST_INDEX, COUNT_INDEX

__all__ = ["gather_result_records"]


@wp.func
def as_flag(value: wp.int32):
    flag = wp.uint8(0)
    if value != 0:
        flag = wp.uint8(1)
    return flag


@wp.kernel
def gather_result_records(
    neq: wp.array3d(dtype=wp.float32),
    image_costs: wp.array3d(dtype=wp.float64),
    damping_rows: wp.array2d(dtype=wp.float32),
    result_rows: wp.array(dtype=wp.int64),
    damping_used: wp.array(dtype=wp.int64),
    status: wp.array2d(dtype=wp.int32),
    accepted: wp.array2d(dtype=wp.int32),
    gained: wp.array2d(dtype=wp.int32),
    converged: wp.array(dtype=wp.int32),
    floats: wp.array2d(dtype=wp.float32),
    counts: wp.array2d(dtype=wp.int64),
    flags: wp.array2d(dtype=wp.uint8),
):
    b = wp.tid()
    T = status.shape[0]
    for j in range(T + 1):
        r = int(result_rows[j])
        total = image_costs[r, b, 0]
        pixels = image_costs[r, b, 1]
        floats[T + j, b] = wp.float32(wp.max(total / wp.max(pixels, wp.float64(1.0)), wp.float64(0.0)))
        if j < T:
            count = neq[r, b, COUNT_INDEX]
            floats[j, b] = neq[r, b, COST_INDEX] / wp.max(count, 1.0)
            counts[j, b] = wp.int64(wp.round(count))
            counts[T + j, b] = wp.int64(status[j, b])
            floats[2 * T + 1 + j, b] = damping_rows[int(damping_used[j]), b]
            flags[j, b] = as_flag(accepted[j, b])
            flags[T + j, b] = as_flag(gained[j, b])
    flags[2 * T, b] = as_flag(converged[b])
