"""Gradients of the refined pose through the unrolled LM iterations, against finite differences.

With the default region rule the refined pose is a smooth function of the inputs plus small jumps: the
pixel selection follows the rendered silhouette, so a pixel entering or leaving it steps the result (seen
here: local slopes between -0.01 and -0.22 around a true -0.05). These tests therefore fix the selection:
region ``"mask"`` intersected with a target mask eroded by 5 pixels, which stays inside the rendered
silhouette at every pose the refinement visits, so every pixel term is a smooth function of the inputs
(face ids still change inside the object; the interpolated features are continuous across faces, but on
a curved mesh their slope kinks there, which costs finite differences on the blob about 1%; on the plane,
whose linear texture renders to a smooth image, agreement is 1e-5 to 1e-3). The finite-difference
derivative is the slope of a quadratic least-squares fit over 11 points in [-h, h] (float64 arithmetic on
the float32 results). A wrong sign gives a relative error near 2 and a dropped term (the texture's effect on
the image gradient, the dependence of later iterations on earlier poses) errors of tens of percent; the
tolerance, 2e-2, separates the two.
"""

import numpy as np

import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import ellipsoid_mesh, plane_mesh

SIZE = (56, 64)
K = G.pinhole_intrinsics(*SIZE, 250.0)


@pytest.fixture(scope="module", params=[("plane", 0), ("plane", 1), ("blob", 2)], ids=lambda p: f"{p[0]}-{p[1]}")
def problem(rwd, request):
    name, seed = request.param
    mesh = plane_mesh() if name == "plane" else ellipsoid_mesh(rings=12, segments=16)
    gen = torch.Generator().manual_seed(seed)
    # viewed from within about 35 degrees of the object's +z axis, so that the plane faces the camera
    eyes = torch.nn.functional.normalize(torch.cat([(torch.rand(2, 2, generator=gen) - 0.5) * 1.4,
                                                    torch.ones(2, 1)], 1), dim=1) * 0.5
    gt = torch.stack([G.look_at_pose(e.tolist(), up=(0.0, 1.0, 0.0)) for e in eyes])
    feats = torch.from_numpy(mesh.normalized_coordinates())
    target = rwd.render(mesh, feats, gt, K, SIZE)
    init = G.perturb_poses(gt, 2.0, 0.003, generator=gen)
    weights = torch.randn(2, 4, 4, generator=gen)
    outside = (~target.mask).float()[:, None]
    eroded = torch.nn.functional.max_pool2d(outside, 11, stride=1, padding=5)[:, 0] == 0  # 5-px erosion
    assert (eroded.sum((1, 2)) > 100).all()
    return dict(mesh=mesh, feats=feats, target=target, init=init, weights=weights, gen=gen, selection=eroded)


# the unrolled damped Gauss-Newton loop (every step taken, plain least squares): its derivatives are smooth
PLAIN = dict(robust="none", step_control=False, pyramid=(1,))


def loss(rwd, p, fmap, feats, iterations, damping=1e-3, options=PLAIN, accepted=None):
    r = rwd.refine(fmap, p["mesh"], feats, p["init"], K, iterations=iterations, damping=damping, region="mask",
                  target_mask=p["selection"], **options)
    assert (r.pixels == p["selection"].sum((1, 2))).all(), "the selection must stay fixed for a smooth loss"
    if accepted is not None:  # step control: the finite differences must see the same accept/reject pattern
        assert torch.equal(r.accepted, accepted), "the accept/reject pattern changed within the difference"
    return (r.poses * p["weights"]).sum(), r


def directional_check(rwd, p, which, iterations, eps, options=PLAIN):
    fmap = p["target"].features.clone().requires_grad_(True)
    feats = p["feats"].clone().requires_grad_(True)
    value, r = loss(rwd, p, fmap, feats, iterations, options=options)
    value.backward()
    x, grad = (fmap, fmap.grad) if which == "feature_map" else (feats, feats.grad)
    direction = torch.randn(x.shape, generator=p["gen"])
    if which == "feature_map":
        direction = direction * p["target"].mask[..., None]
    analytic = float((grad * direction).sum())
    with torch.no_grad():
        def at(s):
            args = (fmap + s * direction, feats) if which == "feature_map" else (fmap, feats + s * direction)
            return float(loss(rwd, p, *args, iterations, options=options, accepted=r.accepted)[0])

        steps = np.linspace(-eps, eps, 11)
        fd = np.polyfit(steps, [at(float(s)) for s in steps], 2)[1]
    return analytic, fd, r


