"""Robust per-pixel costs (M-estimators) on a pixel's residual norm ``r = |e|`` (all channels), as IRLS weights.

For a scale ``s > 0`` (feature units) and ``u = r / s``, each estimator gives the weight ``w(r)`` that multiplies
the pixel's terms in ``H`` and ``g``, and the cost ``c(r) = 2 rho(r)`` summed into the objective (scaled so that
``c(r) = r^2`` for small residuals, i.e. every estimator reduces to plain least squares as ``r / s -> 0``):

============ =================================== ===========================================
code         weight ``w``                        cost ``c = 2 rho``
============ =================================== ===========================================
ROBUST_NONE  1                                   r^2
ROBUST_HUBER 1 if r <= s, else s / r             r^2 if r <= s, else s (2 r - s)
ROBUST_CAUCHY 1 / (1 + u^2)                      s^2 log(1 + u^2)
ROBUST_TUKEY (1 - u^2)^2 if r < s, else 0        s^2 / 3 (1 - (1 - u^2)^3) if r < s, else s^2 / 3
============ =================================== ===========================================

Any other code matches no branch and gives weight 0 and cost 0, so a bad code shows up as an empty system rather
than as silently different weights.
"""

import warp as wp

ROBUST_NONE = wp.constant(0)
ROBUST_HUBER = wp.constant(1)
ROBUST_CAUCHY = wp.constant(2)
ROBUST_TUKEY = wp.constant(3)


@wp.func
def robust_weight_cost(r2: float, kind: int, scale: float):
    """``(w, c)`` for the squared residual norm ``r2`` (see the module table)."""
    w = float(0.0)
    c = float(0.0)
    s2 = scale * scale
    if kind == ROBUST_NONE:
        w = 1.0
        c = r2
    elif kind == ROBUST_HUBER:
        if r2 <= s2:
            w = 1.0
            c = r2
        else:
            r = wp.sqrt(r2)
            w = scale / r
            c = scale * (2.0 * r - scale)
    elif kind == ROBUST_CAUCHY:
        u2 = r2 / s2
        w = 1.0 / (1.0 + u2)
        if u2 < 1.0e-3:  # log(1 + x) loses x's digits in float32: its series instead
            c = r2 * (1.0 - u2 * (0.5 - u2 / 3.0))
        else:
            c = s2 * wp.log(1.0 + u2)
    elif kind == ROBUST_TUKEY:
        if r2 < s2:
            u2 = r2 / s2
            v = 1.0 - u2
            w = v * v
            c = r2 * (1.0 - u2 + u2 * u2 / 3.0)  # s^2 / 3 (1 - (1 - u^2)^3), expanded: no cancellation
        else:
            w = 0.0
            c = s2 / 3.0
    return w, c
