"""Several runs of a grid in one process on one batched env:
``python -m apps.train_pack --task drone --runs none_s0 cl_s0 cl_s1 --out runs/grid [--iterations N] [-- FLAGS]``.

Each name METHOD_sSEED is a run of ``apps.experiment``'s grid (same method specs, same folders ``OUT/<name>``):
its config is what ``apps.experiment`` would start it with (the method's flags, ``--seed``, ``--out`` and the flags
after ``--``), or, when the folder holds a checkpoint, the run resumed. The runs must differ only in method, seed
and folder, and be at the same iteration; they train in lockstep (``learn.pack``), each with its own run
directory, metrics, checkpoints and resume, and each gives the numbers it gives alone with the same seed (a run's
``time/rollout_s`` is the whole pack's rollout, so its ``time/steps_per_s`` is its share of the pack's;
``time/eval_s`` is the pack's one batched evaluation of all its runs).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from apps.common import apply_tf32, quiet_warp, resolve_run, start_runner
from apps.experiment import method_flags
from apps.mps import apply_blocking_sync
from learn.config import cli, parse_cli, to_dict
from learn.pack import RunPack, TorchRng
from learn.runner import has_checkpoint
from sim.env_slice import EnvSlice, SharedRestore
from tasks import get_task
from tasks.base import Task

PER_RUN = ("seed", "out", "resume", "isb", "progress")
"""Config fields in which the runs of a pack may differ."""


@dataclass(kw_only=True)
class PackConfig:
    """A pack: the task, the runs (method_sSEED names) trained together in this process, and the grid folder
    they go to."""

    task: str = "drone"
    """A task of the registry (tasks): drone | quadruped."""
    runs: list[str]
    """Run names METHOD_sSEED (as apps.experiment names them), e.g. none_s0 cl+argpartition_s3."""
    out: Path = Path("runs/grid")
    """Grid folder: run NAME lives in OUT/NAME."""
    iterations: int = 2000
    device: str = "auto"
    progress: bool = True
    interleave_updates: bool = True
    """Take one optimiser step of each run in turn, on CUDA each run's on a stream of its own (``learn.pack``);
    ``--no-interleave-updates``: one run's whole update after another's (the same numbers; to compare)."""


def split_name(name: str) -> tuple[str, int]:
    """'cl+allanchors_s3' -> ('cl+allanchors', 3); a one-line ValueError for anything else."""
    method, sep, seed = name.rpartition("_s")
    if not sep or not method or not seed.isdigit():
        raise ValueError(f"run name {name!r} is not METHOD_sSEED")
    method_flags(method)
    return method, int(seed)


def run_config(task: Task, cfg: PackConfig, name: str, extra: list[str]):
    """A run's train config: resumed from OUT/NAME when it holds a checkpoint, else started as the grid would."""
    method, seed = split_name(name)
    run_dir = cfg.out / name
    common = ["--iterations", str(cfg.iterations), "--device", cfg.device, "--no-progress"]
    if has_checkpoint(run_dir):
        return parse_cli(task.config, ["--resume", str(run_dir), *common])
    return parse_cli(
        task.config,
        [*method_flags(method), "--seed", str(seed), "--out", str(run_dir), "--force", *common, *extra],
    )


def check_compatible(cfgs: list) -> None:
    """The runs of a pack share their env and schedule: every config field but ``PER_RUN`` must agree."""
    ref = {k: v for k, v in to_dict(cfgs[0]).items() if k not in PER_RUN}
    for c in cfgs[1:]:
        other = {k: v for k, v in to_dict(c).items() if k not in PER_RUN}
        diff = sorted(k for k in ref if ref[k] != other.get(k))
        if diff:
            raise ValueError(f"runs {cfgs[0].out.name} and {c.out.name} differ in {', '.join(diff)}")
    if any(c.rerun is not None for c in cfgs):
        raise ValueError("a pack does not write Rerun recordings; train the run alone for --rerun")


def build_pack(
    task: Task, cfgs: list, device: str, progress: bool = True, interleave: bool = True
) -> RunPack:
    """One env for the runs' training envs and one for their evaluation envs (``task.make_envs``); each run's
    runner on its block, built as a run alone builds it (``apps.common.start_runner``), then its RNG state set
    aside; the pack evaluates every run at once on its block of the evaluation env."""
    check_compatible(cfgs)
    env, eval_env = task.make_envs(cfgs, device, tuple(c.seed for c in cfgs), cfgs[0].eval_every > 0)
    n, shared = cfgs[0].num_envs, SharedRestore(env)  # one restore per env step for all runs' ISB restarts
    runners, rngs = [], []
    for k, cfg in enumerate(cfgs):
        runners.append(start_runner(cfg, task, EnvSlice(env, k * n, (k + 1) * n, shared), None, cfg.seed))
        rngs.append(TorchRng(device))
    return RunPack(env, runners, rngs, progress=progress, eval_env=eval_env, interleave=interleave)


def run_pack(cfg: PackConfig, extra: list[str]) -> list[dict[str, float]]:
    """Build the runs' configs, check them, train them in lockstep; every run's last record."""
    task = get_task(cfg.task)
    if not cfg.runs or len(set(cfg.runs)) != len(cfg.runs):
        raise ValueError(f"need distinct run names, got {cfg.runs}")
    cfgs = [run_config(task, cfg, name, extra) for name in cfg.runs]
    for c in cfgs:  # the same --device for every run
        device = resolve_run(c, task)
    if cfgs[0].blocking_sync:
        apply_blocking_sync(device)
    apply_tf32(device, cfgs[0].tf32)  # the runs agree on it (check_compatible)
    quiet_warp(cfgs[0].verbose)
    order = "interleaved" if cfg.interleave_updates else "one after another"
    print(f"pack of {len(cfgs)} runs on {device} ({', '.join(cfg.runs)}), updates {order}", flush=True)
    pack = build_pack(task, cfgs, device, progress=cfg.progress, interleave=cfg.interleave_updates)
    try:
        records = pack.learn()
    finally:
        pack.close()
    if pack.stopped:  # SIGTERM or Ctrl-C: every run checkpointed, resumable; the exit code says which
        sys.exit(pack.runners[0].stop_code)
    return records


def main(argv: list[str] | None = None) -> None:
    """The pack CLI: flags after ``--`` go to every run's config; exits as a run alone would (resumable codes
    included)."""
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    cfg = cli(PackConfig, argv[: argv.index("--")] if "--" in argv else argv)
    try:
        records = run_pack(cfg, extra)
    except ValueError as e:
        sys.exit(f"error: {e}")
    for name, rec in zip(cfg.runs, records, strict=True):
        print(
            f"{name}: iteration {rec.get('iteration')} return {rec.get('train/episode_return', float('nan')):.4g}"
        )


if __name__ == "__main__":
    main()
