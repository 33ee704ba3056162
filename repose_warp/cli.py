"""``repose-warp`` command line: ``repose-warp {bench,calibrate,demo,eval,refine,train,train-depth} --help``.

Errors a user can fix (a missing file, a bad option, an output that exists, no CUDA device) end in one line on
stderr and exit status 2; ``--traceback`` shows the whole traceback instead.
"""

from __future__ import annotations

import argparse
import sys

COMMANDS = {
    "calibrate": ("repose_warp.training.calibrate", "fit a checkpoint's step gains (how far the LM's step is "
                  "followed, per axis) on synthetic samples; writes a new checkpoint"),
    "demo": ("repose_warp.demo", "refine perturbed poses against rendered features, write an overlay PNG"),
    "bench": ("repose_warp.bench", "time render / LM iteration / refinement on LineMOD meshes"),
    "eval": ("repose_warp.evaluation", "the evaluation protocol (held-out synthetic LineMOD, ADD(-S), AUC, iterations)"),
    "refine": ("repose_warp.scene_refine", "refine a BOP scene's pose estimates (results CSV) with a learned model"),
    "train": ("repose_warp.training.cli", "train the U-Net, deep textures and damping on synthetic LineMOD data"),
    "train-depth": ("repose_warp.training.depth", "train a model's depth head (the depth its refined poses still "
                    "have wrong) on its own outputs; writes a new checkpoint"),
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to an option's help, except where the default says nothing (None, False, "")."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == "" or not action.help:
            return action.help
        return super()._get_help_string(action)


def check_device_arg(ap, device: str) -> None:
    """``ap.error`` unless ``device`` is a torch device this machine has (cpu, or cuda with CUDA)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        ap.error(f"--device {device}: not a torch device (use cpu or cuda[:N])")
    if dev.type == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device {device}: this torch has no CUDA device (torch {torch.__version__}); use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        ap.error(f"--device {device}: repose-warp runs on cpu and cuda")


USER_ERRORS = (ValueError, TypeError, FileNotFoundError, FileExistsError, NotADirectoryError, PermissionError)


def run_command(main, argv, prog: str) -> int:
    """Run a command's ``main(argv)``; a user error becomes ``prog: error: message`` and exit status 2."""
    show_traceback = "--traceback" in argv
    argv = [a for a in argv if a != "--traceback"]
    try:
        return main(argv)
    except USER_ERRORS as exc:
        if show_traceback:
            raise
        sys.stderr.write(f"{prog}: error: {exc}\n(run with --traceback for details)\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130


def main(argv=None) -> int:
    from . import __version__

    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(
        prog="repose-warp",
        description="Fast 6D object pose refinement (RePOSE) on NVIDIA Warp and PyTorch.",
        epilog="Run 'repose-warp COMMAND --help' for the options of a command; any command takes --traceback "
               "to show a full traceback on errors. REPOSE_WARP_VERBOSE=1 shows Warp's own messages.")
    ap.add_argument("--version", action="version", version=f"repose-warp {__version__}")
    ap.add_argument("command", choices=sorted(COMMANDS), help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items()))
    if not argv or argv[0] in ("-h", "--help", "--version") or argv[0] not in COMMANDS:
        ap.parse_args(argv[:1] or ["--help"])
    import importlib

    module = importlib.import_module(COMMANDS[argv[0]][0])
    return run_command(module.main, argv[1:], f"repose-warp {argv[0]}")


if __name__ == "__main__":
    sys.exit(main())
