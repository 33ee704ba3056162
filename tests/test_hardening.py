"""Bad input gets a clear error naming the argument (or a correct result), never a crash or silent garbage."""

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G
from repose_warp import usd
from repose_warp.files import atomic_output, remove_stale_temporaries
from repose_warp.training import TrainConfig, load_checkpoint

from conftest import LINEMOD, TEST_DEVICE, ellipsoid_mesh, linemod_path
from reference import raycast

from test_inputs import K, SIZE, case  # noqa: F401  (the small refinement case, a fixture)

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- options
@pytest.mark.parametrize("over, error, match", [
    (dict(iterations=True), TypeError, "iterations"),
    (dict(iterations=2.0), TypeError, "iterations"),
    (dict(damping=None), TypeError, "damping"),
    (dict(damping=float("inf")), ValueError, "damping"),
    (dict(region=["interior"]), ValueError, "region"),
    (dict(min_pixels=float("nan")), ValueError, "min_pixels"),
    (dict(min_pixels=-1), ValueError, "min_pixels"),
    (dict(near=float("inf")), ValueError, "near"),
    (dict(max_translation="0.1"), TypeError, "max_translation"),
])
def test_refine_options_name_the_argument(case, over, error, match):
    mesh, feats, pose, fmap = case
    with pytest.raises(error, match=match):
        rw.refine(fmap, mesh, feats, pose, K, **over)


def test_lm_options_are_frozen_and_checked():
    opt = rw.LMOptions()
    with pytest.raises(Exception):
        opt.iterations = 3
    assert opt.replace(iterations=3).iterations == 3 and opt.iterations == 5
    with pytest.raises(ValueError, match="region"):
        rw.LMOptions(region="everything")
    assert set(rw.REGIONS) == {"auto", "interior", "mask", "mask_ring"}
    assert opt.resolved_region(True) == "interior" and opt.resolved_region(False) == "mask_ring"
    # the captured loop's key: every field but the damping, the same after a copy, kept off equality and pickles
    import pickle

    key = opt.graph_key()
    assert key is opt.graph_key() and opt.replace(damping=0.5).graph_key() == key
    assert opt.replace(iterations=3).graph_key() != key and opt.replace(robust="huber").graph_key() != key
    again = pickle.loads(pickle.dumps(opt))
    assert again == opt and hash(again) == hash(rw.LMOptions()) and again.graph_key() == key


def test_render_rejects_non_finite_background_and_near(case):
    mesh, feats, pose, _ = case
    with pytest.raises(ValueError, match="background"):
        rw.render(mesh, feats, pose, K, SIZE, background=float("nan"))
    with pytest.raises(ValueError, match="near"):
        rw.render(mesh, feats, pose, K, SIZE, near=float("inf"))
    with pytest.raises(TypeError, match="near"):
        rw.render(mesh, feats, pose, K, SIZE, near="0.1")


def test_meta_tensors_are_refused_by_name(case):
    mesh, feats, pose, fmap = case
    with pytest.raises(ValueError, match="poses: is a meta tensor"):
        rw.render(mesh, feats, pose.to("meta"), K, SIZE)
    with pytest.raises(ValueError, match="feature_map: is a meta tensor"):
        rw.refine(fmap.to("meta"), mesh, feats, pose, K)


def test_refiner_rejects_a_call_of_another_shape(case):
    mesh, feats, pose, fmap = case
    refiner = rw.Refiner(mesh, SIZE, 3, rw.LMOptions(iterations=2))
    assert torch.isfinite(refiner(fmap, feats, pose, K).poses).all()
    with pytest.raises(ValueError, match="feature_map: expected shape"):
        refiner(fmap[:, :20], feats, pose, K)


def test_validate_false_skips_only_the_value_checks(case):
    """validate=False (no host synchronisation) gives the validated call's result on valid inputs, still
    refuses a wrong shape, and lets a NaN pose through (which validate=True refuses)."""
    mesh, feats, pose, fmap = case
    refiner = rw.Refiner(mesh, SIZE, 3, rw.LMOptions(iterations=2))
    checked = refiner(fmap, feats, pose, K).poses.clone()
    assert torch.equal(refiner(fmap, feats, pose, K, validate=False).poses, checked)
    with pytest.raises(ValueError, match="feature_map: expected shape"):
        refiner(fmap[:, :20], feats, pose, K, validate=False)
    bad = pose.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        refiner(fmap, feats, bad, K)
    refiner(fmap, feats, bad, K, validate=False)  # not checked: the caller vouches for the inputs


