"""Mesh loading and validation."""

import logging

import numpy as np
import pytest

import repose_warp as rw

from conftest import linemod_path


def test_load_linemod_ply_in_metres():
    mesh = rw.load_mesh(linemod_path(1), scale=0.001)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
    assert mesh.vertices.shape == (5841, 3) and mesh.faces.shape[1] == 3
    assert mesh.colors is not None and mesh.colors.shape == (5841, 3)
    assert 0.0 <= mesh.colors.min() and mesh.colors.max() <= 1.0 and mesh.colors.max() > 0.1
    assert abs(mesh.diameter - 0.10209865663) < 1e-3  # BOP models_info: 102.09865663 mm
    assert np.abs(mesh.vertices).max() < 0.1


def test_load_obj_triangulates_quads(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    mesh = rw.load_mesh(path, scale=0.5)
    assert mesh.faces.shape == (2, 3) and np.isclose(mesh.vertices.max(), 0.5) and mesh.colors is None


def test_load_usd_mesh_from_warp_assets():
    import warp.examples

    mesh = rw.load_usd_mesh(f"{warp.examples.get_asset_directory()}/bunny.usd", "/root/bunny")
    assert mesh.num_faces > 1000 and np.isfinite(mesh.vertices).all()


def test_usd_errors(tmp_path):
    import warp.examples

    bunny = f"{warp.examples.get_asset_directory()}/bunny.usd"
    with pytest.raises(ValueError, match="no prim at /nope"):
        rw.load_usd_mesh(bunny, "/nope")
    with pytest.raises(FileNotFoundError):
        rw.load_usd_mesh(tmp_path / "missing.usda")
    empty = tmp_path / "empty.usda"
    empty.write_text('#usda 1.0\ndef Xform "root"\n{\n}\n')
    with pytest.raises(ValueError, match="no UsdGeom.Mesh"):
        rw.load_usd_mesh(empty)
    with pytest.raises(ValueError, match="not a Mesh"):
        rw.load_usd_mesh(empty, "/root")


def test_validation_errors(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    with pytest.raises(ValueError, match="non-empty"):
        rw.make_mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="no faces"):
        rw.make_mesh(v, np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="NaN or infinite"):
        rw.make_mesh(np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="must lie in"):
        rw.make_mesh(v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="triangles"):
        rw.make_mesh(v, np.array([[0, 1, 2, 0]]))
    with pytest.raises(ValueError, match="integer"):
        rw.make_mesh(v, np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError, match="scale"):
        rw.make_mesh(v, np.array([[0, 1, 2]]), scale=0.0)
    with pytest.raises(FileNotFoundError):
        rw.load_mesh(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply file")
    with pytest.raises(ValueError):
        rw.load_mesh(bad)


def test_degenerate_faces_dropped_with_warning(caplog):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], np.float64)
    faces = np.array([[0, 1, 2], [0, 0, 1], [0, 1, 3]])  # repeated index; collinear (zero area)
    with caplog.at_level(logging.WARNING):
        mesh = rw.make_mesh(v, faces, name="degenerate")
    assert mesh.faces.tolist() == [[0, 1, 2]]
    assert "dropping 2 degenerate" in caplog.text
    with pytest.raises(ValueError, match="every face is degenerate"):
        rw.make_mesh(v, faces[1:])


def test_diameter_is_the_exact_max_pairwise_distance():
    from repose_warp.mesh import _max_pairwise_distance

    rng = np.random.default_rng(0)
    for n, shape in ((4, (1, 1, 1)), (300, (1.0, 0.3, 0.1)), (2000, (0.2, 1.0, 0.5))):
        x = rng.standard_normal((n, 3)) * shape
        ref = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1).max())
        assert abs(_max_pairwise_distance(x, chunk=97) - ref) < 1e-12
