"""Metrics against brute-force numpy."""

import numpy as np
import pytest
import torch

from repose_warp import geometry as G
from repose_warp import metrics as M


def case(seed=0, B=6, N=50):
    gen = torch.Generator().manual_seed(seed)
    pts = torch.rand(N, 3, generator=gen, dtype=torch.float64) * 0.1 - 0.05
    gt = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    gt[:, :3, :3] = G.so3_exp(torch.randn(B, 3, generator=gen, dtype=torch.float64))
    gt[:, :3, 3] = torch.tensor([0.0, 0.0, 0.7]) + 0.05 * torch.randn(B, 3, generator=gen, dtype=torch.float64)
    pred = G.perturb_poses(gt, 10.0, 0.02, generator=gen)
    return pts, gt, pred


def np_transform(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def test_add_and_add_s_brute_force():
    pts, gt, pred = case()
    P, Tg, Tp = pts.numpy(), gt.numpy(), pred.numpy()
    add_ref = [np.mean([np.linalg.norm(np_transform(Tp[b], x) - np_transform(Tg[b], x)) for x in P]) for b in range(6)]
    adds_ref = []
    for b in range(6):
        a, g = np_transform(Tp[b], P), np_transform(Tg[b], P)
        adds_ref.append(np.mean([min(np.linalg.norm(ai - gj) for gj in g) for ai in a]))
    assert np.allclose(M.add(pred, gt, pts).numpy(), add_ref, rtol=1e-10)
    assert np.allclose(M.add_s(pred, gt, pts, chunk=7).numpy(), adds_ref, rtol=1e-10)
    assert (M.add_s(pred, gt, pts) <= M.add(pred, gt, pts) + 1e-12).all()
    mixed = M.add_or_add_s(pred, gt, pts, torch.tensor([True, False] * 3))
    assert np.allclose(mixed.numpy(), [adds_ref[b] if b % 2 == 0 else add_ref[b] for b in range(6)])


def test_accuracy_auc_projection_and_cm_deg():
    errors = torch.tensor([0.001, 0.004, 0.02, 0.2], dtype=torch.float64)
    assert float(M.accuracy(errors, 0.05)) == 0.5  # thresholds 5 mm: two below
    # AUC over 0-10 cm: integral of the step curve = sum of (0.1 - e) for e < 0.1, / (0.1 * count)
    ref = sum(max(0.1 - e, 0) for e in errors.tolist()) / (0.1 * 4)
    assert abs(float(M.auc(errors, 0.1, steps=100000)) - ref) < 1e-4
    pts, gt, pred = case(1)
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64)
    ref_px = []
    for b in range(6):
        def proj(T):
            x = np_transform(T, pts.numpy()) @ K.numpy().T
            return x[:, :2] / x[:, 2:]
        ref_px.append(np.linalg.norm(proj(pred[b].numpy()) - proj(gt[b].numpy()), axis=1).mean())
    assert np.allclose(M.projection_error(pred, gt, pts, K).numpy(), ref_px)
    # symmetric: nearest projected ground-truth point, brute force; never above the plain error
    ref_s = []
    for b in range(6):
        x_p = np_transform(pred[b].numpy(), pts.numpy()) @ K.numpy().T
        x_g = np_transform(gt[b].numpy(), pts.numpy()) @ K.numpy().T
        u_p, u_g = x_p[:, :2] / x_p[:, 2:], x_g[:, :2] / x_g[:, 2:]
        ref_s.append(np.linalg.norm(u_p[:, None] - u_g[None], axis=2).min(1).mean())
    sym = torch.tensor([True, False] * 3)
    got = M.projection_error(pred, gt, pts, K, symmetric=sym, chunk=5).numpy()
    assert np.allclose(got, [ref_s[b] if b % 2 == 0 else ref_px[b] for b in range(6)])
    assert (np.array(ref_s) <= np.array(ref_px) + 1e-12).all() and not np.allclose(ref_s, ref_px)
    rot = G.rotation_error_deg(pred[:, :3, :3], gt[:, :3, :3]).numpy()
    trans = np.linalg.norm(pred[:, :3, 3].numpy() - gt[:, :3, 3].numpy(), axis=1)
    assert (M.cm_deg(pred, gt).numpy() == ((trans < 0.05) & (rot < 5))).all()
    # rotation error against the angle of the relative rotation computed by hand
    Rrel = gt[0, :3, :3].numpy().T @ pred[0, :3, :3].numpy()
    assert abs(rot[0] - np.degrees(np.arccos((np.trace(Rrel) - 1) / 2))) < 1e-8


