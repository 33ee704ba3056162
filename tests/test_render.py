"""The rasteriser against a brute-force float64 ray-triangle reference."""

import numpy as np
import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

from conftest import ellipsoid_mesh, random_poses
from reference import raycast


def compare_with_reference(rwd, mesh, pose, K, height, width):
    noc = torch.from_numpy(mesh.normalized_coordinates())
    r = rwd.render(mesh, noc, pose[None].float(), K.float(), (height, width))
    ref_face, ref_bary, ref_depth = raycast(mesh.vertices, mesh.faces, pose.double().numpy(), K.double().numpy(),
                                            height, width)
    face = r.face_id[0].numpy()
    covered = (face >= 0) | (ref_face >= 0)
    assert covered.sum() > 200, "test pose renders too few pixels to be meaningful"
    agree = (face == ref_face)[covered].mean()
    same = (face == ref_face) & (face >= 0)
    bary_err = np.abs(r.bary[0].numpy()[same] - ref_bary[same]).max(1)
    depth_err = np.abs(r.depth[0].numpy()[same] - ref_depth[same]).max()
    return r, agree, bary_err, depth_err, ref_face


@pytest.mark.parametrize("seed", [0, 1])
def test_rasterizer_matches_raycast_on_linemod(rwd, ape, seed):
    gen = torch.Generator().manual_seed(seed)
    pose = random_poses(1, gen, dist=(0.45, 0.6))[0]
    K = G.pinhole_intrinsics(72, 88, 500.0)
    r, agree, bary_err, depth_err, _ = compare_with_reference(rwd, ape, pose, K, 72, 88)
    assert agree >= 0.995, f"face ids agree on only {agree:.4f} of covered pixels"
    # float32 rounding of the projected vertices (~4e-6 px at these coordinates) is amplified by the
    # sub-pixel height of a few sliver faces of the scanned mesh: one pixel in a few thousand exceeds 1e-4
    assert np.quantile(bary_err, 0.999) < 1e-4
    assert bary_err.max() < 1e-3
    assert depth_err < 1e-5  # metres


def test_rasterizer_matches_raycast_on_tiny_cases(rwd):
    # a single triangle, a quad of two triangles and two overlapping triangles at different depths
    tri = rw.make_mesh(np.array([[-0.05, -0.04, 0.0], [0.06, -0.03, 0.01], [0.0, 0.05, -0.01]]), np.array([[0, 1, 2]]))
    quad = rw.make_mesh(np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]]),
                        np.array([[0, 1, 2], [0, 2, 3]]))
    layered = rw.make_mesh(
        np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.05, 0.0],
                  [-0.04, -0.06, -0.02], [0.06, 0.0, -0.02], [-0.04, 0.06, 0.02]]),
        np.array([[0, 1, 2], [3, 4, 5]]))
    K = G.pinhole_intrinsics(40, 48, 300.0)
    for mesh in (tri, quad, layered, ellipsoid_mesh()):
        pose = torch.eye(4, dtype=torch.float64)
        pose[:3, :3] = G.so3_exp(torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64))
        pose[:3, 3] = torch.tensor([0.003, -0.002, 0.4])
        _, agree, bary_err, depth_err, _ = compare_with_reference(rwd, mesh, pose, K, 40, 48)
        assert agree >= 0.995, mesh.name
        assert bary_err.max() < 1e-4 and depth_err < 1e-5


def test_points_reproject_to_pixel_centres(rwd, duck):
    gen = torch.Generator().manual_seed(3)
    poses = random_poses(3, gen)
    K = G.pinhole_intrinsics(64, 80, 560.0).double()
    noc = torch.from_numpy(duck.normalized_coordinates())
    r = rwd.render(duck, noc, poses.float(), K.float(), (64, 80))
    for b in range(3):
        ys, xs = torch.nonzero(r.mask[b], as_tuple=True)
        assert ys.numel() > 100
        uv = G.project_points(r.points[b][ys, xs].double()[None], poses[b : b + 1], K.double())[0]
        err = (uv - torch.stack([xs, ys], 1).double()).abs().max()
        assert err < 2e-3, f"surface points reproject {err:.2e} px off their pixel centres"
        # depth is the camera z of the surface point, features interpolate the vertex features
        xc = r.points[b][ys, xs].double() @ poses[b, :3, :3].T + poses[b, :3, 3]
        assert (xc[:, 2] - r.depth[b][ys, xs].double()).abs().max() < 1e-5
        assert not r.mask[b].all()
        assert (r.features[b][~r.mask[b]] == 0).all() and (r.face_id[b][~r.mask[b]] == -1).all()