@pytest.mark.parametrize("which", ["feature_map", "vertex_features"])
@pytest.mark.parametrize("iterations, eps, tol", [(1, 3e-3, 2e-2), (3, 3e-3, 2e-2)])
def test_refined_pose_gradient_matches_finite_differences(rwd, problem, which, iterations, eps, tol):
    analytic, fd, _ = directional_check(rwd, problem, which, iterations, eps)
    assert abs(fd) > 1e-3, "the direction should change the refined pose"
    assert abs(analytic - fd) <= tol * abs(fd), f"{which}: analytic {analytic:.6f} vs finite differences {fd:.6f}"


@pytest.mark.parametrize("robust", ["huber", "cauchy", "tukey"])
def test_gradient_through_robust_weights_and_step_control(rwd, problem, robust):
    """Robust IRLS weights (their derivative included) and LM step acceptance: the analytic gradient matches
    finite differences over perturbations that keep the accept/reject pattern (checked at every evaluation).
    One iteration, whose step lowers the cost clearly; what a rejected step passes on is tested on the
    acceptance kernel itself (tests/test_step_control.py)."""
    options = dict(robust=robust, robust_scale=0.2, step_control=True, pyramid=(1,))  # residuals 0.02-0.1: weights 0.8-1
    analytic, fd, r = directional_check(rwd, problem, "feature_map", 1, 1e-3, options)
    assert abs(fd) > 1e-3
    assert abs(analytic - fd) <= 2e-2 * abs(fd) + 2e-3, f"{robust}: analytic {analytic:.6f} vs finite differences {fd:.6f}"


def test_damping_gradient_matches_finite_differences(rwd, problem):
    damping = torch.tensor([0.3, 0.1], requires_grad=True)
    fmap = problem["target"].features
    loss(rwd, problem, fmap, problem["feats"], 2, damping)[0].backward()
    with torch.no_grad():
        steps = np.linspace(-0.05, 0.05, 11)
        values = [float(loss(rwd, problem, fmap, problem["feats"], 2, damping + torch.tensor([float(s), 0.0]))[0])
                  for s in steps]
        fd = np.polyfit(steps, values, 2)[1]
    assert abs(fd) > 1e-4
    assert abs(float(damping.grad[0]) - fd) <= 2e-2 * abs(fd), (float(damping.grad[0]), fd)


def test_two_refinements_in_one_graph_and_a_second_backward(rwd, problem):
    fmap = problem["target"].features.clone().requires_grad_(True)
    feats = torch.nn.Parameter(problem["feats"].clone())
    opt = torch.optim.SGD([feats], lr=1e-3)
    # reference gradients of each refinement on its own
    g_single = []
    for it in (1, 2):
        f = feats.detach().clone().requires_grad_(True)
        loss(rwd, problem, fmap.detach(), f, it)[0].backward()
        g_single.append(f.grad.clone())
    total = loss(rwd, problem, fmap, feats, 1)[0] + loss(rwd, problem, fmap, feats, 2)[0]
    total.backward()
    # CUDA atomics sum in any order: float32 rounding differs between runs
    assert torch.allclose(feats.grad, g_single[0] + g_single[1], rtol=1e-3, atol=1e-4)
    # optimiser step, then a fresh forward/backward sees the new values
    opt.step()
    opt.zero_grad()
    loss(rwd, problem, fmap, feats, 2)[0].backward()
    f = feats.detach().clone().requires_grad_(True)
    loss(rwd, problem, fmap.detach(), f, 2)[0].backward()
    assert torch.allclose(feats.grad, f.grad, rtol=1e-3, atol=1e-4)
    assert not torch.allclose(f.grad, g_single[1])


def test_no_tape_without_grad(rwd, problem):
    fmap = problem["target"].features.clone().requires_grad_(True)
    with torch.no_grad():
        r = rwd.refine(fmap, problem["mesh"], problem["feats"], problem["init"], K, iterations=2)
    assert not r.poses.requires_grad
    r = rwd.refine(fmap, problem["mesh"], problem["feats"], problem["init"], K, iterations=2)
    assert r.poses.requires_grad and r.history.requires_grad


def test_initial_pose_gradient_matches_finite_differences(rwd, problem):
    """Exercises the pose -> render -> normal equations path of every iteration (the plane has no kinks)."""
    p = problem
    if p["mesh"].name != "plane":
        pytest.skip("kinks of the curved mesh's interpolated texture blur this finite difference")

    def pose_loss(xi):
        init = p["init"].double()
        R0 = G.so3_exp(xi[:3]) @ init[0, :3, :3]
        T0 = torch.cat([torch.cat([R0, (init[0, :3, 3] + xi[3:])[:, None]], 1), init[0, 3:]], 0)
        poses = torch.cat([T0[None], init[1:]]).float()
        r = rwd.refine(p["target"].features, p["mesh"], p["feats"], poses, K, iterations=2, damping=2.0, region="mask",
                      target_mask=p["selection"], **PLAIN)
        return (r.poses * p["weights"]).sum()

    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    pose_loss(xi).backward()
    steps = np.linspace(-1e-3, 1e-3, 11)
    fd = np.zeros(6)
    for k in range(6):
        with torch.no_grad():
            values = [float(pose_loss(torch.eye(6, dtype=torch.float64)[k] * s)) for s in steps]
        fd[k] = np.polyfit(steps, values, 2)[1]
    analytic = xi.grad.numpy()
    assert np.abs(fd).max() > 1e-2, "with heavy damping the initial pose still matters after two iterations"
    assert np.abs(analytic - fd).max() <= 2e-2 * np.abs(fd).max(), (analytic, fd)


