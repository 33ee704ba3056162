"""The kernels/ folder installs as repose_warp.kernels (non-editable install used from another folder)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import TEST_DEVICE

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(TEST_DEVICE != "cpu" or not (ROOT / "kernels").is_dir(),
                                reason="packaging checks run from a source checkout, on the CPU")


def test_non_editable_install_imports_kernels_from_another_folder(tmp_path):
    target = tmp_path / "site"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(target),
         str(ROOT)], capture_output=True, text=True)
    if build.returncode != 0:
        pytest.fail(f"pip install failed:\n{build.stdout}\n{build.stderr}")
    assert (target / "repose_warp" / "kernels" / "rasterize.py").is_file()
    env = dict(os.environ, PYTHONPATH=str(target))
    code = ("import repose_warp, repose_warp.kernels.solve as s, repose_warp.models as m, repose_warp.data as d; "
            "print(repose_warp.__file__); print(s.__file__); print(m.__file__); print(d.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split()
    assert all(line.startswith(str(target)) for line in lines), lines


def test_source_checkout_imports_kernels_from_the_root():
    code = "import repose_warp.kernels.rasterize as r; print(r.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == (ROOT / "kernels" / "rasterize.py").resolve()


def test_cli_help_explains_itself():
    for args in (["--help"], ["demo", "--help"], ["bench", "--help"]):
        out = subprocess.run([sys.executable, "-m", "repose_warp.cli", *args], cwd=ROOT, capture_output=True,
                             text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert out.returncode == 0, out.stderr
        assert "usage: repose-warp" in out.stdout