def test_batched_render_equals_single_renders(rwd, duck, ape):
    gen = torch.Generator().manual_seed(4)
    poses = random_poses(3, gen).float()
    K = torch.stack([G.pinhole_intrinsics(48, 64, 400.0 + 50 * k) for k in range(3)])
    meshes = [duck, ape, duck]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    batched = rwd.render(meshes, feats, poses, K, (48, 64))
    for b in range(3):
        single = rwd.render(meshes[b], feats[b], poses[b : b + 1], K[b], (48, 64))
        assert torch.equal(single.face_id[0], batched.face_id[b])
        assert torch.allclose(single.features[0], batched.features[b])


def test_behind_camera_and_near_plane(rwd):
    mesh = ellipsoid_mesh()
    K = G.pinhole_intrinsics(32, 32, 200.0)
    noc = torch.from_numpy(mesh.normalized_coordinates())
    behind = torch.eye(4)
    behind[2, 3] = -0.5
    crossing = torch.eye(4)
    crossing[2, 3] = 0.02  # the blob spans z in [-0.005, 0.045]: triangles cross the near plane (0.01)
    off_screen = torch.eye(4)
    off_screen[:3, 3] = torch.tensor([5.0, 0.0, 0.5])
    r = rwd.render(mesh, noc, torch.stack([behind, crossing, off_screen]), K, (32, 32))
    assert not r.mask[0].any() and not r.mask[2].any()
    assert torch.isfinite(r.features).all() and torch.isfinite(r.depth).all()
    assert (r.depth[1][r.mask[1]] >= 0.01).all()  # nothing nearer than the near plane survives


def test_interpolate_features_values_and_gradient_match_numpy(rwd, duck, ape):
    """The torch re-interpolation equals the kernel's features, and its gradient to the vertex features is
    the brute-force accumulation sum over pixels of bary_k * upstream onto the face's k-th vertex."""
    gen = torch.Generator().manual_seed(7)
    poses = random_poses(2, gen).float()
    K = G.pinhole_intrinsics(40, 56, 300.0)
    meshes = [duck, ape]
    feats = [torch.rand(m.num_vertices, 4, generator=gen, requires_grad=True) for m in meshes]
    r = rwd.render(meshes, [f.detach() for f in feats], poses, K, (40, 56))
    out = rw.interpolate_features(r, meshes, feats)
    assert out.shape == (2, 40, 56, 4)
    assert torch.allclose(out, r.features, atol=1e-5)
    upstream = torch.randn(out.shape, generator=gen)
    (out * upstream).sum().backward()
    for b, m in enumerate(meshes):
        face, bary, up = r.face_id[b].numpy(), r.bary[b].numpy().astype(np.float64), upstream[b].numpy()
        expected = np.zeros((m.num_vertices, 4))
        for y, x in zip(*np.nonzero(face >= 0)):
            for k in range(3):
                expected[m.faces[face[y, x], k]] += bary[y, x, k] * up[y, x]
        assert (face >= 0).sum() > 100
        np.testing.assert_allclose(feats[b].grad.numpy(), expected, atol=1e-5)


def test_render_without_value_checks(rwd, duck):
    """``validate=False`` renders valid inputs exactly as the checked call does and skips only the value checks
    (non-finite or non-rigid poses are the caller's business); shapes are still refused."""
    gen = torch.Generator().manual_seed(3)
    poses = random_poses(2, gen).float()
    K = G.pinhole_intrinsics(40, 56, 300.0)
    noc = torch.from_numpy(duck.normalized_coordinates())
    checked = rwd.render(duck, noc, poses, K, (40, 56))
    unchecked = rwd.render(duck, noc, poses, K, (40, 56), validate=False)
    assert checked.mask.sum() > 100
    assert torch.equal(checked.face_id, unchecked.face_id) and torch.equal(checked.features, unchecked.features)
    bad = poses.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        rwd.render(duck, noc, bad, K, (40, 56))
    rwd.render(duck, noc, bad, K, (40, 56), validate=False)  # no value check, no error
    with pytest.raises(ValueError, match="shape"):
        rwd.render(duck, noc, poses[:, :3], K, (40, 56), validate=False)


