"""Geometric refinement demo (same as ``repose-warp demo``): ``python examples/geometric_demo.py --help``."""

import sys

from repose_warp.demo import main

if __name__ == "__main__":
    sys.exit(main())
