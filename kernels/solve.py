"""Batched damped 6x6 solve (Jacobi-scaled Cholesky), trust region, step acceptance; one thread per object.

Per object ``b``, with ``H``, ``g`` from :mod:`.normal_eqs` and ``D = diag(H)``::

    (H + lambda_b D) xi = g          (Marquardt damping, solved as the Jacobi-scaled system
                                      (D^-1/2 H D^-1/2 + lambda_b I) D^1/2 xi = D^-1/2 g)

Trust region: if ``|omega| > max_rotation`` (radians) or ``|tau| > max_translation * t_z`` (a fraction of the
object's current depth), the whole step is scaled down uniformly to fit, so that poorly constrained directions
(depth, first of all) cannot overshoot.

Candidate (left-multiplicative): ``R <- exp([omega]_x) R``, ``t <- t + tau``, the damped step first lengthened
until the level's first rejected step (from then on the level's steps are plain): its rotation and the part of
``tau`` across the line of sight to the object by ``gain``, the part along it by ``gain_depth``
(``LMOptions.coarse_gain`` and ``coarse_gain_depth`` on the coarser pyramid levels, 1 on the finest).
:func:`solve_step` writes the candidate pose; :func:`accept_step` then compares the robust image cost at the
candidate (its reduction) with the one at the current pose (Levenberg-Marquardt step control): an accepted step
moves the pose and divides the damping by ``damping_factor``, a rejected one keeps the pose (and its normal
equations) and multiplies it.

Status codes per object (``status[b]``): ``STEP_OK`` (0) a full step; ``STEP_EMPTY`` (1) fewer than
``min_pixels`` selected pixels (object off screen, behind the camera, empty mask); ``STEP_SINGULAR`` (2) too
little information: fewer than ``min_pixels`` informative pixels (a featureless texture), a diagonal entry of
``H`` that is zero or not finite, a Jacobi-scaled ``H`` whose smallest Cholesky pivot (undamped) is below
``min_rcond``, or a non-finite solution; ``STEP_CLIPPED`` (3) a step shortened by the trust region. EMPTY and
SINGULAR leave the pose as it is.
"""

import warp as wp

from .normal_eqs import COUNT_INDEX, GRADIENT_OFFSET, INFORMATIVE_INDEX, hessian_slot, neq_vector

STEP_OK = wp.constant(0)
STEP_EMPTY = wp.constant(1)
STEP_SINGULAR = wp.constant(2)
STEP_CLIPPED = wp.constant(3)
PIVOT_MIN = wp.constant(1.0e-6)  # on the Jacobi-scaled system, whose diagonal is 1 + lambda


@wp.func
def unpack_hessian(n: neq_vector):
    H = wp.spatial_matrix()
    for r in range(6):
        for q in range(6):
            if q >= r:
                h = n[hessian_slot(r, q)]
                H[r, q] = h
                if q > r:  # write each element once: a second write would double its adjoint
                    H[q, r] = h
    return H


@wp.func
def cholesky_factor6(A: wp.spatial_matrix):
    """``(L, smallest)``: the Cholesky factor of a symmetric 6x6 ``A`` and its smallest squared pivot
    ``L[j, j]^2`` before any clamping (<= 0: not positive definite; such a pivot is replaced by 1 to go on)."""
    L = wp.spatial_matrix()
    smallest = float(1.0e30)
    for j in range(6):
        s = A[j, j]
        for k in range(6):
            if k < j:
                s -= L[j, k] * L[j, k]
        smallest = wp.min(smallest, s)
        if not (s > 0.0):
            s = 1.0
        ljj = wp.sqrt(s)
        L[j, j] = ljj
        for i in range(6):
            if i > j:
                v = A[i, j]
                for k in range(6):
                    if k < j:
                        v -= L[i, k] * L[j, k]
                L[i, j] = v / ljj
    return L, smallest