def test_a_reused_refiner_gives_the_same_gradients_every_call(problem):
    """A differentiable Refiner kept across training steps (as RePOSE keeps them): each backward starts from zeroed
    gradient buffers on every pyramid level, so call after call gives the gradients of a fresh refiner (a buffer
    left unzeroed would add the previous call's adjoints)."""
    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    p = problem
    # every step taken (no step control), so that gradients flow through the coarse level too
    options = rw.LMOptions(iterations=3, pyramid=(2, 1), pyramid_split="even", step_control=False)

    def gradients(refiner):
        fmap, feats, poses = (t.detach().to(dev).clone().requires_grad_(True)
                              for t in (p["target"].features, p["feats"], p["init"]))
        r = refiner(fmap, feats, poses, K.to(dev))
        (r.poses * p["weights"].to(dev)).sum().backward()
        assert not refiner.busy
        return [t.grad.detach().clone() for t in (fmap, feats, poses)]

    def fresh():
        return rw.Refiner([p["mesh"]] * 2, SIZE, 3, options, device=dev, differentiable=True)

    reference = gradients(fresh())
    assert all(float(g.abs().max()) > 0 for g in reference)
    # on CUDA the adjoints' atomic sums come in a varying order: float32 rounding, amplified through three
    # iterations, moves a gradient by up to ~2e-5 of its largest entry (an H100, 2026-12-21); a buffer left
    # unzeroed would add a whole previous gradient
    scale = 1e-7 if dev.type == "cpu" else 1e-4
    kept = fresh()
    for _ in range(3):
        for got, want in zip(gradients(kept), reference):
            assert torch.allclose(got, want, rtol=1e-4, atol=scale * float(want.abs().max()))


def test_renders_in_passes_give_the_same_gradients(problem, monkeypatch):
    """The taped loop's renders go over rectangles larger than ``rasterize.PASS_PIXELS`` in passes (a dynamic loop
    in the resolve pass, replayed by its adjoint): with a pass of 64 pixels, so that each object's rectangle takes
    several, the gradients equal those of one pass."""
    from repose_warp.kernels import rasterize

    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    p = problem
    options = rw.LMOptions(iterations=2, pyramid=(2, 1), pyramid_split="even", step_control=False)

    def gradients():
        refiner = rw.Refiner([p["mesh"]] * 2, SIZE, 3, options, device=dev, differentiable=True)
        fmap, feats, poses = (t.detach().to(dev).clone().requires_grad_(True)
                              for t in (p["target"].features, p["feats"], p["init"]))
        r = refiner(fmap, feats, poses, K.to(dev))
        (r.poses * p["weights"].to(dev)).sum().backward()
        return refiner, [t.grad.detach().clone() for t in (fmap, feats, poses)]

    _, one_pass = gradients()
    monkeypatch.setattr(rasterize, "PASS_PIXELS", 64)
    refiner, passes = gradients()
    finest = refiner.levels[-1].initial_work
    rects = finest.rects.t.cpu()
    areas = (rects[:, 2] - rects[:, 0] + 1) * (rects[:, 3] - rects[:, 1] + 1)
    assert finest.threads_per_object == 16 and (areas > 2 * 64).all(), areas
    assert all(float(g.abs().max()) > 0 for g in one_pass)
    scale = 1e-7 if dev.type == "cpu" else 1e-4
    for got, want in zip(passes, one_pass):
        assert torch.allclose(got, want, rtol=1e-4, atol=scale * float(want.abs().max()))


def _tile_reads_in_branches(source: str) -> list[str]:
    """``kernel:line`` of each element read of a tile (a name bound to a ``wp.tile*`` call, or such a call
    itself) under an ``if`` or ``while`` in the Warp kernels of ``source``."""
    import ast

    found = []

    def tile_call(node):
        return isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr.startswith("tile")

    def visit(node, tiles, in_branch, kernel):
        if isinstance(node, ast.FunctionDef):
            kernel, tiles = node.name, set()
        if isinstance(node, ast.Assign) and tile_call(node.value):
            tiles |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        if in_branch and isinstance(node, ast.Subscript) and (
                tile_call(node.value) or (isinstance(node.value, ast.Name) and node.value.id in tiles)):
            found.append(f"{kernel}:{node.lineno}")
        branch = isinstance(node, (ast.If, ast.While))
        for child in ast.iter_child_nodes(node):
            under = in_branch or (branch and child is not getattr(node, "test", None))
            visit(child, tiles, under, kernel)

    visit(ast.parse(source), set(), False, "")
    return found


