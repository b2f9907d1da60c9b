"""Compile, on this CPU machine, the CUDA kernels a quadruped GPU run loads, so that a device machine skips its
first compile (minutes of each lease): ``python scripts/warp_aot_cache.py OUT.txz [--arch 90]``.

Each of the ladder's settings (flat, curriculum, the paper's) trains one tiny iteration with validation on the
CPU; every Warp module that run loaded (ours, Newton's, MuJoCo Warp's, including the kernels they generate for
this model) is then compiled with NVRTC for ``sm_<arch>`` as a cubin into a fresh kernel cache, which is packed
(cubins and their .meta only) into OUT.txz. On the device, unpack it into ``$WARP_CACHE_PATH/`` before the run
(``scripts/gpu_ladder.sh``: ``LADDER_CACHE_DIR`` holding the file as ``warp_cache.txz.part00``). Warp finds a
module there under the same content hash and arch;
a module the CPU run never loads (a CUDA-only path) or launches with another block size still compiles there.
The device must pick cubins of this arch: it does when its driver's CUDA is older than Warp's NVRTC (580 / CUDA
13.0 against 13.4 here).
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
import time
from pathlib import Path

# the ladder's rungs (scripts/gpu_ladder.sh), each as train_quadruped flags
SETTINGS = {
    "flat": ["--env.terrain.types", "flat"],
    "curriculum": ["--env.spawn", "curriculum"],
    "paper": [],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="the packed cache (.txz, xz-compressed tar)")
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100 and H200)")
    args = parser.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="warp_aot_"))
    os.environ["WARP_CACHE_PATH"] = str(cache)  # before Warp initialises

    import warp as wp
    import warp._src.context as warp_context

    from apps.train_quadruped import main as train_main

    wp.init()
    for name, flags in SETTINGS.items():
        with tempfile.TemporaryDirectory() as run_dir:
            argv = ["--device", "cpu", "--num-envs", "4", "--iterations", "1", "--eval-every", "1",
                    "--eval-envs-per-tile", "1", "--eval-episode-s", "0.1", "--no-progress",
                    "--out", run_dir, *flags]  # fmt: skip
            start = time.perf_counter()
            train_main(argv)
            print(f"{name}: trained one iteration in {time.perf_counter() - start:.0f} s", flush=True)
    loaded = [m for m in warp_context.user_modules.values() if m.execs]
    print(f"{len(loaded)} modules loaded; compiling them for sm_{args.arch}", flush=True)
    start = time.perf_counter()
    for i, module in enumerate(loaded):
        try:
            wp.compile_aot_module(module, arch=args.arch)
        except Exception as e:  # a module that cannot compile this way compiles on the device instead
            print(f"  {module.name}: skipped ({type(e).__name__}: {e})", file=sys.stderr)
        if (i + 1) % 20 == 0:
            print(f"  {i + 1}/{len(loaded)} in {time.perf_counter() - start:.0f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    with tarfile.open(args.out, "w:xz") as tar:
        for cubin in sorted(cache.rglob(f"*.sm{args.arch}.cubin")):
            for path in [cubin, *sorted(cubin.parent.glob("*.meta"))]:
                tar.add(path, arcname=str(path.relative_to(cache)))
                count += 1
    print(f"{count} files ({args.out.stat().st_size / 1e6:.1f} MB) in {args.out}", flush=True)


if __name__ == "__main__":
    main()