def test_nearest_points_match_brute_force():
    """The clustered search returns a nearest point of the set for queries near it and far from it, in 2D and
    3D (distances compared in float64: ties between equidistant points may pick either)."""
    gen = torch.Generator().manual_seed(3)
    for k, M_pts in ((3, 3000), (2, 1500), (3, 1)):
        pts = torch.rand(M_pts, k, generator=gen, dtype=torch.float64)
        pts[: M_pts // 2] *= 0.1  # uneven density: a dense corner and a sparse rest
        near = pts[torch.randint(M_pts, (700,), generator=gen)] + 0.01 * torch.randn(700, k, generator=gen,
                                                                                    dtype=torch.float64)
        far = 3 * torch.randn(300, k, generator=gen, dtype=torch.float64)
        queries = torch.cat([near, far])
        found = M.NearestPoints(pts).indices(queries.view(2, 500, k))
        assert found.shape == (2, 500)
        d_found = (queries - pts[found.flatten()]).norm(dim=1)
        d_brute = torch.cdist(queries, pts).amin(1)
        assert torch.allclose(d_found, d_brute, rtol=0, atol=1e-12)


def test_add_s_clustered_path_equals_brute_force_and_gradients():
    """ADD-S on a set large enough for the clustered search equals the blocked brute force, with the same
    gradients with respect to both poses."""
    gen = torch.Generator().manual_seed(4)
    pts = torch.rand(M.CLUSTERED_MIN_POINTS + 500, 3, generator=gen, dtype=torch.float64) * 0.1 - 0.05
    _, gt, pred = case(5)
    ref = M._mean_nearest(M._transform(pred, pts), M._transform(gt, pts), 2048, 1 << 25)
    assert torch.allclose(M.add_s(pred, gt, pts), ref, rtol=1e-12, atol=0)
    grads = []
    for fn in (lambda p, g: M.add_s(p, g, pts),
               lambda p, g: M._mean_nearest(M._transform(p, pts), M._transform(g, pts), 2048, 1 << 25)):
        p, g = pred.clone().requires_grad_(), gt.clone().requires_grad_()
        fn(p, g).sum().backward()
        grads.append((p.grad, g.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-12) and torch.allclose(grads[0][1], grads[1][1], atol=1e-12)
    assert grads[0][0].abs().sum() > 0
    with pytest.raises(ValueError, match="non-empty"):
        M.NearestPoints(torch.zeros(0, 3))


def test_add_s_is_exact_in_float32_far_from_the_camera():
    """ADD-S of objects 0.8 m away, millimetres off, in float32 (the blocked path, as on a GPU): within 1e-7 m of
    float64. Distances read from torch.cdist's |a|^2 + |b|^2 - 2 a.b expansion in the camera frame were 2e-6 m
    off here (1e-5 m on an H100); the nearest points are now found about the true points' centre and the
    distances taken as differences of the matched points."""
    gen = torch.Generator().manual_seed(0)
    pts = (torch.rand(800, 3, generator=gen) - 0.5) * 0.1  # below CLUSTERED_MIN_POINTS: the blocked path
    gt = torch.eye(4).repeat(4, 1, 1)
    gt[:, 2, 3] = 0.8
    gt[:, 0, 3] = torch.tensor([-0.3, 0.0, 0.2, 0.3])
    pred = gt.clone()
    pred[:, 0, 3] += torch.tensor([0.004, 0.001, 0.0005, 0.01])
    pred[1, :3, :3] = G.so3_exp(torch.tensor([0.0, 0.02, 0.0]))
    got = M.add_s(pred, gt, pts).double()
    want = M.add_s(pred.double(), gt.double(), pts.double())
    assert want.min() > 1e-4
    assert (got - want).abs().max() < 1e-7, (got, want)


@pytest.mark.parametrize("n_points", [50, M.CLUSTERED_MIN_POINTS + 300])  # the blocked and the clustered path
def test_add_s_of_query_points_against_every_point_brute_force(n_points):
    """add_s(query_points=Q) (the training loss's subset of model points): the mean over Q at the predicted pose
    of the distance to the nearest of all points at the true pose, as a numpy brute force finds it, on both search
    paths and with blocks small enough to split the work; add_or_add_s scores Q with ADD too."""
    gen = torch.Generator().manual_seed(7)
    pts = torch.rand(n_points, 3, generator=gen, dtype=torch.float64) * 0.1 - 0.05
    query = pts[::7]
    _, gt, pred = case(8)
    P, Q = pts.numpy(), query.numpy()
    ref = []
    for b in range(gt.shape[0]):
        a, g = np_transform(pred[b].numpy(), Q), np_transform(gt[b].numpy(), P)
        ref.append(np.sqrt(((a[:, None] - g[None]) ** 2).sum(-1)).min(1).mean())
    got = M.add_s(pred, gt, pts, query_points=query, max_elements=4096)
    assert np.allclose(got.numpy(), ref, rtol=1e-10)
    assert not np.allclose(M.add_s(pred, gt, query).numpy(), ref, rtol=1e-3)  # a subset on both sides differs
    mixed = M.add_or_add_s(pred, gt, pts, torch.tensor([True, False] * 3), query_points=query)
    assert np.allclose(mixed[0::2].numpy(), ref[0::2], rtol=1e-10)
    assert torch.allclose(mixed[1::2], M.add(pred[1::2], gt[1::2], query), rtol=1e-12)
