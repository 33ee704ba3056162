"""Value checks of a refinement's inputs on the device: per-object error flags, no host synchronisation.

:class:`~repose_warp.Refiner` with ``validate="device"`` launches these inside its loop (and its CUDA graph)
instead of bringing the inputs back to the host. Each object gets a bit mask in ``errors[b]`` (zeroed by the
caller before the checks):

* ``BAD_POSE`` (1): the initial pose has a NaN / infinite entry, or is not ``[R | t; 0 0 0 1]`` with ``R`` a
  rotation (``|R R^T - I| <= 1e-3`` entrywise, ``|det R - 1| <= 1e-3``, bottom row exact to 1e-6);
* ``BAD_INTRINSICS`` (2): ``K`` has a NaN / infinite entry, or is not ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
  with ``fx, fy > 0``;
* ``BAD_DAMPING`` (4): the Marquardt factor is NaN, infinite or negative;
* ``BAD_FEATURE_MAP`` (8): the object's feature map has a NaN / infinite value;
* ``BAD_TEXTURE`` (16): the object's vertex features have a NaN / infinite value;
* ``BAD_FRAME_INDEX`` (32, not set by a kernel): the object's frame index lies outside the frames
  (:meth:`repose_warp.models.RePOSE.refine_frames`).

The tolerances are those of the host checks (:mod:`repose_warp._checks`), so both paths accept the same inputs.
:func:`keep_initial_pose` then gives every flagged object its initial pose back.
"""

import warp as wp

BAD_POSE = wp.constant(1)
BAD_INTRINSICS = wp.constant(2)
BAD_DAMPING = wp.constant(4)
BAD_FEATURE_MAP = wp.constant(8)
BAD_TEXTURE = wp.constant(16)
BAD_FRAME_INDEX = 32  # set by RePOSE.refine_frames(validate="device") in torch: a frame index out of range

__all__ = ["BAD_POSE", "BAD_INTRINSICS", "BAD_DAMPING", "BAD_FEATURE_MAP", "BAD_TEXTURE", "BAD_FRAME_INDEX",
           "check_object_inputs",
           "check_finite_rows", "keep_initial_pose"]

RIGID_TOLERANCE = wp.constant(1.0e-3)
BOTTOM_TOLERANCE = wp.constant(1.0e-6)


@wp.func
def pose_is_rigid(T: wp.mat44):
    """``T`` is finite and ``[R | t; 0 0 0 1]`` with ``R`` a rotation (the host check's tolerances)."""
    ok = wp.isfinite(T)
    if ok:
        R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
        E = R * wp.transpose(R)
        for r in range(3):
            for c in range(3):
                expected = float(0.0)
                if r == c:
                    expected = 1.0
                if wp.abs(E[r, c] - expected) > RIGID_TOLERANCE:
                    ok = False
        if wp.abs(wp.determinant(R) - 1.0) > RIGID_TOLERANCE:
            ok = False
        if wp.abs(T[3, 0]) > BOTTOM_TOLERANCE or wp.abs(T[3, 1]) > BOTTOM_TOLERANCE:
            ok = False
        if wp.abs(T[3, 2]) > BOTTOM_TOLERANCE or wp.abs(T[3, 3] - 1.0) > BOTTOM_TOLERANCE:
            ok = False
    return ok


@wp.func
def intrinsics_are_pinhole(K: wp.mat33):
    """``K`` is finite and ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``."""
    ok = wp.isfinite(K)
    if ok:
        if not (K[0, 0] > 0.0 and K[1, 1] > 0.0):
            ok = False
        if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
            ok = False
    return ok


@wp.kernel
def check_object_inputs(
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    damping: wp.array(dtype=float),
    errors: wp.array(dtype=wp.int32),
):
    """Pose, K and damping of object ``b`` (launch dim = B); ORs its flags into ``errors[b]``."""
    b = wp.tid()
    code = int(0)
    if not pose_is_rigid(poses[b]):
        code = code | BAD_POSE
    if not intrinsics_are_pinhole(intrinsics[b]):
        code = code | BAD_INTRINSICS
    lam = damping[b]
    if not (wp.isfinite(lam) and lam >= 0.0):
        code = code | BAD_DAMPING
    if code != 0:
        wp.atomic_or(errors, b, code)


@wp.kernel
def check_finite_rows(
    values: wp.array2d(dtype=float),
    rows_per_object: int,
    row_object: wp.array(dtype=wp.int32),
    flag: int,
    errors: wp.array(dtype=wp.int32),
):
    """Row ``i`` of ``values`` (launch dim = rows) holds a NaN / infinite entry: OR ``flag`` into the errors of
    its object, ``row_object[i]`` when ``rows_per_object`` is 0 (vertex features: the batch's vertex-to-object
    map), else ``i // rows_per_object`` (a feature map's pixels)."""
    i = wp.tid()
    ok = bool(True)
    for c in range(values.shape[1]):
        if not wp.isfinite(values[i, c]):
            ok = False
    if not ok:
        b = int(0)
        if rows_per_object > 0:
            b = i // rows_per_object
        else:
            b = row_object[i]
        wp.atomic_or(errors, b, flag)


@wp.func
def keep_initial_pose(errors: wp.array(dtype=wp.int32), history: wp.array2d(dtype=wp.mat44), b: int):
    """Object ``b`` with input errors keeps its initial pose: every row of ``history`` (poses before each
    iteration, then the final one; (T + 1, B)) becomes row 0. Returns whether it had errors (then it is not
    converged)."""
    kept = errors[b] != 0
    if kept:
        for t in range(1, history.shape[0]):
            history[t, b] = history[0, b]
    return kept