def _device_check_case(case, batch=4):
    """B copies of the small case on the test device, the ellipsoid moved a little in each."""
    mesh, feats, pose, fmap = case
    dev = torch.device(TEST_DEVICE)
    poses = pose.expand(batch, 4, 4).clone()
    poses[:, 0, 3] += torch.linspace(-0.004, 0.004, batch)
    refiner = rw.Refiner(mesh if batch == 1 else [mesh] * batch, SIZE, 3, rw.LMOptions(iterations=2), device=dev)
    return refiner, [feats.to(dev)] * batch, poses.to(dev), fmap.expand(batch, -1, -1, -1).clone().to(dev), \
        K.expand(batch, 3, 3).clone().to(dev)


def test_device_validation_flags_the_bad_object_and_refines_the_others(case):
    """validate="device" (no host synchronisation): on valid inputs, the result of the host-checked call and no
    error flags; each kind of bad value flags its own bit on its own object only, which keeps its initial pose,
    while the other objects' poses are those of the valid call; check_inputs() raises naming the argument."""
    from repose_warp.kernels import validate as V

    refiner, feats, poses, fmap, Ks = _device_check_case(case)
    checked = refiner(fmap, feats, poses, Ks)
    fine = refiner(fmap, feats, poses, Ks, validate="device")
    assert torch.equal(fine.poses, checked.poses) and torch.equal(fine.history, checked.history)
    assert fine.input_errors.tolist() == [0, 0, 0, 0] and fine.check_inputs() is fine
    assert checked.input_errors is None and checked.check_inputs() is checked
    nan = float("nan")
    texture = feats[0].clone()
    texture[7, 1] = float("inf")
    bad_cases = [  # (what, object, bit, message)
        ("pose", 1, int(V.BAD_POSE), "poses_init\\[1\\]"),
        ("pose_nan", 2, int(V.BAD_POSE), "poses_init\\[2\\]"),
        ("K", 3, int(V.BAD_INTRINSICS), "K\\[3\\]"),
        ("damping", 0, int(V.BAD_DAMPING), "damping\\[0\\]"),
        ("feature_map", 2, int(V.BAD_FEATURE_MAP), "feature_map\\[2\\]"),
        ("texture", 1, int(V.BAD_TEXTURE), "vertex_features of object 1"),
    ]
    for what, b, bit, message in bad_cases:
        p, f, fm, k = poses.clone(), list(feats), fmap.clone(), Ks.clone()
        damping = torch.full((4,), rw.LMOptions().damping, device=poses.device)
        if what == "pose":
            p[b, 0, 0] *= 1.01  # no longer a rotation
        elif what == "pose_nan":
            p[b, 1, 3] = nan
        elif what == "K":
            k[b, 2, 0] = 0.5
        elif what == "damping":
            damping[b] = -1.0
        elif what == "feature_map":
            fm[b, 3, 4, 0] = nan
        else:
            f[b] = texture.to(poses.device)
        with pytest.raises(ValueError):  # the host checks refuse the same input
            refiner.check_inputs(fm, f, p, k, damping)
        out = refiner(fm, f, p, k, damping=damping, validate="device")
        expected = [0, 0, 0, 0]
        expected[b] = bit
        assert out.input_errors.tolist() == expected, what
        others = [j for j in range(4) if j != b]
        assert torch.equal(out.poses[others], checked.poses[others]), what
        assert torch.equal(out.history[:, b].nan_to_num(), p[b].expand_as(out.history[:, b]).nan_to_num()), what
        assert not bool(out.converged[b]), what
        with pytest.raises(ValueError, match=message):
            out.check_inputs()
    with pytest.raises(ValueError, match="validate"):
        refiner(fmap, feats, poses, Ks, validate="later")
    mesh, _, _, _ = case
    through_refine = rw.refine(fmap, [mesh] * 4, feats, poses, Ks, iterations=2, validate="device")
    assert torch.equal(through_refine.poses, checked.poses) and through_refine.input_errors.tolist() == [0] * 4


