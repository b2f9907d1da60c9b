"""Compile, on this CPU machine, the CUDA kernels a quadruped GPU run loads, so that a device machine skips its
first compile (minutes of each lease): ``python tools/gpu/warp_aot_cache.py OUT.txz [--arch 90]``.

Each of the ladder's settings (flat, curriculum, the paper's) trains one iteration with validation on the CPU,
with the GPU run's env counts (MuJoCo Warp specialises some kernels on per-world array sizes); every Warp module
launched (ours, Newton's, MuJoCo Warp's, including the kernels they generate for this model), at the block size
each launch asked for, is then compiled with NVRTC for ``sm_<arch>`` as a cubin into a fresh kernel cache, which
is packed (cubins and their .meta only) into OUT.txz. On the device, unpack it into ``$WARP_CACHE_PATH/`` before the run
(``tools/gpu/gpu_ladder.sh``: ``LADDER_CACHE_DIR`` holding the file as ``warp_cache.txz.part00``). Warp finds a
module there under the same content hash, block size and arch; a module the CPU run never launches (a CUDA-only
path) still compiles there.
The device must pick cubins of this arch: it does when its driver's CUDA is older than Warp's NVRTC (580 / CUDA
13.0 against 13.4 here).
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import tarfile
import tempfile
import time
from pathlib import Path

# the ladder's rungs (tools/gpu/gpu_ladder.sh), each as train_quadruped flags
SETTINGS = {
    "flat": ["--env.terrain.types", "flat"],
    "curriculum": ["--env.spawn", "curriculum"],
    "paper": [],
}


def record_launches(wp) -> dict:
    """Wrap ``wp.launch`` / ``wp.launch_tiled`` to note every (module, CUDA block size) launched: the block size
    a launch asks for (256 when it names none) is part of a module's cache key on CUDA, while on the CPU every
    launch runs with block size 1. Returns the dict the wrappers fill, values (module, block size)."""
    seen: dict = {}
    launch, launch_tiled = wp.launch, wp.launch_tiled
    launch_signature = inspect.signature(launch)

    def note(kernel, block_dim) -> None:
        block_dim = 256 if block_dim is None or block_dim <= 0 else int(block_dim)
        seen.setdefault((id(kernel.module), block_dim), (kernel.module, block_dim))

    def recording_launch(kernel, *a, **kw):
        note(kernel, launch_signature.bind(kernel, *a, **kw).arguments.get("block_dim"))
        return launch(kernel, *a, **kw)

    def recording_launch_tiled(kernel, *a, **kw):
        note(kernel, kw.get("block_dim"))
        return launch_tiled(kernel, *a, **kw)

    wp.launch, wp.launch_tiled = recording_launch, recording_launch_tiled
    return seen


def compile_variant(wp, module, block_dim: int, arch: int) -> None:
    """``module`` compiled for ``sm_<arch>`` at ``block_dim`` into the kernel cache (Warp keys both)."""
    saved = module.options["block_dim"]
    module.options["block_dim"] = block_dim
    try:
        wp.compile_aot_module(module, arch=arch)
    except Exception as e:  # a module that cannot compile this way compiles on the device instead
        print(f"  {module.name} (block {block_dim}): skipped ({type(e).__name__}: {e})", file=sys.stderr)
    finally:
        module.options["block_dim"] = saved


def main() -> None:
    """The cache tool's CLI: compile a GPU run's kernels for --arch on this machine and pack the cache into
    OUT."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="the packed cache (.txz, xz-compressed tar)")
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100 and H200)")
    parser.add_argument("--num-envs", type=int, default=1024, help="training envs of the GPU runs")
    parser.add_argument(
        "--eval-envs-per-tile",
        type=int,
        default=4,
        help="validation robots per tile (a pack of R runs: 4 R, its batched evaluation env)",
    )
    parser.add_argument(
        "--settings",
        nargs="+",
        choices=sorted(SETTINGS),
        default=list(SETTINGS),
        help="which of the ladder's settings to run (a pack of R runs of N envs: 'paper' at "
        "--num-envs R*N --eval-envs-per-tile 4R, the pack's batched envs)",
    )
    args = parser.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="warp_aot_"))
    os.environ["WARP_CACHE_PATH"] = str(cache)  # before Warp initialises

    import warp as wp

    from apps.train_quadruped import main as train_main

    wp.init()
    launched = record_launches(wp)
    # one iteration and one evaluation at the GPU run's env counts: MuJoCo Warp specialises some kernels on
    # per-world array sizes
    train = ["--device", "cpu", "--num-envs", str(args.num_envs), "--iterations", "1", "--eval-every", "1"]
    evaluation = ["--eval-envs-per-tile", str(args.eval_envs_per_tile), "--eval-episode-s", "0.1"]
    for name in args.settings:
        flags = SETTINGS[name]
        with tempfile.TemporaryDirectory() as run_dir:
            argv = [*train, *evaluation, "--no-progress", "--out", run_dir, *flags]
            start = time.perf_counter()
            train_main(argv)
            print(f"{name}: trained one iteration in {time.perf_counter() - start:.0f} s", flush=True)
    print(
        f"{len(launched)} (module, block size) pairs launched; compiling them for sm_{args.arch}", flush=True
    )
    start = time.perf_counter()
    for i, (module, block_dim) in enumerate(list(launched.values())):
        compile_variant(wp, module, block_dim, args.arch)
        if (i + 1) % 20 == 0:
            print(f"  {i + 1}/{len(launched)} in {time.perf_counter() - start:.0f} s", flush=True)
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
