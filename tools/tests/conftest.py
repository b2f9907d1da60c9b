import importlib.util
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("WARP_LOG_LEVEL", "warning")

import warp as wp  # noqa: E402

wp.config.quiet = True
wp.init()


def load_script(name: str):
    """tools/gpu/<name>.py as a module (the GPU scripts are not a package)."""
    path = ROOT / "tools" / "gpu" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