def test_caller_flags_keep_their_objects_initial_poses(case):
    """input_flags (validate="device"): a caller's nonzero flag is ORed into input_errors and keeps its object at
    its initial pose while the others refine as without it; with a device check's own flag on the same object
    both bits show; the next call without flags has none (the buffer is cleared); wrong flags are refused."""
    from repose_warp.kernels import validate as V

    refiner, feats, poses, fmap, Ks = _device_check_case(case)
    plain = refiner(fmap, feats, poses, Ks, validate="device")
    flags = torch.tensor([0, 64, 0, V.BAD_FRAME_INDEX], dtype=torch.int32, device=poses.device)
    flagged = refiner(fmap, feats, poses, Ks, validate="device", input_flags=flags)
    assert flagged.input_errors.tolist() == [0, 64, 0, V.BAD_FRAME_INDEX]
    assert torch.equal(flagged.poses[[0, 2]], plain.poses[[0, 2]])
    assert torch.equal(flagged.history[:, 1], poses[1].expand_as(flagged.history[:, 1]))
    assert torch.equal(flagged.poses[3], poses[3]) and not flagged.converged[[1, 3]].any()
    assert not torch.equal(plain.poses[1], poses[1]), "the unflagged call should move object 1"
    bad = poses.clone()
    bad[1, 1, 3] = float("nan")
    both = refiner(fmap, feats, bad, Ks, validate="device", input_flags=flags)
    assert both.input_errors.tolist() == [0, 64 | int(V.BAD_POSE), 0, V.BAD_FRAME_INDEX]
    again = refiner(fmap, feats, poses, Ks, validate="device")
    assert again.input_errors.tolist() == [0, 0, 0, 0] and torch.equal(again.poses, plain.poses)
    for wrong in (flags.long(), flags[:3], flags.tolist()):
        with pytest.raises(ValueError, match="input_flags"):
            refiner(fmap, feats, poses, Ks, validate="device", input_flags=wrong)
    with pytest.raises(ValueError, match="input_flags"):
        refiner(fmap, feats, poses, Ks, validate=True, input_flags=flags)


def test_device_validation_accepts_what_the_host_checks_accept(case):
    """Either side of the tolerances (a rotation scaled by 1 + 2e-4 or 1 + 5e-3, a bottom row off by 1e-7 or
    1e-5), the device checks decide as the host checks do."""
    refiner, feats, poses, fmap, Ks = _device_check_case(case, batch=1)
    decisions = []
    for scale, bottom in ((1 + 2e-4, 0.0), (1 + 5e-3, 0.0), (1.0, 1e-7), (1.0, 1e-5)):
        p = poses.clone()
        p[0, :3, :3] = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(1)))[0].to(
            p.device) * scale
        if torch.det(p[0, :3, :3]) < 0:
            p[0, :3, 0] *= -1
        p[0, 3, 0] = bottom
        try:
            refiner.check_inputs(fmap, feats, p, Ks)  # the host checks alone
            host_ok = True
        except ValueError:
            host_ok = False
        device_ok = refiner(fmap, feats, p, Ks, validate="device").input_errors.tolist() == [0]
        assert host_ok == device_ok, (scale, bottom, host_ok, device_ok)
        decisions.append(host_ok)
    assert decisions == [True, False, True, False]


