"""Property-based checks (hypothesis): random meshes, poses, intrinsics and batch compositions.

Bounded for CI (a few dozen examples per property, derandomized, no example database): the whole module runs
in well under a minute on 2 CPU cores.
"""

import concurrent.futures as cf

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import repose_warp as rw
from repose_warp import geometry as G

from conftest import ellipsoid_mesh, plane_mesh
from reference import raycast

PROPERTY = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
MESHES = [ellipsoid_mesh(rings=8, segments=12), plane_mesh(cells=(4, 3)),
          ellipsoid_mesh(radii=(0.03, 0.05, 0.02), rings=6, segments=10)]

coord = st.floats(-0.05, 0.05, allow_nan=False)
triangle = st.lists(st.tuples(coord, coord, coord), min_size=3, max_size=3)


@st.composite
def soups(draw):
    """1-5 random triangles of reasonable area in a 10 cm box (a random small mesh)."""
    tris = draw(st.lists(triangle, min_size=1, max_size=5))
    v = np.asarray(tris, np.float64).reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    keep = area > 2e-4  # > ~1 cm^2: slivers make the pixel-exact comparison meaningless
    if not keep.any():
        v = np.array([[-0.04, -0.03, 0.0], [0.05, -0.02, 0.01], [0.0, 0.05, -0.01]])
        keep, f = np.array([True]), np.array([[0, 1, 2]])
    return rw.make_mesh(v, f[keep], name="soup")


@st.composite
def poses(draw, distance=(0.25, 0.8)):
    w = draw(st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3))
    t = draw(st.tuples(st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(*distance)))
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = G.so3_exp(torch.tensor(w, dtype=torch.float64))
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


@st.composite
def cameras(draw):
    h, w = draw(st.integers(12, 36)), draw(st.integers(12, 36))
    f = draw(st.floats(80.0, 400.0))
    K = G.pinhole_intrinsics(h, w, f)
    K[0, 2] += draw(st.floats(-3.0, 3.0))
    K[1, 2] += draw(st.floats(-3.0, 3.0))
    return (h, w), K


@PROPERTY
@given(mesh=soups(), pose=poses(), camera=cameras())
def test_render_matches_the_float64_reference(rwd, mesh, pose, camera):
    (h, w), K = camera
    r = rwd.render(mesh, torch.ones(mesh.num_vertices, 1), pose[None].float(), K, (h, w))
    ref_face, _, ref_depth = raycast(mesh.vertices.astype(np.float64), mesh.faces, pose.numpy(), K.double().numpy(),
                                     h, w)
    ours = r.face_id[0].numpy() >= 0
    theirs = ref_face >= 0
    both = ours & theirs
    # where both see a surface, it is the nearest one (a tie between faces may go either way)
    assert np.abs(r.depth[0].numpy()[both] - ref_depth[both]).max(initial=0.0) < 1e-4
    # coverage differs only on pixel centres within float32 rounding of an edge: a few pixels at most
    assert (ours != theirs).sum() <= 2 + 0.02 * max(int(theirs.sum()), 1)


@PROPERTY
@given(picks=st.lists(st.integers(0, len(MESHES) - 1), min_size=1, max_size=4), seed=st.integers(0, 10_000))
def test_batched_equals_one_by_one(rwd, picks, seed):
    gen = torch.Generator().manual_seed(seed)
    meshes = [MESHES[k] for k in picks]
    feats = [torch.from_numpy(m.normalized_coordinates()) for m in meshes]
    gt = G.sample_look_at_poses(len(meshes), gen, distance=(0.4, 0.7), up="random")
    K = G.pinhole_intrinsics(32, 40, 250.0)
    target = rwd.render(meshes, feats, gt, K, (32, 40))
    init = G.perturb_poses(gt, 4.0, 0.005, generator=gen)
    batched = rwd.refine(target.features, meshes, feats, init, K, iterations=2, target_mask=target.mask)
    for b in range(len(meshes)):
        single_render = rwd.render(meshes[b], feats[b], gt[b : b + 1], K, (32, 40))
        assert torch.equal(single_render.features[0], target.features[b])
        assert torch.equal(single_render.face_id[0], target.face_id[b])
        single = rwd.refine(target.features[b : b + 1], meshes[b], feats[b], init[b : b + 1], K, iterations=2,
                            target_mask=target.mask[b : b + 1])
        assert torch.allclose(single.history[:, 0], batched.history[:, b], atol=1e-6)
        assert torch.equal(single.status[:, 0], batched.status[:, b])


