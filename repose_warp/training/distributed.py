"""Several processes, one training: ``torchrun --nproc_per_node N -m repose_warp.cli train ...``.

torchrun sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` (and the rendezvous address); :func:`setup` then joins
the process group (NCCL on CUDA, gloo on the CPU) and the model is wrapped in
:class:`torch.nn.parallel.DistributedDataParallel`. Each rank draws its own synthetic stream (training seed
``seed + RANK_SEED_STRIDE * rank``; rank 0's is the single-process stream, so one rank reproduces a plain run),
DDP averages the gradients, and rank 0 alone writes checkpoints, the loss curve, logs and the evaluation.

The effective batch is ``batch_size * world_size``; the learning rate is taken as given (no automatic scaling:
scale ``--lr`` yourself, e.g. linearly with the world size, if the larger batch calls for it). BatchNorm
statistics are per rank, as with DDP by default (on GPUs :class:`torch.nn.SyncBatchNorm` would pool them; it has
no CPU implementation, so it is not used). A checkpoint holds the unwrapped model and resumes on any number of
ranks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

__all__ = ["DistContext", "setup", "teardown", "unwrap", "RANK_SEED_STRIDE"]

RANK_SEED_STRIDE = 7919


@dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    def any(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is true on any (an all-reduce; the flag itself when alone)."""
        if not self.active:
            return bool(flag)
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return bool(t.item() > 0)


def setup(device: str) -> DistContext:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1), or return a single-process context.
    On CUDA each rank takes ``cuda:LOCAL_RANK``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(0, 1, device)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    return DistContext(rank, world, device)


def teardown(ctx: DistContext) -> None:
    """End of a torchrun command: every rank waits for the others (rank 0 may still be writing outputs), then
    leaves the process group. Without it a rank that is done first can exit while a peer's gloo connection is
    still open, and the peer aborts. A no-op in a single process."""
    if ctx.active and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def wrap(model: torch.nn.Module, ctx: DistContext):
    """The model as the loss functions call it: DDP over ``model`` when distributed, else ``model``."""
    if not ctx.active:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [torch.device(ctx.device).index] if torch.device(ctx.device).type == "cuda" else None
    # a batch uses only its objects' textures, and the dense stage neither textures nor damping
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)


def unwrap(model):
    """The module behind a DDP wrapper (or the model itself)."""
    return getattr(model, "module", model)