@pytest.mark.parametrize("differentiable,pass_pixels", [(False, None), (True, None), (False, 64), (True, 64)])
def test_bounded_renders_equal_full_renders_over_a_sequence(duck, ape, differentiable, pass_pixels, monkeypatch):
    """The loop's bounded buffers (each render resolves only its objects' rectangles and the previous render's)
    give every output of a full render, pixel for pixel, over a sequence of poses that moves the objects, takes
    one off screen and one behind the camera, and brings them back; the rectangles hold every covered pixel and
    are empty when nothing is drawn. With ``differentiable`` the bounded buffers project the vertices in their own
    launch (the tape's path) and the full render in the rasteriser's passes, so the two paths must agree too.
    With ``pass_pixels`` 64 (``rasterize.PASS_PIXELS``) the bounded buffers' threads go over every rectangle
    in several passes (and clear the z-buffer so under the tape), the full render's over the image in one."""
    from types import SimpleNamespace

    import warp as wp

    from repose_warp._warp import on_stream, warp_session, wp_view
    from repose_warp.kernels import rasterize
    from repose_warp.render import RenderBuffers

    from conftest import TEST_DEVICE

    dev = torch.device(TEST_DEVICE)
    size = (60, 80)
    K = G.pinhole_intrinsics(*size, 300.0)
    meshes = [duck, ape]
    batch = rw.MeshBatch(meshes, dev)
    feats = [torch.from_numpy(m.normalized_coordinates()).float() for m in meshes]
    vf = torch.cat(feats).to(dev).contiguous()
    if pass_pixels is not None:
        monkeypatch.setattr(rasterize, "PASS_PIXELS", pass_pixels)
    buffers = RenderBuffers(batch, *size, 3, differentiable=differentiable, bounded=True)
    monkeypatch.undo()
    assert pass_pixels is None or buffers.threads_per_object == pass_pixels // rasterize.RESOLVE_PIXELS_PER_THREAD
    base = random_poses(2, torch.Generator().manual_seed(8), dist=(0.5, 0.6)).float()

    def moved(dx, dy, dz):
        p = base.clone()
        p[:, 0, 3] += torch.tensor(dx)
        p[:, 1, 3] += torch.tensor(dy)
        p[:, 2, 3] += torch.tensor(dz)
        return p

    sequence = [moved([0, 0], [0, 0], [0, 0]),
                moved([0.03, -0.02], [0.01, 0.02], [-0.2, 0.0]),  # duck nearer (larger), ape shifted
                moved([0.08, 0], [0, 0], [0, 0]),  # duck partly off the right edge
                moved([1.0, 0], [0, 0], [0, -1.2]),  # duck off screen, ape behind the camera
                moved([0, 0.01], [0, 0], [0, 0]),  # both back
                moved([0, 0], [0, 0], [0, 0])]
    for k, poses in enumerate(sequence):
        poses_d = poses.to(dev).contiguous()
        K_d = K.expand(2, 3, 3).to(dev).contiguous()
        with warp_session(), on_stream(dev):
            buffers.launch(wp_view(poses_d, wp.mat44), wp_view(K_d, wp.mat33), wp_view(vf), 0.01, 0.0)
        got = buffers.result()
        # the full render on the test device too (a GPU machine's Warp may have no CPU compiler), read back
        full = rw.render(meshes, [f.to(dev) for f in feats], poses_d, K.to(dev), size)
        want = SimpleNamespace(**{name: getattr(full, name).cpu()
                                  for name in ("face_id", "mask", "features", "depth", "bary", "points")})
        for name in ("face_id", "mask", "features", "depth", "bary", "points"):
            assert torch.equal(getattr(got, name).cpu(), getattr(want, name)), (k, name)
        rects = buffers.rects.t.cpu()
        for b in range(2):
            ys, xs = torch.nonzero(want.mask[b], as_tuple=True)
            x0, y0, x1, y1 = rects[b].tolist()
            if len(xs) == 0:
                assert x0 > x1 or y0 > y1, (k, b, rects[b])
            else:
                assert x0 <= int(xs.min()) and x1 >= int(xs.max()) and y0 <= int(ys.min()) and y1 >= int(ys.max())
        if k == 3:  # nothing drawn: the duck is off screen, the ape behind the camera
            assert not want.mask.any() and ((rects[:, 0] > rects[:, 2]) | (rects[:, 1] > rects[:, 3])).all()
