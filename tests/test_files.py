"""Atomic outputs (repose_warp.files) and the PNG writer/reader (repose_warp.images)."""

import os

import numpy as np
import pytest

from repose_warp.files import atomic_output, atomic_write_bytes
from repose_warp.images import read_image as read_png
from repose_warp.images import write_png


def test_png_round_trip_and_plain_permissions(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    path = write_png(tmp_path / "a.png", img)
    assert np.array_equal(read_png(path), img)
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    with pytest.raises(FileExistsError):
        write_png(path, img)


def test_failed_write_leaves_nothing_behind(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half")
            raise RuntimeError("writer failed")
    assert os.listdir(tmp_path) == []
    atomic_write_bytes(target, b"old")
    atomic_write_bytes(target, b"new", overwrite=True)
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["out.bin"]


def test_image_size_reads_the_header_and_line_plots_are_pngs(tmp_path):
    from repose_warp.images import image_size
    from repose_warp.plots import plot_lines

    img = np.zeros((7, 5, 3), np.uint8)
    assert image_size(write_png(tmp_path / "a.png", img)) == (7, 5)
    (tmp_path / "b.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        image_size(tmp_path / "b.png")
    with pytest.raises(FileNotFoundError):
        image_size(tmp_path / "c.png")
    path = plot_lines({"a": ([0, 1, 2], [0.1, float("nan"), 0.3]), "b": ([0, 1], [1.0, 2.0])}, tmp_path / "p.png",
                      "frame", "error", hline=0.1, hline_label="threshold", log_y=True)
    assert read_png(path).shape[2] == 3
    with pytest.raises(FileExistsError):
        plot_lines({"a": ([0], [1.0])}, path, "x", "y")