def test_checked_call_reads_the_device_flags_after_the_loop_and_raises_the_host_message(case, monkeypatch):
    """validate=True without autograd: no host-side value check on valid inputs (the loop's device checks, read
    once after it), the poses of an unchecked call; a bad value raises the host checks' own message, which only
    they word so ("not a rigid transform" without "NaN"). Under autograd the host checks run before the loop."""
    refiner, feats, poses, fmap, Ks = _device_check_case(case)
    host_checks = []
    checked_inputs = refiner._checked_inputs  # what a call and check_inputs() both check through

    def counting(*args, validate=True, **kw):
        host_checks.append(validate)
        return checked_inputs(*args, validate=validate, **kw)

    monkeypatch.setattr(refiner, "_checked_inputs", counting)
    unchecked = refiner(fmap, feats, poses, Ks, validate=False)
    checked = refiner(fmap, feats, poses, Ks)
    assert host_checks == [False, False]  # shapes, dtypes and devices only, in both calls
    assert torch.equal(checked.poses, unchecked.poses) and checked.input_errors is None
    bad = poses.clone()
    bad[1, 0, 0] *= 1.01  # no longer a rotation
    host_checks.clear()
    with pytest.raises(ValueError, match=r"^poses_init\[1\]: not a rigid transform"):
        refiner(fmap, feats, bad, Ks)
    assert host_checks == [False, True]  # the host checks ran for the message, after the device flagged it
    mesh = case[0]
    grad_refiner = rw.Refiner([mesh] * 4, SIZE, 3, rw.LMOptions(iterations=2), device=poses.device,
                              differentiable=True)
    grad_checks = []
    grad_check_inputs = grad_refiner._checked_inputs
    monkeypatch.setattr(grad_refiner, "_checked_inputs", lambda *a, validate=True, **kw: (
        grad_checks.append(validate), grad_check_inputs(*a, validate=validate, **kw))[1])
    textures = [f.clone().requires_grad_(True) for f in feats]
    grad_refiner(fmap, textures, poses, Ks).poses.sum().backward()
    assert grad_checks == [False, True] and textures[0].grad is not None
    with pytest.raises(ValueError, match=r"^poses_init\[1\]: not a rigid transform"):
        grad_refiner(fmap, textures, bad, Ks)


# ------------------------------------------------------------------------------------------------ meshes
def test_mesh_is_immutable_and_a_batch_is_a_snapshot(case):
    mesh = case[0]
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0  # read-only arrays
    with pytest.raises(Exception):
        mesh.vertices = mesh.vertices * 2  # frozen dataclass
    batch = rw.MeshBatch([mesh, mesh])
    assert batch.batch == 2 and batch.num_vertices == 2 * mesh.num_vertices
    assert torch.equal(batch.vertices[: mesh.num_vertices], torch.tensor(mesh.vertices))
    assert torch.equal(batch.faces[mesh.num_faces:], torch.tensor(mesh.faces) + mesh.num_vertices)
    assert batch.vertex_object.tolist() == [0] * mesh.num_vertices + [1] * mesh.num_vertices
    assert batch.face_offsets.tolist() == [0, mesh.num_faces]
    # the batch is packed from per-mesh device copies, but owns its tensors: writing into one batch changes
    # neither the mesh's copies nor the next batch
    batch.vertices.add_(1.0)
    batch.faces.zero_()
    again = rw.MeshBatch([mesh])
    assert torch.equal(again.vertices, torch.tensor(mesh.vertices))
    assert torch.equal(again.faces, torch.tensor(mesh.faces))


def test_string_scale_and_float32_overflow_are_refused():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    with pytest.raises(TypeError, match="scale"):
        rw.make_mesh(v, np.array([[0, 1, 2]]), scale="0.001")
    with pytest.raises(ValueError, match="float32"):
        rw.make_mesh(v * 1e39, np.array([[0, 1, 2]]))  # finite in float64, infinite in float32


def test_truncated_ascii_ply_is_refused(tmp_path):
    src = linemod_path(1).read_text().splitlines()
    header_end = src.index("end_header")
    vertices = int(next(l for l in src if l.startswith("element vertex")).split()[-1])
    cut = tmp_path / "cut.ply"
    cut.write_text("\n".join(src[: header_end + 1 + vertices + 100]) + "\n")  # 100 of the 11678 faces
    with pytest.raises(ValueError, match="declares 11678 face"):
        rw.load_mesh(cut, scale=0.001)


def test_huge_triangles_clamp_their_bounding_box():
    """A triangle whose projection spans far beyond 2^31 pixels still covers exactly the pixels it should."""
    s = 1e8
    mesh = rw.make_mesh(np.array([[-s, -s, 0.0], [s, -s, 0.0], [0.0, s, 0.0]]), np.array([[0, 1, 2]]))
    pose = torch.eye(4)[None].clone()
    pose[0, 2, 3] = 0.5
    r = rw.render(mesh, torch.ones(3, 1), pose, K, SIZE)
    face, _, _ = raycast(mesh.vertices.astype(np.float64), mesh.faces, pose[0].numpy(), K.numpy(), *SIZE)
    assert (face >= 0).all()
    assert r.mask.all(), f"{int((~r.mask).sum())} pixels of {r.mask.numel()} not covered"


