"""``repose-warp`` command line: ``repose-warp {demo,bench} --help``."""

from __future__ import annotations

import argparse
import sys

COMMANDS = {
    "demo": ("repose_warp.demo", "refine perturbed poses against rendered features, write an overlay PNG"),
    "bench": ("repose_warp.bench", "time render / LM iteration / refinement on LineMOD meshes"),
    "train": ("repose_warp.train", "train the U-Net, deep textures and damping on synthetic LineMOD data"),
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to an option's help, except where the default says nothing (None, False, "")."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == "" or not action.help:
            return action.help
        return super()._get_help_string(action)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(
        prog="repose-warp",
        description="Fast 6D object pose refinement (RePOSE) on NVIDIA Warp and PyTorch.",
        epilog="Run 'repose-warp COMMAND --help' for the options of a command.")
    ap.add_argument("command", choices=sorted(COMMANDS), help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items()))
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        ap.parse_args(argv[:1] or ["--help"])
    import importlib

    return importlib.import_module(COMMANDS[argv[0]][0]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
