"""The pinhole camera and the rigid pose, in one place: object-to-camera transform, projection and its pose
Jacobian. The projection kernel (:mod:`.project`) and the normal-equation kernels (:mod:`.normal_eqs`) both call
these functions, so a new camera model is written here once.

Conventions: ``T`` is a 4x4 object-to-camera pose, ``X_c = R X_o + t`` (metres); ``K = [[fx, s, cx], [0, fy, cy],
[0, 0, 1]]`` in pixels, OpenCV axes (x right, y down, z forward), the centre of the top-left pixel at (0, 0).
The pose increment ``xi = (omega, tau)`` (radians, metres) is the left-multiplicative update
``R <- exp([omega]_x) R``, ``t <- t + tau``, for which ``dX_c/d omega = -[X_c - t]_x`` and ``dX_c/d tau = I``.
"""

import warp as wp

vec6 = wp.types.vector(length=6, dtype=wp.float32)


@wp.func
def pose_translation(T: wp.mat44):
    """The translation ``t`` of a pose (metres)."""
    return wp.vec3(T[0, 3], T[1, 3], T[2, 3])


@wp.func
def object_to_camera(T: wp.mat44, x: wp.vec3):
    """``X_c = R x + t`` for an object-frame point ``x``."""
    return wp.vec3(
        T[0, 0] * x[0] + T[0, 1] * x[1] + T[0, 2] * x[2] + T[0, 3],
        T[1, 0] * x[0] + T[1, 1] * x[1] + T[1, 2] * x[2] + T[1, 3],
        T[2, 0] * x[0] + T[2, 1] * x[1] + T[2, 2] * x[2] + T[2, 3],
    )


@wp.func
def project(K: wp.mat33, xc: wp.vec3):
    """``(u, v, z)``: pixel coordinates ``(K X_c)_{0,1} / z`` and the camera-frame depth ``z``.

    For ``z <= 0`` the pixel coordinates are 0 (meaningless); callers discard such points by their depth.
    """
    p = K * xc
    z = xc[2]
    inv_z = float(0.0)
    if z > 0.0:
        inv_z = 1.0 / z
    return wp.vec3(p[0] * inv_z, p[1] * inv_z, z)


@wp.func
def projection_pose_jacobian(xc: wp.vec3, t: wp.vec3, K: wp.mat33):
    """Rows ``du/dxi`` and ``dv/dxi`` (6-vectors, rotation first) at the camera-frame point ``xc`` of an object
    whose pose has translation ``t``::

        du/dX_c = [fx/z, s/z, -(fx x + s y)/z^2],   dv/dX_c = [0, fy/z, -fy y/z^2]
        du/dxi = (( X_c - t) x du/dX_c, du/dX_c)     (from dX_c/d omega = -[X_c - t]_x)
    """
    inv_z = 1.0 / xc[2]
    a_u = wp.vec3(K[0, 0] * inv_z, K[0, 1] * inv_z, -(K[0, 0] * xc[0] + K[0, 1] * xc[1]) * inv_z * inv_z)
    a_v = wp.vec3(0.0, K[1, 1] * inv_z, -K[1, 1] * xc[1] * inv_z * inv_z)
    q = xc - t
    r_u = wp.cross(q, a_u)
    r_v = wp.cross(q, a_v)
    ju = vec6(r_u[0], r_u[1], r_u[2], a_u[0], a_u[1], a_u[2])
    jv = vec6(r_v[0], r_v[1], r_v[2], a_v[0], a_v[1], a_v[2])
    return ju, jv