# --------------------------------------------------------------------------------------------------- USD
def test_bad_usd_files_give_value_errors_naming_the_file(tmp_path):
    cases = {"syntax.usda": '#usda 1.0\ndef Xform "root" {\n  not usd at all\n', "empty.usda": "",
             "text.txt": "hello", "fake.usdc": "hello world"}
    for name, text in cases.items():
        path = tmp_path / name
        path.write_text(text)
        for call in (lambda: usd.load_scene(path), lambda: rw.load_usd_mesh(path)):
            with pytest.raises(ValueError, match=name.replace(".", r"\.")):
                call()


def test_load_scene_checks_sizes_and_a_stage_without_camera_takes_K(tmp_path):
    import warp.examples

    bunny = os.path.join(warp.examples.get_asset_directory(), "bunny.usd")  # meshes, no camera
    for width in (0, -5, 1.5):
        with pytest.raises(ValueError, match="width"):
            usd.load_scene(bunny, width=width)
    with pytest.raises(ValueError, match="no Camera prim.*pass K"):
        usd.load_scene(bunny)
    Kn = [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]
    with pytest.raises(ValueError, match="height"):
        usd.load_scene(bunny, K=Kn)
    scene = usd.load_scene(bunny, K=Kn, width=640, height=480)
    assert scene.image_size == (480, 640) and torch.allclose(scene.K, torch.tensor(Kn, dtype=torch.float64))
    assert len(scene.objects) >= 1 and scene.camera == ""


def test_write_refined_poses_refuses_a_non_rigid_pose(tmp_path):
    from test_usd import make_stage

    scene = usd.load_scene(make_stage(tmp_path / "scene.usda"))
    poses = scene.poses.clone()
    poses[0, :3, :3] *= 1.5  # scaled
    with pytest.raises(ValueError, match=r"poses\[0\]: not a rigid"):
        usd.write_refined_poses(scene, poses, tmp_path / "out.usda")
    assert not (tmp_path / "out.usda").exists()


# ------------------------------------------------------------------------------------------------- files
def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".tmp-{pid}-abcd-out.png"
    stale.write_bytes(b"half")
    mine = tmp_path / f".tmp-{os.getpid()}-efgh-other.png"  # a live writer's temporary stays
    mine.write_bytes(b"in progress")
    with atomic_output(tmp_path / "new.bin") as tmp:
        Path(tmp).write_bytes(b"data")
    assert not stale.exists() and mine.exists() and (tmp_path / "new.bin").read_bytes() == b"data"
    assert remove_stale_temporaries(tmp_path) == []


def test_atomic_output_syncs_before_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))[1])
    from repose_warp.training import save_checkpoint

    save_checkpoint({"model": {"w": torch.ones(2)}}, tmp_path / "last.pt")
    assert events[:2] == ["fsync", "replace"] and "fsync" in events[2:]  # file, then the folder entry


# ------------------------------------------------------------------------------------------- checkpoints
class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned > " + str(Path(os.environ.get("EXPLOIT_MARK", "/tmp/rw-exploit"))),))


def test_crafted_pickle_checkpoint_is_refused_without_running(tmp_path, monkeypatch):
    mark = tmp_path / "pwned"
    monkeypatch.setenv("EXPLOIT_MARK", str(mark))
    bad = tmp_path / "last.pt"
    with open(bad, "wb") as f:
        pickle.dump({"model": _Exploit()}, f, protocol=2)
    with pytest.raises(ValueError, match="refused without running it"):
        load_checkpoint(bad)
    assert not mark.exists()
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("over, match", [
    (dict(lr=float("inf")), "lr"), (dict(lr=0.0), "lr"), (dict(crop=8), "crop"), (dict(crop=100), "crop"),
    (dict(alpha=float("nan")), "alpha"), (dict(device="tpu"), "device"),
])
def test_train_config_rejects(over, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**over).validate()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a CPU-only torch")
def test_train_config_rejects_cuda_without_cuda():
    with pytest.raises(ValueError, match="no CUDA"):
        TrainConfig(device="cuda").validate()