@wp.func
def cholesky_solve6(A: wp.spatial_matrix, rhs: wp.spatial_vector):
    """Solve ``A x = rhs`` for symmetric positive definite 6x6 ``A``; returns ``(x, ok)`` (ok: every pivot above
    ``PIVOT_MIN``)."""
    L, smallest = cholesky_factor6(A)
    ok = int(0)
    if smallest > PIVOT_MIN:
        ok = 1
    y = wp.spatial_vector()
    for i in range(6):
        v = rhs[i]
        for k in range(6):
            if k < i:
                v -= L[i, k] * y[k]
        y[i] = v / L[i, i]
    x = wp.spatial_vector()
    for ii in range(6):
        i = 5 - ii
        v = y[i]
        for k in range(6):
            if k > i:
                v -= L[k, i] * x[k]
        x[i] = v / L[i, i]
    return x, ok


@wp.func
def so3_exp(omega: wp.vec3):
    """Rodrigues' formula, with its series near zero."""
    theta2 = wp.dot(omega, omega)
    W = wp.skew(omega)
    a = 1.0
    c = 0.5
    if theta2 > 1.0e-8:
        theta = wp.sqrt(theta2)
        a = wp.sin(theta) / theta
        c = (1.0 - wp.cos(theta)) / theta2
    else:
        a = 1.0 - theta2 / 6.0
        c = 0.5 - theta2 / 24.0
    return wp.identity(n=3, dtype=float) + a * W + c * (W * W)


@wp.func
def apply_increment(T: wp.mat44, omega: wp.vec3, tau: wp.vec3):
    dR = so3_exp(omega)
    R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
    Rn = dR * R
    return wp.mat44(
        Rn[0, 0], Rn[0, 1], Rn[0, 2], T[0, 3] + tau[0],
        Rn[1, 0], Rn[1, 1], Rn[1, 2], T[1, 3] + tau[1],
        Rn[2, 0], Rn[2, 1], Rn[2, 2], T[2, 3] + tau[2],
        0.0, 0.0, 0.0, 1.0,
    )  # fmt: skip


@wp.func
def damped_step(n: neq_vector, lam: float, min_pixels: float, min_rcond: float):
    """``(xi, status)``: the Marquardt step of one object's normal equations (zero unless ``STEP_OK``)."""
    xi = wp.spatial_vector()
    code = STEP_OK
    if n[COUNT_INDEX] < min_pixels:
        code = STEP_EMPTY
    elif n[INFORMATIVE_INDEX] < min_pixels:
        code = STEP_SINGULAR
    else:
        H = unpack_hessian(n)
        A = wp.spatial_matrix()
        g = wp.spatial_vector()
        scale = wp.spatial_vector()
        for r in range(6):
            if H[r, r] > 0.0 and wp.isfinite(H[r, r]):
                scale[r] = 1.0 / wp.sqrt(H[r, r])
            else:
                code = STEP_SINGULAR
        if code == STEP_OK:
            for r in range(6):
                g[r] = n[GRADIENT_OFFSET + r] * scale[r]
                for q in range(6):
                    A[r, q] = H[r, q] * scale[r] * scale[q]
            L, smallest = cholesky_factor6(A)
            if not (smallest > min_rcond):
                code = STEP_SINGULAR
        if code == STEP_OK:
            for r in range(6):
                A[r, r] = 1.0 + lam
            xs, ok = cholesky_solve6(A, g)
            for r in range(6):
                xi[r] = xs[r] * scale[r]
                if not wp.isfinite(xi[r]):
                    ok = 0
            if ok == 0:
                code = STEP_SINGULAR
                xi = wp.spatial_vector()
    return xi, code


@wp.func
def lengthen_translation(tau: wp.vec3, position: wp.vec3, gain: float, gain_depth: float):
    """``tau`` with its component along the line of sight to ``position`` (the object's origin in the camera
    frame, metres) multiplied by ``gain_depth`` and the rest by ``gain``."""
    ray = position / wp.max(wp.length(position), 1.0e-12)
    along = wp.dot(tau, ray) * ray
    return along * gain_depth + (tau - along) * gain


