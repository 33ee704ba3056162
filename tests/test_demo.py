"""The geometric demo and the benchmark's CPU smoke run work end to end."""

import json

import numpy as np
import pytest

from conftest import TEST_DEVICE, linemod_path
from repose_warp import bench, demo


def test_demo_converges_and_writes_overlay(tmp_path):
    out = tmp_path / "overlay.png"
    assert demo.main(["--batch", "3", "--iterations", "8", "--out", str(out), "--device", TEST_DEVICE]) == 0
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG") and len(data) > 1000
    result = demo.run(batch=3, iterations=8, device=TEST_DEVICE)
    first, last = result["rows"][0], result["rows"][-1]
    assert last[1] < 0.5 * first[1] and last[3] < 0.5 * first[3]
    assert result["image"].dtype == np.uint8
    # a rerun works: the demo replaces its own output (atomically), it does not refuse
    before = out.stat().st_mtime_ns
    assert demo.main(["--batch", "2", "--iterations", "2", "--out", str(out), "--device", TEST_DEVICE]) == 0
    assert out.stat().st_mtime_ns >= before and out.read_bytes() != data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["overlay.png"]  # no temporaries left behind


def test_bench_quick_cpu(tmp_path):
    linemod_path(1)
    path = tmp_path / "b.json"
    assert bench.main(["--device", TEST_DEVICE, "--quick", "--batches", "1", "--json", str(path),
                       "--data", str(linemod_path(1).parent)]) == 0
    rows = json.loads(path.read_text())["rows"]
    assert rows[0]["render_ms"] > 0 and rows[0]["rot_err_final_deg"] < rows[0]["rot_err_init_deg"]


def test_bench_pipeline_smoke(tmp_path, monkeypatch):
    """--pipeline times the U-Net once per frame plus the objects' refinement and writes one row per
    configuration (no timing is compared: a loaded machine may reorder them); with --depth-head the pipeline is
    timed again with a depth head that really runs, on every object of each call, at the window and views asked
    for."""
    from repose_warp.models import depth_head

    seen = []
    forward = depth_head.DepthHead.forward
    monkeypatch.setattr(depth_head.DepthHead, "forward",
                        lambda self, x, views=1: seen.append((tuple(x.shape), views)) or forward(self, x, views=views))
    path = tmp_path / "p.json"
    assert bench.main(["--device", TEST_DEVICE, "--pipeline", "--batches", "3", "--sizes", "128x160", "--crop", "64",
                       "--warmup", "1", "--repeats", "2", "--depth-head", "48", "--depth-head-views", "8",
                       "--json", str(path),
                       "--data", str(linemod_path(1).parent)]) == 0
    row = json.loads(path.read_text())["rows"][0]
    assert row["objects"] == 3 and row["crop"] == 64 and row["pipeline_ms"] > 0 and row["unet_ms"] > 0
    assert row["frames_per_s"] == pytest.approx(1e3 / row["pipeline_ms"])
    assert row["depth_window"] == 48 and row["depth_views"] == 8 and row["pipeline_head_ms"] > 0
    runs = 3 if TEST_DEVICE == "cpu" else 6  # warm-up + repeats, eager (and with the U-Net graph on CUDA)
    assert seen == [((3, depth_head.input_channels(3), 48, 48), 8)] * runs


def test_bench_scaling_and_profile_smoke(tmp_path):
    """--scaling writes one row per sweep point (and the PNG), --profile the tables of one call; the sphere of the
    mesh-size sweep is a closed triangle mesh of about the asked size."""
    data = str(linemod_path(1).parent)
    path = tmp_path / "s.json"
    assert bench.main(["--device", TEST_DEVICE, "--scaling", "--quick", "--warmup", "0", "--repeats", "1",
                       "--json", str(path), "--data", data]) == 0
    rows = json.loads(path.read_text())["rows"]
    assert [(r["sweep"], r["value"]) for r in rows] == [("objects", 1), ("objects", 4), ("image", 64),
                                                        ("image", 128), ("faces", 500), ("faces", 2000)]
    assert all(r["loop_ms"] > 0 and r["call_ms"] > 0 for r in rows)
    assert (tmp_path / "s.png").stat().st_size > 1000
    sphere = bench.sphere_mesh(2000)
    assert 0.8 * 2000 < sphere.num_faces < 1.2 * 2000
    edges = np.sort(np.concatenate([sphere.faces[:, [0, 1]], sphere.faces[:, [1, 2]], sphere.faces[:, [2, 0]]]), 1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed: every edge shared by exactly two faces
    prof = tmp_path / "p.json"
    assert bench.main(["--device", TEST_DEVICE, "--profile", "--batches", "2", "--sizes", "64x64", "--json", str(prof),
                       "--data", data]) == 0
    row = json.loads(prof.read_text())["rows"][0]
    assert row["refine_call"]["torch_op_calls"] > 0 and row["refiner_novalidate"]["wall_ms"] > 0
    assert row["refiner_device_validate"]["torch_op_calls"] <= row["refine_call"]["torch_op_calls"]