def test_tile_elements_are_read_by_every_thread_of_a_block():
    """On CUDA the adjoint of reading one element of a shared tile (``total[0]``) synchronises the block
    (``__syncthreads``), so such a read inside a branch that only some threads take never returns in the
    backward pass (measured on an H200, 2026-12-21: the taped refiner's backward hung in the normal-equation
    reduction until it was stopped). The CPU, where a block is one thread, cannot show it, so the kernels'
    sources are checked: every tile element is read outside ``if``/``while`` bodies. The checker itself is
    checked on a kernel that breaks the rule."""
    import pathlib

    import repose_warp.kernels as kernels

    broken = ("def k():\n    s = wp.tile_sum(wp.tile(x))\n    v = s[0] + wp.tile_max(wp.tile(x))[0]\n"
              "    if lane == 0:\n        wp.atomic_add(out, 0, s[0])\n    while v > 0:\n"
              "        v -= wp.tile_min(wp.tile(x))[0]\n")
    assert _tile_reads_in_branches(broken) == ["k:5", "k:7"]
    folder = pathlib.Path(kernels.__file__).parent
    offenders = {f.name: _tile_reads_in_branches(f.read_text()) for f in sorted(folder.glob("*.py"))}
    assert not {name: lines for name, lines in offenders.items() if lines}


def test_pose_adjoint_of_the_vertex_projection_matches_torch_autograd():
    """kernels.project.transform_and_project_adjoint (the block-reduced pose adjoint the taped render uses)
    against torch autograd of the same transform and projection in float64: three objects of different vertex
    counts (one with vertices behind the camera, whose pixel coordinates are constant), random adjoints."""
    import warp as wp
    from conftest import TEST_DEVICE
    from repose_warp._warp import warp_session, wp_device, wp_view
    from repose_warp.kernels import project

    gen = torch.Generator().manual_seed(5)
    counts = [7, 300, 41]
    offsets = torch.tensor(np.concatenate([[0], np.cumsum(counts)]), dtype=torch.int32)
    x = (torch.rand(sum(counts), 3, generator=gen, dtype=torch.float64) - 0.5) * 0.2
    poses = torch.stack([G.look_at_pose([0.1 * k, -0.05, 0.5], up=(0.0, 1.0, 0.0)) for k in range(3)]).double()
    poses[2, 2, 3] = 0.02  # the third object straddles the camera plane: some z <= 0
    Ks = torch.stack([K, K * 1.1, K]).double()
    Ks[:, 2, 2] = 1.0
    Ks[1, 0, 1] = 3.0  # a skew term
    adj_cam = torch.randn(x.shape, generator=gen, dtype=torch.float64)
    adj_px = torch.randn(x.shape, generator=gen, dtype=torch.float64)

    obj = torch.repeat_interleave(torch.arange(3), torch.tensor(counts))
    T = poses.clone().requires_grad_(True)
    xc = torch.einsum("nij,nj->ni", T[obj, :3, :3], x) + T[obj, :3, 3]
    p = torch.einsum("nij,nj->ni", Ks[obj], xc)
    z = xc[:, 2]
    front = z > 0
    assert front.any() and (~front).any()
    inv_z = torch.where(front, 1.0 / torch.where(front, z, torch.ones_like(z)), torch.zeros_like(z))
    px = torch.stack([p[:, 0] * inv_z, p[:, 1] * inv_z, z], 1)
    ((adj_cam * xc).sum() + (adj_px * px).sum()).backward()
    want = T.grad

    dev = torch.device(TEST_DEVICE)
    f32 = lambda t: t.to(dev, torch.float32).contiguous()  # noqa: E731
    got = torch.zeros(3, 4, 4, device=dev)
    with warp_session():
        wp.launch_tiled(project.transform_and_project_adjoint, dim=[3], block_dim=project.ADJOINT_BLOCK,
                        device=wp_device(dev),
                        inputs=[wp_view(f32(x), wp.vec3), wp_view(offsets.to(dev)), wp_view(f32(poses), wp.mat44),
                                wp_view(f32(Ks), wp.mat33), wp_view(f32(adj_cam), wp.vec3), wp_view(f32(adj_px), wp.vec3),
                                wp_view(got, wp.mat44)])
    got = got.cpu().double()
    assert want[:, :3].abs().max() > 1.0
    assert torch.allclose(got[:, 3], torch.zeros(3, 4, dtype=torch.float64))
    assert torch.allclose(got[:, :3], want[:, :3], rtol=1e-4, atol=1e-4 * float(want.abs().max())), (got, want)