@wp.func
def solve_object(
    b: int,
    normal_eqs: wp.array(dtype=neq_vector),
    damping: wp.array(dtype=float),
    min_pixels: float,
    min_rcond: float,
    max_rotation: float,
    max_translation: float,
    gain: float,
    gain_depth: float,
    gained_before: wp.array(dtype=wp.int32),
    accepted_before: wp.array(dtype=wp.int32),
    poses_in: wp.array(dtype=wp.mat44),
    candidates: wp.array(dtype=wp.mat44),
    steps: wp.array(dtype=wp.spatial_vector),
    status: wp.array(dtype=wp.int32),
    gained: wp.array(dtype=wp.int32),
):
    """One damped Gauss-Newton step of object ``b`` into ``candidates`` (the current pose where no step is
    taken); see the module docstring. ``gained[b]`` = the step was lengthened (``gain`` on the rotation and on the
    translation across the line of sight, ``gain_depth`` along it; not both 1): as long as every
    earlier step of the level was (``gained_before``, ones at the level's first iteration) and was accepted
    (``accepted_before``). Every output is written exactly once (Warp's adjoints of array writes need it)."""
    T = poses_in[b]
    xi, code = damped_step(normal_eqs[b], wp.max(damping[b], 0.0), min_pixels, min_rcond)
    lengthen = int(0)
    omega = wp.vec3(xi[0], xi[1], xi[2])
    tau = wp.vec3(xi[3], xi[4], xi[5])
    if (gain != 1.0 or gain_depth != 1.0) and gained_before[b] != 0 and accepted_before[b] != 0:
        lengthen = 1
        omega = omega * gain
        tau = lengthen_translation(tau, wp.vec3(T[0, 3], T[1, 3], T[2, 3]), gain, gain_depth)
    gained[b] = lengthen
    shrink = float(1.0)
    rot = wp.length(omega)
    trans = wp.length(tau)
    trans_limit = max_translation * wp.abs(T[2, 3])
    if rot > max_rotation:
        shrink = max_rotation / rot
    if trans > trans_limit:
        shrink = wp.min(shrink, trans_limit / trans)
    if shrink < 1.0 and code == STEP_OK:
        code = STEP_CLIPPED
    omega = omega * shrink
    tau = tau * shrink
    T_new = T
    if code == STEP_OK or code == STEP_CLIPPED:
        T_new = apply_increment(T, omega, tau)
    candidates[b] = T_new
    steps[b] = wp.spatial_vector(omega[0], omega[1], omega[2], tau[0], tau[1], tau[2])
    status[b] = code


@wp.kernel
def solve_step(
    normal_eqs: wp.array(dtype=neq_vector),
    damping: wp.array(dtype=float),
    min_pixels: float,
    min_rcond: float,
    max_rotation: float,
    max_translation: float,
    gain: float,
    gain_depth: float,
    gained_before: wp.array(dtype=wp.int32),
    accepted_before: wp.array(dtype=wp.int32),
    poses_in: wp.array(dtype=wp.mat44),
    candidates: wp.array(dtype=wp.mat44),
    steps: wp.array(dtype=wp.spatial_vector),
    status: wp.array(dtype=wp.int32),
    gained: wp.array(dtype=wp.int32),
):
    """:func:`solve_object` for every object (launch dim = B)."""
    solve_object(wp.tid(), normal_eqs, damping, min_pixels, min_rcond, max_rotation, max_translation, gain,
                 gain_depth, gained_before, accepted_before, poses_in, candidates, steps, status, gained)


@wp.func
def image_cost(costs: wp.array2d(dtype=wp.float64), b: int):
    """Mean robust cost over object ``b``'s whole image, float64, from its ``(sum, count)`` row (see
    :mod:`.normal_eqs`): the objective of step control."""
    return costs[b, 0] / wp.max(costs[b, 1], wp.float64(1.0))