def test_resume_refuses_other_options_and_honours_the_schedule(tmp_path):
    from repose_warp.training import train

    linemod_path(1)
    cfg = dict(objects=["ape"], data=str(LINEMOD), steps=2, batch_size=1, crop=64, image_scale=0.5, width=8,
               iterations=1, eval_samples=0, checkpoint_every=1, device="cpu", out=str(tmp_path / "run"),
               stage="refine")  # an end-to-end checkpoint: its loss options are fixed (a dense one's are not)
    train(TrainConfig(**cfg), progress=False)
    last = str(tmp_path / "run" / "last.pt")
    with pytest.raises(ValueError, match="--alpha"):
        train(TrainConfig(**dict(cfg, alpha=0.5, steps=3)), resume=last, progress=False)
    with pytest.raises(ValueError, match="width"):
        train(TrainConfig(**dict(cfg, width=16, steps=3)), resume=last, progress=False)
    out = train(TrainConfig(**dict(cfg, lr=5e-4, lr_halve_every=1, steps=3)), resume=last, progress=False)
    opt_lr = load_checkpoint(tmp_path / "run" / "last.pt")["optimizer"]["param_groups"][0]["lr"]
    assert out["steps"] == 3 and opt_lr == pytest.approx(5e-4 * 0.5 ** 3)


# ---------------------------------------------------------------------------------------- command line
def _cli(*args, cwd=ROOT, env=None):
    return subprocess.run([sys.executable, "-m", "repose_warp.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})))


def test_cli_errors_are_one_line_and_version_works(tmp_path):
    out = _cli("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"repose-warp {rw.__version__}"
    bad = _cli("train", "--data", str(tmp_path / "nowhere"), "--steps", "1", "--device", "cpu",
               "--out", str(tmp_path / "run"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "LineMOD models folder not found" in bad.stderr
    if not torch.cuda.is_available():
        nocuda = _cli("demo", "--device", "cuda", "--out", str(tmp_path / "x.png"))
        assert nocuda.returncode == 2 and "no CUDA device" in nocuda.stderr and "Traceback" not in nocuda.stderr


def test_library_calls_print_nothing_and_keep_warps_settings(tmp_path):
    code = ("import torch, warp as wp, repose_warp as rw; from repose_warp import geometry as G; "
            "level = wp.config.log_level; m = rw.make_mesh([[0,0,0],[0.1,0,0],[0,0.1,0]], [[0,1,2]]); "
            "p = torch.eye(4)[None].clone(); p[0,2,3] = 0.5; "
            "r = rw.render(m, torch.ones(3,1), p, G.pinhole_intrinsics(16,16,100.0), (16,16)); "
            "assert wp.config.log_level == level, (wp.config.log_level, level); print('done', int(r.mask.sum()))")
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stdout.startswith("done") and len(quiet.stdout.strip().splitlines()) == 1, quiet.stdout
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env=dict(os.environ, PYTHONPATH=str(ROOT), REPOSE_WARP_VERBOSE="1"))
    assert loud.returncode == 0 and "Warp" in loud.stdout  # Warp's initialisation line, on request


def test_train_reads_a_standard_bop_models_folder(tmp_path):
    """A BOP models/ folder (PLYs and models_info.yml, no project objects.json) names LineMOD objects itself."""
    from repose_warp.data.linemod import linemod_meshes

    src = linemod_path(10)  # eggbox: ADD-S by the LineMOD protocol
    models = tmp_path / "models"
    models.mkdir()
    (models / src.name).symlink_to(src)
    (models / "models_info.yml").write_text("10: {diameter: 142.58, min_x: -75.0}\n")
    meshes, symmetric = linemod_meshes(models)
    assert list(meshes) == ["eggbox"] and symmetric == {"eggbox"}
    with pytest.raises(ValueError, match="unknown LineMOD object"):
        linemod_meshes(models, ["ape"])
