"""The normal-equation reduction with the step after it: one launch per render instead of two.

Between two renders of the loop (refiners without Warp's tape), each object's step needs its whole reduction: the
accept of the candidate just rendered compares its image cost with the current pose's, and the next solve reads
the normal equations the accept kept. Here the reduction's *last block* of each object does that step itself:

* every launched block of object ``b`` adds its sums (:func:`.normal_eqs.make_strided_terms`, then one tile sum
  and one atomic per entry, as :func:`.normal_eqs.make_normal_equations_kernel` does with ``strided``);
* its threads then make their atomics visible device-wide (:func:`device_fence`), the block synchronises (the
  tile sum of the image cost) and one thread counts the block in ``arrivals[b]``;
* the thread that counts the object's last block (it knows how many there are: the blocks that find pixels of
  the rectangle, at least one) fences again, zeroes ``arrivals[b]`` for the next launch and runs the step:
  :func:`.solve.accept_object` and / or :func:`.solve.solve_object`, the same functions the step kernels of
  :mod:`.solve` run, on the same values.

``tail`` selects the step: ``TAIL_SOLVE`` after a level's initial reduction (the first iteration's solve),
``TAIL_ACCEPT_SOLVE`` after an iteration's candidate (its accept, then the next iteration's solve from what the
accept wrote), ``TAIL_ACCEPT`` after a level's last candidate. The arrays of a step the tail does not run are
passed but not read. On the CPU a block is one thread: every thread counts itself, the last one runs the step.
"""

import functools

import warp as wp

from . import normal_eqs
from .bounds import rect_area, rect_dilate
from .normal_eqs import neq_vector
from .solve import accept_object, solve_object

TAIL_SOLVE = wp.constant(1)
TAIL_ACCEPT = wp.constant(2)
TAIL_ACCEPT_SOLVE = wp.constant(3)

__all__ = ["TAIL_SOLVE", "TAIL_ACCEPT", "TAIL_ACCEPT_SOLVE", "device_fence", "object_blocks",
           "make_reduce_and_step_kernel"]


@wp.func_native("""
#if defined(__CUDA_ARCH__)
__threadfence();
#endif
""")
def device_fence():
    """CUDA ``__threadfence()``: this thread's earlier writes (atomics included) are seen device-wide before its
    later ones (nothing on the CPU, whose threads run one after the other)."""
    ...