@wp.func
def accept_object(
    b: int,
    current: wp.array(dtype=neq_vector),
    candidate: wp.array(dtype=neq_vector),
    current_cost: wp.array2d(dtype=wp.float64),
    candidate_cost: wp.array2d(dtype=wp.float64),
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
):
    """Keep or take object ``b``'s candidate, with its normal equations and image cost.

    A step that was taken (``STEP_OK`` / ``STEP_CLIPPED``) is accepted when ``step_control == 0`` (plain
    Gauss-Newton, damping unchanged), or when the candidate has at least ``min_pixels`` selected pixels and a
    lower image cost than the current pose (damping divided by ``damping_factor``); otherwise the pose and
    its normal equations are kept and the damping is multiplied by ``damping_factor`` (within
    ``[damping_min, damping_max]``). EMPTY / SINGULAR objects keep pose and damping. Gradients flow through
    the branch taken: an accepted step's candidate, or a rejected step's current pose; the damping's through its
    scaling."""
    code = status[b]
    lam = damping_in[b]
    take = int(0)
    new_lam = lam
    if code == STEP_OK or code == STEP_CLIPPED:
        if step_control == 0:
            take = 1
        else:
            cand = candidate[b]
            if cand[COUNT_INDEX] >= min_pixels and image_cost(candidate_cost, b) < image_cost(current_cost, b):
                take = 1
                new_lam = wp.max(lam / damping_factor, damping_min)
            else:
                new_lam = wp.min(wp.max(lam, damping_min) * damping_factor, damping_max)
    if take == 1:
        poses_out[b] = candidates[b]
        current_out[b] = candidate[b]
        for k in range(2):
            cost_out[b, k] = candidate_cost[b, k]
    else:
        poses_out[b] = poses_in[b]
        current_out[b] = current[b]
        for k in range(2):
            cost_out[b, k] = current_cost[b, k]
    damping_out[b] = new_lam
    accepted[b] = take


@wp.kernel
def accept_step(
    current: wp.array(dtype=neq_vector),
    candidate: wp.array(dtype=neq_vector),
    current_cost: wp.array2d(dtype=wp.float64),
    candidate_cost: wp.array2d(dtype=wp.float64),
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
):
    """:func:`accept_object` for every object (launch dim = B)."""
    accept_object(wp.tid(), current, candidate, current_cost, candidate_cost, poses_in, candidates, damping_in,
                  status, step_control, min_pixels, damping_factor, damping_min, damping_max, poses_out,
                  current_out, cost_out, damping_out, accepted)


@wp.func
def convergence_flag(
    b: int,
    steps: wp.array(dtype=wp.spatial_vector),
    status: wp.array(dtype=wp.int32),
    accepted: wp.array(dtype=wp.int32),
    accepted_before: wp.array(dtype=wp.int32),
    has_before: int,
    cost_in: wp.array2d(dtype=wp.float64),
    cost_out: wp.array2d(dtype=wp.float64),
    poses_in: wp.array(dtype=wp.mat44),
    converge_rotation: float,
    converge_translation: float,
    converge_cost: float,
):
    """Object ``b``'s convergence flag from the last iteration (its step, status and acceptance, the normal
    equations at the pose it started from and at the final pose): 1 where the step was taken (``STEP_OK`` /
    ``STEP_CLIPPED``) and either
    it was small (rotation below ``converge_rotation`` radians, translation below ``converge_translation`` times
    the depth), or it was accepted and changed the image cost by less than ``converge_cost`` (relative), or it
    and the one before it (``has_before``: the level has one) were both rejected (no nearby pose is better)."""
    code = status[b]
    step = steps[b]
    depth = wp.abs(poses_in[b][2, 3])
    small_step = (wp.length(wp.vec3(step[0], step[1], step[2])) < converge_rotation
                  and wp.length(wp.vec3(step[3], step[4], step[5])) < converge_translation * depth)
    before = image_cost(cost_in, b)
    change = float(wp.abs(before - image_cost(cost_out, b)) / wp.max(wp.abs(before), wp.float64(1.0e-30)))
    small_change = accepted[b] != 0 and change < converge_cost
    stuck = has_before != 0 and accepted[b] == 0 and accepted_before[b] == 0
    flag = int(0)
    if (code == STEP_OK or code == STEP_CLIPPED) and (small_step or small_change or stuck):
        flag = 1
    return flag
