"""A refinement's result records, gathered from the loop's buffers in one launch (one thread per object).

Reading a result used to take one torch operation per field (selecting rows, dividing, rounding, casting), each
a kernel launch and host time on a GPU. :func:`finish_loop`, the last kernel of the loop (captured with it in the
CUDA graph), decides each object's convergence flag (:func:`.solve.convergence_flag`), gives an object that the
device checks flagged its initial pose back (:func:`.validate.keep_initial_pose`), and writes every derived record
into three packed buffers in the result's own dtypes, so that the host only copies them. With ``T`` iterations
and ``B`` objects:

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
from .solve import convergence_flag
from .validate import keep_initial_pose

__all__ = ["finish_loop"]


@wp.func
def as_flag(value: wp.int32):
    flag = wp.uint8(0)
    if value != 0:
        flag = wp.uint8(1)
    return flag


@wp.kernel
def finish_loop(
    # the last iteration's records, for the convergence flags (solve.convergence_flag)
    steps: wp.array(dtype=wp.spatial_vector),
    last_status: wp.array(dtype=wp.int32),
    last_accepted: wp.array(dtype=wp.int32),
    accepted_before: wp.array(dtype=wp.int32),
    has_before: int,
    cost_in: wp.array2d(dtype=wp.float64),
    cost_out: wp.array2d(dtype=wp.float64),
    poses_in: wp.array(dtype=wp.mat44),
    converge_rotation: float,
    converge_translation: float,
    converge_cost: float,
    # the device checks' flags (keep_initial: they ran) and the pose history
    keep_initial: int,
    errors: wp.array(dtype=wp.int32),
    history: wp.array2d(dtype=wp.mat44),
    # the loop's buffers and the row plan
    neq: wp.array3d(dtype=wp.float32),
    image_costs: wp.array3d(dtype=wp.float64),
    damping_rows: wp.array2d(dtype=wp.float32),
    result_rows: wp.array(dtype=wp.int64),
    damping_used: wp.array(dtype=wp.int64),
    status: wp.array2d(dtype=wp.int32),
    accepted: wp.array2d(dtype=wp.int32),
    gained: wp.array2d(dtype=wp.int32),
    # outputs
    converged: wp.array(dtype=wp.int32),
    floats: wp.array2d(dtype=wp.float32),
    counts: wp.array2d(dtype=wp.int64),
    flags: wp.array2d(dtype=wp.uint8),
):
    """Per object (launch dim = B): its convergence flag into ``converged``, with ``keep_initial`` its initial
    pose back where ``errors`` flags it (then not converged), and its records (see the module docstring)."""
    b = wp.tid()
    flag = convergence_flag(b, steps, last_status, last_accepted, accepted_before, has_before, cost_in, cost_out,
                            poses_in, converge_rotation, converge_translation, converge_cost)
    if keep_initial != 0:
        if keep_initial_pose(errors, history, b):
            flag = 0
    converged[b] = flag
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
    flags[2 * T, b] = as_flag(flag)
