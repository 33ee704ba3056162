"""The optimiser's part of a training step: Adam, the clipped and guarded step, and that step as one CUDA graph.

A training step is ``stepper.zero_grad()``, the loss's backward, ``stepper.step()`` (:class:`OptimizerStep`).
Eagerly, ``step()`` is :func:`apply_gradients`: the gradient norm clipped to 10, then Adam's step, skipped where the
gradient is not finite. On CUDA the host issues that as several dozen small operations a step (~2.6 ms of host time
on an H200, 2026-12-21, for the 82 parameter tensors of RePOSE); ``OptimizerStep(graph=True)`` replays them as one
captured CUDA graph instead.
"""

from __future__ import annotations

import logging

import torch

logger = logging.getLogger("repose_warp.train")

__all__ = ["OptimizerStep", "apply_gradients", "make_optimizer"]

MAX_GRAD_NORM = 10.0


def make_optimizer(model, lr: float, device) -> torch.optim.Adam:
    """Adam over the model's parameters; on CUDA the fused implementation (one kernel for all parameters
    instead of several per tensor; the same update and the same state dict, so checkpoints move between the
    two)."""
    fused = torch.device(device).type == "cuda"
    return torch.optim.Adam(model.parameters(), lr=lr, fused=fused)


def apply_gradients(model, opt: torch.optim.Adam) -> None:
    """The optimiser step of a training step, after the backward: clip the gradient norm to 10, then
    ``opt.step()``, skipped where the gradient is not finite (weights, moments and step count unchanged).

    With the fused Adam of :func:`make_optimizer` (CUDA) the skip is decided on the device, without a host
    synchronisation: the fused kernel reads a ``found_inf`` flag (the mechanism of ``torch.amp.GradScaler``), one
    tensor instead of a ``torch.where`` per parameter (82 of them cost the host ~4 ms a step on an H200). Elsewhere
    the flag is read on the host."""
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), MAX_GRAD_NORM)
    if all(group.get("fused") for group in opt.param_groups):
        opt.found_inf = (~torch.isfinite(norm)).float()
        try:
            opt.step()
        finally:
            del opt.found_inf
    elif bool(torch.isfinite(norm)):
        opt.step()


class OptimizerStep:
    """The optimiser's part of a training step: :meth:`zero_grad` before the backward, :meth:`step` after it
    (:func:`apply_gradients`: clip to norm 10, Adam's step unless the gradient is not finite).

    Args:
        model: the module whose parameters ``opt`` holds (their gradients are clipped).
        opt: the Adam of :func:`make_optimizer`.
        graph: replay the step as one CUDA graph (``repose-warp train --optimizer-graph``). Needs the fused Adam
            (``make_optimizer`` on a CUDA device) and every parameter on CUDA; raises ValueError otherwise.

    With ``graph`` the graph clips, sets the skip flag, takes the fused Adam step and zeroes the gradients in
    place, so the gradient tensors stay allocated between steps (zeroed, never set to None: the graph reads the
    same tensors every step) and :meth:`zero_grad` has nothing left to do. A graph holds one set of gradient
    tensors and one learning rate per parameter group: when either changes (the schedule halves the rate, a stage
    starts training more parameters), that step runs eagerly (Adam's state for new parameters is made there) and
    the next one captures a new graph. After ``opt.load_state_dict`` (new state tensors) call :meth:`reset`. The
    update is the eager one's (the same fused kernel); the optimiser's ``capturable`` flag is set for the capture.
    """

    def __init__(self, model, opt: torch.optim.Optimizer, graph: bool = False):
        self.model, self.opt, self.graph = model, opt, bool(graph)
        self.params = [p for group in opt.param_groups for p in group["params"]]
        if self.graph:
            if not all(group.get("fused") for group in opt.param_groups):
                raise ValueError("OptimizerStep(graph=True): needs the fused Adam (make_optimizer on a CUDA device)")
            off = sorted({str(p.device) for p in self.params if not p.is_cuda})
            if off:
                raise ValueError(f"OptimizerStep(graph=True): the parameters must be on CUDA, some are on {off}")
        self.captures = 0  # how many graphs were captured (a new one per change of gradients or learning rate)
        self.reset()

    def reset(self) -> None:
        """Forget the captured graph (the next step runs eagerly, the one after captures anew)."""
        self._graph, self._key, self._seen = None, None, None

    def _signature(self) -> tuple:
        grads = tuple(0 if p.grad is None else p.grad.data_ptr() for p in self.params)
        return grads + tuple(float(group["lr"]) for group in self.opt.param_groups)

    def zero_grad(self) -> None:
        """Before the backward: drop the gradients (eager), or zero them in place until a graph does it."""
        if not self.graph:
            self.opt.zero_grad(set_to_none=True)
        elif self._graph is None:
            self.opt.zero_grad(set_to_none=False)

    def _apply_and_zero(self) -> None:
        apply_gradients(self.model, self.opt)
        grads = [p.grad for p in self.params if p.grad is not None]
        if grads:
            torch._foreach_zero_(grads)

    def step(self) -> None:
        """After the backward: the clipped, guarded Adam step (eager, or the graph's replay)."""
        if not self.graph:
            apply_gradients(self.model, self.opt)
            return
        key = self._signature()
        if key == self._key:
            self._graph.replay()
            return
        self._graph = self._key = None
        if key != self._seen:  # new gradients or learning rate: this step eagerly, capture at the next one
            self._seen = key
            for group in self.opt.param_groups:
                group["capturable"] = True
            self._apply_and_zero()
            return
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):  # captured, not run: the replay below takes this step
            self._apply_and_zero()
        self._graph, self._key = graph, key
        self.captures += 1
        logger.debug("optimiser step captured as a CUDA graph (%d so far)", self.captures)
        graph.replay()
