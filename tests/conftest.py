import logging
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import repose_warp as rw
from repose_warp import geometry as G

DATA = Path(os.environ.get("REPOSE_WARP_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LINEMOD = DATA / "linemod" / "models"


def linemod_path(obj_id: int) -> Path:
    path = LINEMOD / f"obj_{obj_id:06d}.ply"
    if not path.is_file():
        pytest.skip(f"real LineMOD data not found at {path} (set REPOSE_WARP_DATA to the shared data folder)")
    return path


@pytest.fixture(scope="session")
def duck():
    return rw.load_mesh(linemod_path(9), scale=0.001)


@pytest.fixture(scope="session")
def ape():
    return rw.load_mesh(linemod_path(1), scale=0.001)


def ellipsoid_mesh(radii=(0.05, 0.035, 0.025), rings=24, segments=32) -> rw.Mesh:
    """A smooth closed blob (UV sphere scaled per axis), a synthetic mesh with no data needed."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], v, [[0, 0, -1]]]) * np.asarray(radii)
    faces = []
    n = segments
    for j in range(n):
        faces.append([0, 1 + j, 1 + (j + 1) % n])
    for i in range(rings - 2):
        for j in range(n):
            a, b = 1 + i * n + j, 1 + i * n + (j + 1) % n
            faces += [[a, a + n, b], [b, a + n, b + n]]
    last = 1 + (rings - 2) * n
    for j in range(n):
        faces.append([last + j, len(v) - 1, last + (j + 1) % n])
    return rw.make_mesh(v, np.asarray(faces), name="ellipsoid")


@pytest.fixture(scope="session")
def blob():
    return ellipsoid_mesh()


def random_poses(n, generator, dist=(0.5, 1.0)):
    """(n, 4, 4) float64 look-at poses with random up vectors, ``dist`` metres away."""
    return G.sample_look_at_poses(n, generator, distance=dist, up="random", dtype=torch.float64)


@pytest.fixture(autouse=True)
def _quiet_logs(caplog):
    caplog.set_level(logging.WARNING)


# REPOSE_WARP_TEST_DEVICE=cuda runs the suite's render/refine/linearize calls on that device: tests call them
# through the ``rwd`` fixture, which moves the inputs there and brings the results back, so every assertion
# checks the kernels of the chosen device (the library itself is not patched).
TEST_DEVICE = os.environ.get("REPOSE_WARP_TEST_DEVICE", "cpu")


def _to(x, device):
    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, (list, tuple)):
        return type(x)(_to(v, device) for v in x)
    return x


class DeviceCalls:
    """``render``, ``refine`` and ``linearize`` on ``device``: tensor arguments are moved there, the result's
    tensors brought back to the CPU."""

    def __init__(self, device: str):
        self.device = torch.device(device)

    def _call(self, fn, args, kwargs):
        import dataclasses

        out = fn(*_to(args, self.device), **{k: _to(v, self.device) for k, v in kwargs.items()})
        return dataclasses.replace(out, **{f.name: _to(getattr(out, f.name), "cpu") for f in dataclasses.fields(out)})

    def render(self, *args, **kwargs):
        return self._call(rw.render, args, kwargs)

    def refine(self, *args, **kwargs):
        return self._call(rw.refine, args, kwargs)

    def linearize(self, *args, **kwargs):
        return self._call(rw.linearize, args, kwargs)


@pytest.fixture(scope="session")
def rwd():
    """The library's render/refine/linearize on the test device (REPOSE_WARP_TEST_DEVICE, default cpu)."""
    return DeviceCalls(TEST_DEVICE)


def plane_mesh(size=(0.1, 0.08), cells=(8, 6), tilt=(0.0, 0.0)) -> rw.Mesh:
    """A flat grid of triangles in the z = 0 plane of the object frame, centred at the origin.

    With a texture linear in the object coordinates, its rendered image is smooth everywhere inside the
    silhouette (no kinks across faces), which finite-difference tests of derivatives need.
    """
    xs = np.linspace(-size[0] / 2, size[0] / 2, cells[0] + 1)
    ys = np.linspace(-size[1] / 2, size[1] / 2, cells[1] + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    idx = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return rw.make_mesh(v, faces, name="plane")


def train_tiny_checkpoint(out, objects=("ape",), **changes) -> Path:
    """A 3-step training run (dense then end-to-end, width-8 U-Net, 64 px crops) for tests that need a
    checkpoint of the current format; ``changes``: other TrainConfig fields; returns ``out / "last.pt"``."""
    from repose_warp import training as T

    linemod_path(1)
    cfg = T.TrainConfig(objects=list(objects), data=str(LINEMOD), steps=3, feature_steps=2, batch_size=2, crop=64,
                        image_scale=0.5, width=8, iterations=2, eval_samples=0, device=TEST_DEVICE, out=str(out),
                        **changes)
    T.train(cfg, progress=False)
    return Path(out) / "last.pt"
