"""Plots (matplotlib, off screen): training loss curves. Written as PNG atomically."""

from __future__ import annotations

import io
import os

import numpy as np

from .files import atomic_write_bytes

__all__ = ["plot_loss_curve"]


def plot_loss_curve(values, path: str | os.PathLike, title: str = "training loss", overwrite: bool = True) -> str:
    """A PNG of per-step ``values`` (log scale) and their moving average, with labelled axes."""
    from matplotlib.figure import Figure  # no pyplot: the user's backend is left alone

    v = np.asarray(values, np.float64)
    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    ax = fig.add_subplot()
    steps = np.arange(1, len(v) + 1)
    finite = np.isfinite(v) & (v > 0)
    if finite.any():
        ax.plot(steps[finite], v[finite], color="#9999dd", linewidth=0.8, label="per step")
        k = max(1, len(v) // 50)
        if finite.sum() >= k > 1:
            smooth = np.convolve(v[finite], np.ones(k) / k, mode="valid")
            ax.plot(steps[finite][k - 1:], smooth, color="#d62020", linewidth=1.6, label=f"moving average ({k})")
        ax.set_yscale("log")
        ax.legend(loc="upper right")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)
