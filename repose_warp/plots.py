"""Plots (matplotlib, off screen): training loss curves and labelled line series. Written as PNG atomically."""

from __future__ import annotations

import io
import os

import numpy as np

from .files import atomic_write_bytes

__all__ = ["plot_loss_curve", "plot_lines"]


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


def plot_lines(series: dict, path: str | os.PathLike, xlabel: str, ylabel: str, title: str = "",
               hline: float | None = None, hline_label: str = "", log_y: bool = False, overwrite: bool = False) -> str:
    """A PNG of ``{label: (x values, y values)}`` as labelled lines (non-finite points left out; with ``log_y``
    also non-positive ones, on a logarithmic y axis), with an optional horizontal reference line (e.g. a success
    threshold)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    ax = fig.add_subplot()
    for label, (x, y) in series.items():
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        keep = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        ax.plot(x[keep], y[keep], linewidth=1.4, label=label)
    if hline is not None:
        ax.axhline(hline, color="#777777", linestyle="--", linewidth=1.0, label=hline_label or None)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)
