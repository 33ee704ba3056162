"""``python -m repose_warp.pretrained {list,export}``."""

import sys

from . import main

sys.exit(main())