@PROPERTY
@given(data=st.data())
def test_no_input_makes_refine_return_non_finite_poses(rwd, data):
    mesh = MESHES[data.draw(st.integers(0, len(MESHES) - 1))]
    B = data.draw(st.integers(1, 3))
    where = data.draw(st.lists(st.sampled_from(["front", "behind", "off_screen", "near_plane"]), min_size=B,
                               max_size=B))
    pose = torch.stack([data.draw(poses(distance=(0.2, 1.5))) for _ in range(B)])
    for b, w in enumerate(where):
        if w == "behind":
            pose[b, 2, 3] = -pose[b, 2, 3]
        elif w == "off_screen":
            pose[b, 0, 3] = 5.0
        elif w == "near_plane":
            pose[b, 2, 3] = 0.011
    texture = data.draw(st.sampled_from(["coordinates", "constant", "noise", "zeros"]))
    d = 3
    gen = torch.Generator().manual_seed(data.draw(st.integers(0, 1000)))
    feats = {"coordinates": torch.from_numpy(mesh.normalized_coordinates()),
             "constant": torch.full((mesh.num_vertices, d), 0.5), "zeros": torch.zeros(mesh.num_vertices, d),
             "noise": torch.rand(mesh.num_vertices, d, generator=gen)}[texture]
    fmap = torch.rand(B, 24, 28, d, generator=gen) * data.draw(st.sampled_from([0.0, 1.0, 100.0]))
    mask = torch.rand(B, 24, 28, generator=gen) > data.draw(st.sampled_from([0.0, 0.5, 1.0]))
    K = G.pinhole_intrinsics(24, 28, data.draw(st.floats(50.0, 300.0)))
    res = rwd.refine(fmap, mesh, feats, pose.float(), K, iterations=data.draw(st.integers(1, 4)),
                     damping=data.draw(st.sampled_from([0.0, 1e-3, 1.0, 1e3])), region=data.draw(
                         st.sampled_from(sorted(rw.REGIONS))),
                     target_mask=mask if data.draw(st.booleans()) else None)
    assert torch.isfinite(res.history).all()
    R = res.poses[:, :3, :3].double()
    assert (R @ R.transpose(1, 2) - torch.eye(3, dtype=torch.float64)).abs().max() < 1e-4


@settings(PROPERTY, max_examples=5)
@given(seed=st.integers(0, 10_000))
def test_a_thread_pool_gives_the_sequential_results(seed):
    gen = torch.Generator().manual_seed(seed)
    jobs = []
    for k in range(6):
        mesh = MESHES[k % len(MESHES)]
        feats = torch.from_numpy(mesh.normalized_coordinates())
        gt = G.sample_look_at_poses(2, gen, distance=(0.4, 0.7), up="random")
        K = G.pinhole_intrinsics(24 + 4 * (k % 2), 32, 200.0)  # two image sizes: two refiners per thread
        target = rw.render(mesh, feats, gt, K, (24 + 4 * (k % 2), 32))
        jobs.append((target.features, mesh, feats, G.perturb_poses(gt, 5.0, 0.01, generator=gen), K, target.mask))

    def run(job):
        fmap, mesh, feats, init, K, mask = job
        return rw.refine(fmap, mesh, feats, init, K, iterations=3, target_mask=mask).history

    sequential = [run(j) for j in jobs]
    with cf.ThreadPoolExecutor(max_workers=4) as pool:
        threaded = list(pool.map(run, jobs * 2))
    for k, h in enumerate(threaded):
        assert torch.equal(h, sequential[k % len(jobs)]), k


@settings(PROPERTY, max_examples=30)
@given(faces=st.integers(1, 40), cut=st.floats(0.0, 1.0))
def test_load_mesh_never_returns_fewer_faces_than_declared(tmp_path_factory, faces, cut):
    rng = np.random.default_rng(faces)
    v = rng.uniform(-1, 1, (faces + 2, 3))
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
             "property float z", f"element face {faces}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{c:.6f}" for c in p) for p in v]
    lines += [f"3 {k} {k + 1} {k + 2}" for k in range(faces)]
    text = "\n".join(lines) + "\n"
    path = tmp_path_factory.mktemp("ply") / "m.ply"
    path.write_text(text[: int(len(text) * cut)] if cut < 1.0 else text)
    try:
        mesh = rw.load_mesh(path)
    except ValueError:
        return  # refused clearly: fine
    assert mesh.num_faces >= faces - int((np.abs(np.cross(v[1:-1] - v[:-2], v[2:] - v[:-2])).sum(1) < 1e-9).sum())
