"""Independent float64 numpy references (brute force), written without the package's kernels."""

import numpy as np


def raycast(vertices, faces, pose, K, height, width, near=0.01):
    """Per pixel ray-triangle intersection (Moller-Trumbore) through every pixel centre.

    Returns face id (-1 background), barycentrics of (v0, v1, v2) and depth (camera z), all float64.
    Triangles with a vertex at camera z < near are ignored (the renderer's rule).
    """
    R, t = pose[:3, :3].astype(np.float64), pose[:3, 3].astype(np.float64)
    vc = vertices.astype(np.float64) @ R.T + t
    keep = (vc[faces][:, :, 2] >= near).all(1)
    fidx = np.nonzero(keep)[0]
    v0, v1, v2 = (vc[faces[fidx, k]] for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    Kinv = np.linalg.inv(K.astype(np.float64))
    ys, xs = np.mgrid[0:height, 0:width]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1).astype(np.float64)
    rays = pix @ Kinv.T  # z = 1
    face_id = np.full(rays.shape[0], -1, np.int64)
    bary = np.zeros((rays.shape[0], 3))
    depth = np.zeros(rays.shape[0])
    for s in range(0, rays.shape[0], 256):
        d = rays[s : s + 256, None, :]  # (P, 1, 3)
        p = np.cross(d, e2[None])
        det = (e1[None] * p).sum(-1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = -v0[None]
        u = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        v = (d * q).sum(-1) * inv
        lam = (e2[None] * q).sum(-1) * inv  # ray parameter = camera z since d_z = 1
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (lam > 0)
        lam = np.where(hit, lam, np.inf)
        best = lam.argmin(1)
        rows = np.arange(best.size)
        has = np.isfinite(lam[rows, best])
        idx = s + np.nonzero(has)[0]
        b = best[has]
        face_id[idx] = fidx[b]
        uu, vv = u[rows[has], b], v[rows[has], b]
        bary[idx] = np.stack([1 - uu - vv, uu, vv], 1)
        depth[idx] = lam[rows[has], b]
    return face_id.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)


def robust_weight_cost(r, kind, scale):
    """(weight, cost = 2 rho) of residual norms ``r`` (float64), written from the M-estimators' textbook forms:
    rho_huber = r^2/2 | s(r - s/2); rho_cauchy = s^2/2 log(1 + (r/s)^2); rho_tukey = s^2/6 (1 - (1 - (r/s)^2)^3) | s^2/6;
    weight = rho'(r) / r."""
    r = np.asarray(r, np.float64)
    s = float(scale)
    if kind == "none":
        rho, drho = r**2 / 2, r
    elif kind == "huber":
        rho = np.where(r <= s, r**2 / 2, s * (r - s / 2))
        drho = np.where(r <= s, r, s)
    elif kind == "cauchy":
        rho = s**2 / 2 * np.log1p((r / s) ** 2)
        drho = r / (1 + (r / s) ** 2)
    elif kind == "tukey":
        inside = r < s
        rho = np.where(inside, s**2 / 6 * (1 - (1 - (r / s) ** 2) ** 3), s**2 / 6)
        drho = np.where(inside, r * (1 - (r / s) ** 2) ** 2, 0.0)
    else:
        raise ValueError(kind)
    weight = np.where(r > 0, drho / np.where(r > 0, r, 1.0), 1.0)
    return weight, 2 * rho
