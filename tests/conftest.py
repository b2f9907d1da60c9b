import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("WARP_LOG_LEVEL", "warning")

import warp as wp

wp.config.quiet = True
wp.init()
