"""The kernels/ folder installs as repose_warp.kernels (non-editable install used from another folder), the
source checkout imports it as it is, and the command lines explain themselves."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import TEST_DEVICE

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(TEST_DEVICE != "cpu" or not (ROOT / "kernels").is_dir(),
                                reason="packaging checks run from a source checkout, on the CPU")


def _source_copy(dest: Path) -> Path:
    """The files a build reads, copied (links kept) so that the build's own folders never land in the checkout."""
    dest.mkdir()
    for name in ("pyproject.toml", "README.md", "kernels", "repose_warp"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, dest / name)
    return dest


def test_non_editable_install_imports_kernels_from_another_folder(tmp_path):
    target = tmp_path / "site"
    before = sorted(p.name for p in ROOT.iterdir())
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(target),
         str(_source_copy(tmp_path / "src"))], capture_output=True, text=True)
    assert sorted(p.name for p in ROOT.iterdir()) == before  # no build/ or egg-info left in the checkout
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
    assert (target / "repose_warp" / "py.typed").is_file()


def test_source_checkout_imports_kernels_from_the_root():
    code = "import repose_warp.kernels.rasterize as r; print(r.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == (ROOT / "kernels" / "rasterize.py").resolve()


def test_cli_help_explains_itself():
    for args in (["--help"], ["demo", "--help"], ["bench", "--help"], ["train", "--help"], ["refine", "--help"],
                 ["eval", "--help"]):
        out = subprocess.run([sys.executable, "-m", "repose_warp.cli", *args], cwd=ROOT, capture_output=True,
                             text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert out.returncode == 0, out.stderr
        assert "usage: repose-warp" in out.stdout
        if args != ["--help"]:
            assert "(default:" in out.stdout, args


def test_example_help_shows_defaults():
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "refine_scene.py"), "--help"], cwd=ROOT,
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    for option in ("--out OUT folder for the stages, the image and the overlay (default: out/scene)",
                   "--rotation ROTATION exact: max initial rotation error, degrees (default: 6.0)",
                   "--intrinsics FX FY CX CY", "(default: auto)", "--mode {auto,learned,exact}"):
        assert option in text, option
