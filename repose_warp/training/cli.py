"""``repose-warp train``: the command line over :class:`TrainConfig` (one option per field)."""

from __future__ import annotations

import argparse
import dataclasses
import logging

from .config import FIELD_HELP, TrainConfig

__all__ = ["main", "parser"]


def parser() -> argparse.ArgumentParser:
    from ..cli import HelpFormatter

    defaults = TrainConfig()
    ap = argparse.ArgumentParser(
        prog="repose-warp train",
        description="Train RePOSE (U-Net with mask head, deep textures, damping) on synthetic renders of LineMOD "
                    "meshes, a dense stage then end to end (--stage); writes checkpoints, a loss curve and a "
                    "held-out evaluation into --out.",
        epilog="example: repose-warp train --objects ape --device cuda --max-minutes 10 --eval-samples 500; "
               "several processes: torchrun --nproc_per_node N -m repose_warp.cli train ... (DDP, one stream per "
               "rank, effective batch --batch-size x N, --lr as given, rank 0 writes)",
        formatter_class=HelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        value = getattr(defaults, f.name)
        if f.name == "objects":
            ap.add_argument("--objects", nargs="+", default=value, help=FIELD_HELP[f.name])
        elif isinstance(value, bool):
            ap.add_argument(f"--{f.name.replace('_', '-')}", action=argparse.BooleanOptionalAction, default=value,
                            help=FIELD_HELP[f.name])
        else:
            ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(value), default=value,
                            help=FIELD_HELP[f.name])
    ap.add_argument("--resume", help="checkpoint (last.pt) to continue from; the run's options must match its "
                                     "own except how long and where it runs, and --lr / --lr-halve-every, which "
                                     "are honoured from the checkpoint's step on; after the dense stage, the end-to-end stage's "
                                     "own options (--region, --alpha, --add-loss, --iterations, "
                                     "--fixed-point-weight, --loss-points) may be chosen too")
    return ap


def main(argv=None) -> int:
    from .loop import train

    ap = parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    try:
        config.validate()
    except ValueError as exc:
        ap.error(str(exc))
    train(config, resume=args.resume)
    from .distributed import setup, teardown

    teardown(setup(config.device))  # under torchrun: no rank exits while another still talks to it
    return 0
