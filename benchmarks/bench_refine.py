"""Entry point of the benchmark: ``python benchmarks/bench_refine.py --help`` (same as ``repose-warp bench``)."""

import sys

from repose_warp.bench import main

if __name__ == "__main__":
    sys.exit(main())