@wp.func
def object_blocks(area: int, threads_per_object: int, block: int, pixels_per_thread: int):
    """The blocks of ``block`` threads of one object that reach the tile sums: those whose first pixel lies inside
    the rectangle of ``area`` pixels (block 0 always)."""
    span = block * pixels_per_thread
    return wp.max(1, wp.min(threads_per_object // block, (area + span - 1) // span))


@functools.lru_cache(maxsize=None)
def make_reduce_and_step_kernel(channels: int, pixels_per_thread: int):
    """The strided reduction of :func:`.normal_eqs.make_normal_equations_kernel` (same arguments first, same
    launch: ``dim = B * threads``, ``block_dim = block``) followed by each object's step (module docstring).

    After ``image_cost``: ``tail`` (``TAIL_*``), ``arrivals`` ((B,) int32, zero before the first launch; every launch
    leaves it zero), the accept's arrays (:func:`.solve.accept_step`'s, less the candidate's normal equations and
    image cost, which are this reduction's ``normal_eqs`` and ``image_cost``), then the solve's
    (:func:`.solve.solve_step`'s, less ``min_pixels``, which the accept's gives)."""
    strided_terms = normal_eqs.make_strided_terms(channels, pixels_per_thread)

    @wp.kernel(module="unique", enable_backward=False)
    def reduce_and_step(
        # the reduction (normal_eqs.make_normal_equations_kernel, strided)
        face_id: wp.array(dtype=wp.int32),
        target_mask: wp.array(dtype=wp.uint8),
        use_target_mask: int,
        region: int,
        max_gap: float,
        points_obj: wp.array2d(dtype=float),
        rendered: wp.array2d(dtype=float),
        target: wp.array2d(dtype=float),
        poses: wp.array(dtype=wp.mat44),
        intrinsics: wp.array(dtype=wp.mat33),
        rects: wp.array(dtype=wp.vec4i),
        height: int,
        width: int,
        replicate_border: int,
        threads_per_object: int,
        block: int,
        robust: int,
        robust_scale: float,
        min_gradient: float,
        normal_eqs: wp.array(dtype=neq_vector),
        image_cost: wp.array2d(dtype=wp.float64),
        # which step, and the count of each object's blocks that are done
        tail: int,
        arrivals: wp.array(dtype=wp.int32),
        # the accept of the candidate whose normal equations and image cost this launch reduces
        current: wp.array(dtype=neq_vector),
        current_cost: wp.array2d(dtype=wp.float64),
        poses_in: wp.array(dtype=wp.mat44),
        candidates: wp.array(dtype=wp.mat44),
        damping_in: wp.array(dtype=float),
        status: wp.array(dtype=wp.int32),
        step_control: int,
        min_pixels: float,
        damping_factor: float,
        damping_min: float,
        damping_max: float,
        poses_out: wp.array(dtype=wp.mat44),
        current_out: wp.array(dtype=neq_vector),
        cost_out: wp.array2d(dtype=wp.float64),
        damping_out: wp.array(dtype=float),
        accepted: wp.array(dtype=wp.int32),
        # the solve of the next step
        solve_normal_eqs: wp.array(dtype=neq_vector),
        solve_damping: wp.array(dtype=float),
        min_rcond: float,
        max_rotation: float,
        max_translation: float,
        gain: float,
        gain_depth: float,
        gained_before: wp.array(dtype=wp.int32),
        accepted_before: wp.array(dtype=wp.int32),
        solve_poses: wp.array(dtype=wp.mat44),
        next_candidates: wp.array(dtype=wp.mat44),
        next_steps: wp.array(dtype=wp.spatial_vector),
        next_status: wp.array(dtype=wp.int32),
        next_gained: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        b = tid // threads_per_object
        t = tid - b * threads_per_object
        lane = t % block
        start = (t - lane) * wp.static(pixels_per_thread)  # the block's first pixel of the rectangle
        rect = rect_dilate(rects[b], 1, height, width)
        area = rect_area(rect)
        if start >= area and start > 0:
            return  # the whole block is past the rectangle (block 0 stays: someone has to run the step)
        out, cost_change = strided_terms(face_id, target_mask, use_target_mask, region, max_gap, points_obj, rendered,
                                         target, poses, intrinsics, rect, area, start + lane, b, height, width,
                                         replicate_border, threads_per_object, block, robust, robust_scale,
                                         min_gradient)
        block_sum = wp.tile_sum(wp.tile(out, preserve_type=True))
        wp.tile_atomic_add(normal_eqs, block_sum, offset=b)
        device_fence()  # each thread's atomics above, before the block's synchronisation in the next tile sum
        change_sum = wp.tile_sum(wp.tile(cost_change))[0]
        if t % wp.block_dim() == 0:  # one thread of each launched block (on the CPU a block is one thread)
            wp.atomic_add(image_cost, b, 0, change_sum)
            device_fence()
            expected = object_blocks(area, threads_per_object, block, wp.static(pixels_per_thread)) * (
                block // wp.block_dim())
            if wp.atomic_add(arrivals, b, 1) == expected - 1:  # the object's last block: its sums are complete
                device_fence()
                arrivals[b] = 0
                if tail == TAIL_ACCEPT or tail == TAIL_ACCEPT_SOLVE:
                    accept_object(b, current, normal_eqs, current_cost, image_cost, poses_in, candidates, damping_in,
                                  status, step_control, min_pixels, damping_factor, damping_min, damping_max,
                                  poses_out, current_out, cost_out, damping_out, accepted)
                if tail == TAIL_SOLVE or tail == TAIL_ACCEPT_SOLVE:
                    solve_object(b, solve_normal_eqs, solve_damping, min_pixels, min_rcond, max_rotation,
                                 max_translation, gain, gain_depth, gained_before, accepted_before, solve_poses,
                                 next_candidates, next_steps, next_status, next_gained)

    return reduce_and_step
