"""Camera Jacobian, per-pixel feature Jacobians and the assembled (H, g) against float64 finite differences."""

import numpy as np
import pytest
import torch
import warp as wp

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp.kernels import normal_eqs

from conftest import TEST_DEVICE, ellipsoid_mesh, plane_mesh, random_poses
from reference import robust_weight_cost


@wp.kernel
def _projection_jacobian_kernel(points: wp.array(dtype=wp.vec3), t: wp.vec3, K: wp.mat33,
                                ju: wp.array(dtype=normal_eqs.vec6), jv: wp.array(dtype=normal_eqs.vec6)):
    i = wp.tid()
    a, b = normal_eqs.projection_pose_jacobian(points[i], t, K)
    ju[i] = a
    jv[i] = b


def perturbed(pose: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Left-multiplicative increment xi = (omega, tau), float64: R <- exp(omega) R, t <- t + tau."""
    out = pose.double().clone()
    out[:3, :3] = G.so3_exp(xi[:3].double()) @ out[:3, :3]
    out[:3, 3] += xi[3:].double()
    return out


def test_projection_jacobian_matches_finite_differences():
    gen = torch.Generator().manual_seed(0)
    pose = random_poses(1, gen)[0]
    K = torch.tensor([[572.4, 0.3, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    X = (torch.rand(64, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.1
    xc = X @ pose[:3, :3].T + pose[:3, 3]
    dev = TEST_DEVICE
    ju = wp.zeros(64, dtype=normal_eqs.vec6, device=dev)
    jv = wp.zeros(64, dtype=normal_eqs.vec6, device=dev)
    wp.launch(_projection_jacobian_kernel, dim=64, device=dev,
              inputs=[wp.array(xc.float().numpy(), dtype=wp.vec3, device=dev), wp.vec3(*pose[:3, 3].tolist()),
                      wp.mat33(*K.flatten().tolist()), ju, jv])
    analytic = np.stack([ju.numpy(), jv.numpy()], 1)  # (N, 2, 6)
    eps = 1e-6
    fd = np.zeros_like(analytic, dtype=np.float64)
    for k in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[k] = eps
        up = G.project_points(X[None], perturbed(pose, d)[None], K)[0]
        dn = G.project_points(X[None], perturbed(pose, -d)[None], K)[0]
        fd[:, :, k] = ((up - dn) / (2 * eps)).numpy()
    err = np.abs(analytic - fd).max() / np.abs(fd).max()
    assert err < 1e-5, f"projection Jacobian off by {err:.2e} (relative)"


def render_np(rwd, mesh, feats, pose, K, size):
    return rwd.render(mesh, feats, pose[None].float(), K.float(), size).features[0].double().numpy()


def make_problem(rwd, mesh, seed=5, robust="none", robust_scale=0.1):
    """Texture = normalised object coordinates; target rendered at a nearby true pose."""
    gen = torch.Generator().manual_seed(seed)
    pose_gt = random_poses(1, gen, dist=(0.55, 0.6))[0]
    pose = perturbed(pose_gt, torch.tensor([0.01, -0.02, 0.015, 0.002, -0.001, 0.003]))
    size = (72, 96)
    K = G.pinhole_intrinsics(*size, 560.0).double()
    feats = torch.from_numpy(mesh.normalized_coordinates())
    target = rwd.render(mesh, feats, pose_gt[None].float(), K.float(), size)
    lin = rwd.linearize(target.features, mesh, feats, pose[None].float(), K.float(), region="interior",
                       target_mask=target.mask, robust=robust, robust_scale=robust_scale)
    return dict(mesh=mesh, feats=feats, pose=pose, K=K, size=size, target=target, lin=lin)


@pytest.fixture(scope="module")
def smooth_problem(rwd):
    # finely tessellated smooth blob: the central-difference image gradient approximates the true derivative
    # of the rendered image (on a scanned mesh, bumpy at the sub-pixel scale, it does not, pixel by pixel)
    return make_problem(rwd, ellipsoid_mesh(rings=48, segments=64))


def finite_difference_jacobian(rwd, p, eps_rot=1e-3, eps_trans=1e-3 * 0.6):
    """(H, W, d, 6) central differences of re-rendered features w.r.t. the pose increment, float64."""
    cols = []
    for k in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        eps = eps_rot if k < 3 else eps_trans
        d[k] = eps
        up = render_np(rwd, p["mesh"], p["feats"], perturbed(p["pose"], d), p["K"], p["size"])
        dn = render_np(rwd, p["mesh"], p["feats"], perturbed(p["pose"], -d), p["K"], p["size"])
        cols.append((up - dn) / (2 * eps))
    return np.stack(cols, -1)


@pytest.mark.parametrize("robust", ["none", "huber", "cauchy", "tukey"])
def test_reduction_equals_sum_of_pixel_terms(rwd, duck, robust):
    """H = sum w J^T J, g = sum w J^T e, cost = sum 2 rho(|e|), against a numpy sum of the per-pixel twin's
    terms with weights and costs from the textbook M-estimators (scale 0.02: a share of pixels is down-weighted)."""
    p = make_problem(rwd, duck, robust=robust, robust_scale=0.02)
    lin = p["lin"]
    sel = lin.selected[0].numpy()
    J = lin.jacobian[0].double().numpy()[sel]  # (P, d, 6)
    e = lin.residual[0].double().numpy()[sel]  # (P, d)
    assert sel.sum() > 500 and int(lin.pixels[0]) == sel.sum()
    w, c = robust_weight_cost(np.linalg.norm(e, axis=1), robust, 0.02)
    assert np.allclose(lin.weight[0].numpy()[sel], w, rtol=1e-4, atol=1e-6)
    if robust != "none":
        assert (w < 0.9).mean() > 0.05, "the scale should down-weight some pixels"
    H_ref = np.einsum("p,pci,pcj->ij", w, J, J)
    g_ref = np.einsum("p,pci,pc->i", w, J, e)
    assert np.abs(lin.H[0].numpy() - H_ref).max() <= 1e-4 * np.abs(H_ref).max()
    assert np.abs(lin.g[0].numpy() - g_ref).max() <= 1e-4 * np.abs(g_ref).max()
    assert abs(float(lin.cost[0]) - c.sum()) <= 1e-4 * c.sum()
    # step control's image cost: the mean robust cost over every pixel of the target mask, rendered or not (the
    # loop sums the unrendered ones once per call and the rendered ones' change per render)
    inside = p["target"].mask[0].numpy()
    at_pose = rwd.render(duck, p["feats"], p["pose"][None].float(), p["K"].float(), p["size"])
    e_all = p["target"].features[0].double().numpy() - at_pose.features[0].double().numpy()
    _, c_all = robust_weight_cost(np.linalg.norm(e_all[inside], axis=1), robust, 0.02)
    assert (inside & ~at_pose.mask[0].numpy()).sum() > 20, "some target pixels should be outside the render"
    assert abs(float(lin.image_cost[0]) - c_all.mean()) <= 1e-5 * c_all.mean()


def test_robust_weights_reduce_to_least_squares_for_small_residuals(rwd, duck):
    """With a scale far above every residual, each M-estimator gives the plain least-squares system."""
    plain = make_problem(rwd, duck)["lin"]
    for robust in ("huber", "cauchy", "tukey"):
        lin = make_problem(rwd, duck, robust=robust, robust_scale=100.0)["lin"]
        assert (lin.H - plain.H).abs().max() <= 1e-4 * plain.H.abs().max(), robust
        assert (lin.g - plain.g).abs().max() <= 1e-4 * plain.g.abs().max(), robust
        assert torch.allclose(lin.cost, plain.cost, rtol=1e-4), robust
        assert (lin.weight[lin.selected] > 0.999).all()


def test_pixel_jacobian_and_normal_equations_match_finite_differences(rwd, smooth_problem):
    p, lin = smooth_problem, smooth_problem["lin"]
    J_fd = finite_difference_jacobian(rwd, p)
    # on the selected (interior) pixels, where the rendered image is smooth under the perturbation
    sel = lin.selected[0].numpy()
    J = lin.jacobian[0].double().numpy()
    e = lin.residual[0].double().numpy()
    Jk, Jf, ek = J[sel], J_fd[sel], e[sel]
    # Jacobi scaling makes rotation (rad) and translation (m) columns comparable
    scale = 1.0 / np.sqrt(np.einsum("pci,pci->i", Jf, Jf))
    H_k = np.einsum("pci,pcj->ij", Jk, Jk) * np.outer(scale, scale)
    H_f = np.einsum("pci,pcj->ij", Jf, Jf) * np.outer(scale, scale)
    g_k = np.einsum("pci,pc->i", Jk, ek) * scale
    g_f = np.einsum("pci,pc->i", Jf, ek) * scale
    h_err = np.linalg.norm(H_k - H_f) / np.linalg.norm(H_f)
    g_err = np.linalg.norm(g_k - g_f) / np.linalg.norm(g_f)
    j_err = np.linalg.norm((Jk - Jf) * scale) / np.linalg.norm(Jf * scale)
    cos = (Jk * Jf * scale**2).sum() / (np.linalg.norm(Jk * scale) * np.linalg.norm(Jf * scale))
    # measured on this case: J 0.05, cos 0.999, H 0.03, g 0.01 (the 1-px central difference is an
    # approximation of the true image derivative); a wrong sign gives errors near 2, a missing term near 1
    assert j_err < 0.1 and cos > 0.99, (j_err, cos)
    assert h_err < 0.06, h_err
    assert g_err < 0.05, g_err


@pytest.mark.parametrize("replicate", [1, 0])
def test_central_differences_kernel_matches_numpy(replicate):
    """The gradient images (the rule the reduction applies inside itself, gradient.image_gradient) against numpy:
    half differences of the neighbours, the border pixel repeated (replicate) or zero padding."""
    from repose_warp._warp import on_stream, warp_session, wp_view
    from repose_warp.kernels.gradient import central_differences

    B, H, W, d = 2, 7, 9, 3
    f = np.random.default_rng(replicate).random((B, H, W, d)).astype(np.float32)
    mode = "edge" if replicate else "constant"
    p = np.pad(f, ((0, 0), (1, 1), (1, 1), (0, 0)), mode=mode)
    ref_u = 0.5 * (p[:, 1:-1, 2:] - p[:, 1:-1, :-2])
    ref_v = 0.5 * (p[:, 2:, 1:-1] - p[:, :-2, 1:-1])
    feats = torch.from_numpy(f).to(TEST_DEVICE).reshape(-1, d)
    gu, gv = torch.zeros_like(feats), torch.zeros_like(feats)
    with warp_session(), on_stream(feats.device):
        wp.launch(central_differences, dim=(B * H * W, d), device=str(feats.device),
                  inputs=[wp_view(feats), H, W, replicate, wp_view(gu), wp_view(gv)])
    assert np.allclose(gu.cpu().numpy().reshape(B, H, W, d), ref_u, atol=1e-6)
    assert np.allclose(gv.cpu().numpy().reshape(B, H, W, d), ref_v, atol=1e-6)


@pytest.mark.parametrize("pixels_per_thread", [2, 3, 8])
def test_reduction_is_the_same_whatever_the_pixels_per_thread(rwd, duck, ape, pixels_per_thread):
    """Two objects of different meshes, 72x96 images (not a multiple of any block span): each thread adding several
    pixels before the block sum gives the normal equations of one pixel per thread, to float32 rounding."""
    gen = torch.Generator().manual_seed(3)
    poses_gt = random_poses(2, gen, dist=(0.55, 0.6))
    poses = torch.stack([perturbed(p, torch.tensor([0.01, -0.02, 0.015, 0.002, -0.001, 0.003])) for p in poses_gt])
    size = (72, 96)
    K = G.pinhole_intrinsics(*size, 560.0)
    meshes = [duck, ape]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    target = rwd.render(meshes, feats, poses_gt.float(), K, size)
    dev = torch.device(TEST_DEVICE)
    batch = rw.MeshBatch(meshes, dev)
    options = rw.LMOptions(iterations=1, region="interior", robust="huber", robust_scale=0.05, pyramid=(1,))
    systems = []
    for n in (1, pixels_per_thread):
        refiner = rw.Refiner(batch, size, 3, options, pixels_per_thread=n)
        systems.append(refiner.linearize(target.features.to(dev), [f.float().to(dev) for f in feats],
                                         poses.float().to(dev), K[None].expand(2, 3, 3).to(dev)))
    one, many = systems
    assert int(one.pixels.min()) > 300 and torch.equal(one.pixels, many.pixels)
    assert torch.allclose(many.H, one.H, rtol=1e-4, atol=1e-6 * float(one.H.abs().max()))
    assert torch.allclose(many.g, one.g, rtol=1e-4, atol=1e-6 * float(one.g.abs().max()))
    assert torch.allclose(many.cost, one.cost, rtol=1e-5) and torch.allclose(many.image_cost, one.image_cost, rtol=1e-5)


def test_reduction_gradients_are_the_same_whatever_the_pixels_per_thread(rwd, duck):
    """The reduction's adjoint under Warp's tape: the gradient of the refined pose w.r.t. the feature map and the
    texture with 4 pixels per thread equals the one-pixel-per-thread gradient."""
    gen = torch.Generator().manual_seed(4)
    pose_gt = random_poses(1, gen, dist=(0.55, 0.6))
    init = perturbed(pose_gt[0], torch.tensor([0.01, -0.02, 0.015, 0.002, -0.001, 0.003]))[None].float()
    size = (48, 64)
    K = G.pinhole_intrinsics(*size, 420.0)
    feats = torch.from_numpy(duck.normalized_coordinates())
    target = rwd.render(duck, feats, pose_gt.float(), K, size)
    dev = torch.device(TEST_DEVICE)
    batch = rw.MeshBatch([duck], dev)
    grads = []
    for n in (1, 4):
        refiner = rw.Refiner(batch, size, 3, rw.LMOptions(iterations=2, pyramid=(1,)), differentiable=True,
                             pixels_per_thread=n)
        fmap = target.features.to(dev).clone().requires_grad_(True)
        tex = feats.float().to(dev).clone().requires_grad_(True)
        res = refiner(fmap, tex, init.to(dev), K[None].to(dev))
        res.poses[:, :3, 3].sum().backward()
        grads.append((fmap.grad.clone(), tex.grad.clone()))
    (f1, t1), (f4, t4) = grads
    assert float(f1.abs().max()) > 0 and float(t1.abs().max()) > 0
    assert torch.allclose(f4, f1, rtol=1e-3, atol=1e-5 * float(f1.abs().max()))
    assert torch.allclose(t4, t1, rtol=1e-3, atol=1e-5 * float(t1.abs().max()))


def stacked_planes_mesh() -> rw.Mesh:
    """A 4 x 4 cm plane 4 cm in front of (towards the camera from) a 12 x 10 cm one: inside the silhouette the
    render jumps from one surface to the other along the small plane's outline (a self-occlusion edge)."""
    back, front = plane_mesh(size=(0.12, 0.10), cells=(12, 10)), plane_mesh(size=(0.04, 0.04), cells=(4, 4))
    v = np.concatenate([back.vertices, front.vertices - [0.0, 0.0, 0.04]])
    f = np.concatenate([back.faces, front.faces + len(back.vertices)])
    return rw.make_mesh(v, f, name="stacked_planes")


STACKED_SIZE = (64, 80)  # image of the stacked planes, f = 400 px


def stacked_planes_pose() -> torch.Tensor:
    """(4, 4) float64 pose of the stacked planes 0.6 m away, turned so that the front plane's outline crosses
    the back plane's surface."""
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = G.so3_exp(torch.tensor([0.25, -0.2, 0.05], dtype=torch.float64))
    pose[:3, 3] = torch.tensor([0.003, -0.002, 0.6])
    return pose


def interior_rule_numpy(render, fx: float, max_gap: float) -> np.ndarray:
    """(H, W) bool: the 5-point stencil inside the render's mask and, where ``max_gap`` is finite, each of the
    four neighbours' object-frame surface points within ``max_gap * depth / fx`` metres of the pixel's own."""
    m = render.mask[0].numpy()
    X = render.points[0].double().numpy()
    z = render.depth[0].double().numpy()
    sel = np.zeros_like(m)
    sel[1:-1, 1:-1] = m[1:-1, 1:-1] & m[2:, 1:-1] & m[:-2, 1:-1] & m[1:-1, 2:] & m[1:-1, :-2]
    if np.isfinite(max_gap):
        limit = max_gap * z[1:-1, 1:-1] / fx
        c = X[1:-1, 1:-1]
        for n in (X[2:, 1:-1], X[:-2, 1:-1], X[1:-1, 2:], X[1:-1, :-2]):
            sel[1:-1, 1:-1] &= np.linalg.norm(n - c, axis=-1) <= limit
    return sel


@pytest.mark.parametrize("max_gap", [3.0, 1.5, float("inf")])
def test_interior_rule_keeps_stencils_on_one_surface(rwd, max_gap):
    """The 'interior' rule's selection equals the numpy rule from the render's mask, depths and surface points; the
    one-surface test drops the pixels along the front plane's outline (and only the finite gaps do)."""
    mesh = stacked_planes_mesh()
    size = STACKED_SIZE
    K = G.pinhole_intrinsics(*size, 400.0).double()
    pose = stacked_planes_pose()
    feats = torch.from_numpy(mesh.normalized_coordinates())
    at_pose = rwd.render(mesh, feats, pose[None].float(), K.float(), size)
    target = rwd.render(mesh, feats, perturbed(pose, torch.tensor([0.01, 0.0, 0.0, 0.002, 0.0, 0.0]))[None].float(),
                        K.float(), size)
    lin = rwd.linearize(target.features, mesh, feats, pose[None].float(), K.float(), region="interior",
                        max_stencil_gap=max_gap)
    selected = lin.selected[0].cpu().numpy()
    expected = interior_rule_numpy(at_pose, float(K[0, 0]), max_gap)
    plain = interior_rule_numpy(at_pose, float(K[0, 0]), float("inf"))
    # float32 distances against float64 ones: a pixel may flip only where its distance is at the limit, which the
    # planes' regular grid of pixels does not reach by more than a few pixels
    assert (selected != expected).sum() <= 3, (selected != expected).sum()
    assert int(lin.pixels[0]) == selected.sum()
    dropped = plain.sum() - selected.sum()
    if np.isfinite(max_gap):
        assert dropped > 40, f"the front plane's outline should drop pixels, dropped {dropped}"
        assert selected.sum() > 0.8 * plain.sum()
    else:
        assert dropped <= 3


def test_one_surface_stencils_make_the_depth_step_full(rwd):
    """From a pure 20 mm depth error, the finest level's rule (interior, Tukey 0.3), three iterations: with the
    one-surface test the depth error falls below 1 mm; without it the stencils across the front plane's outline
    inflate H and the steps fall short (the crawl traced on LineMOD's cup)."""
    mesh = stacked_planes_mesh()
    size = STACKED_SIZE
    K = G.pinhole_intrinsics(*size, 400.0)
    gt = stacked_planes_pose().float()
    init = gt.clone()
    init[2, 3] += 0.02
    feats = torch.from_numpy(mesh.normalized_coordinates())
    target = rwd.render(mesh, feats, gt[None], K, size)
    errors = {}
    for gap in (3.0, float("inf")):
        res = rwd.refine(target.features, mesh, feats, init[None], K, iterations=3, pyramid=(1,), region="interior",
                         robust="tukey", robust_scale=0.3, max_stencil_gap=gap)
        errors[gap] = abs(float(res.poses[0, 2, 3]) - 0.6)
    assert errors[3.0] < 1e-3, errors
    assert errors[float("inf")] > 2 * errors[3.0], errors
