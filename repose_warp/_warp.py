"""The package's one bridge to Warp: initialisation (quiet), devices, streams, zero-copy views, launches.

* Warp prints a line for every module it loads (its ``config.log_level``). repose-warp lowers that level only
  while its own calls run and restores the user's value afterwards, so nothing changes for the user's Warp
  code; ``REPOSE_WARP_VERBOSE=1`` (or :func:`set_verbose`) keeps Warp's messages.
* Launch sequences hold :data:`LAUNCH_LOCK`: a launch sequence that sets a device's current stream (or records
  a tape) is made atomic, so several threads may call the public functions at once.
"""

from __future__ import annotations

import contextlib
import os
import threading

import torch
import warp as wp

LAUNCH_LOCK = threading.RLock()
_state = {"initialised": False, "verbose": os.environ.get("REPOSE_WARP_VERBOSE", "") not in ("", "0")}


def set_verbose(verbose: bool = True) -> None:
    """Show (True) or hide (False, the default) Warp's own messages (module loads, initialisation) during
    repose-warp's calls. The environment variable ``REPOSE_WARP_VERBOSE=1`` sets it at import."""
    _state["verbose"] = bool(verbose)


@contextlib.contextmanager
def warp_session():
    """Holds :data:`LAUNCH_LOCK`, initialises Warp once and keeps it quiet (unless verbose) for the duration."""
    with LAUNCH_LOCK:
        level = getattr(wp.config, "log_level", None)
        quiet_level = getattr(wp, "LOG_WARNING", None)
        hide = not _state["verbose"] and level is not None and quiet_level is not None and level < quiet_level
        if hide:
            wp.config.log_level = quiet_level
        try:
            if not _state["initialised"]:
                wp.init()
                _state["initialised"] = True
            yield
        finally:
            if hide:
                wp.config.log_level = level


def ensure_initialised() -> None:
    """``wp.init()`` once, quietly (views of torch tensors need an initialised runtime)."""
    if not _state["initialised"]:
        with warp_session():
            pass


def wp_device(device: torch.device) -> str:
    """Warp's name of a torch device (``cpu`` or ``cuda:N``)."""
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"unsupported device {device}: repose-warp runs on 'cpu' and 'cuda'")


def torch_stream(device: torch.device):
    """Warp's view of torch's current stream on ``device`` (None on the CPU)."""
    return wp.stream_from_torch(device) if device.type == "cuda" else None


def on_stream(device: torch.device, stream=None):
    """Context that makes Warp launch on ``stream`` (default: torch's current stream); a no-op on the CPU.
    Call it under :func:`warp_session` (it sets the device's current stream)."""
    if device.type != "cuda":
        return contextlib.nullcontext()
    return wp.ScopedStream(stream if stream is not None else torch_stream(device))


def active_tape():
    """The Warp tape recording launches now (``with wp.Tape():``), or None."""
    try:
        from warp._src.context import runtime
    except ImportError:  # Warp releases before the _src layout
        from warp.context import runtime
    return runtime.tape


def wp_view(t: torch.Tensor, dtype=None, grad: torch.Tensor | None = None):
    """Zero-copy Warp view of a contiguous torch tensor (and of its gradient buffer, for Warp's tape)."""
    if not t.is_contiguous():
        raise ValueError("internal: Warp views need contiguous tensors")
    ensure_initialised()
    kwargs = {} if grad is None else {"grad": grad, "requires_grad": True}
    return wp.from_torch(t, dtype=dtype, **kwargs) if dtype is not None else wp.from_torch(t, **kwargs)


class DeviceArray:
    """A torch tensor that owns the memory, its zero-copy Warp view and, under the tape, its gradient tensor.

    Attributes: ``t`` (torch.Tensor), ``w`` (wp.array over ``t``), ``grad`` (torch.Tensor or None).
    """

    __slots__ = ("t", "w", "grad")

    def __init__(self, shape, device: torch.device, dtype=torch.float32, wp_dtype=None, fill=None,
                 differentiable: bool = False):
        self.t = (torch.empty(shape, dtype=dtype, device=device) if fill is None
                  else torch.full(shape, fill, dtype=dtype, device=device))
        self.grad = torch.zeros_like(self.t) if differentiable and dtype == torch.float32 else None
        self.w = wp_view(self.t, wp_dtype, self.grad)
