"""Throughput of the quadruped task: ``python -m apps.bench_quadruped [--device cuda:0] [--sizes 1024 4096]``.

For each env count, in one process on one device, env-steps/s of
- ``physics``: the bare solver substeps of a policy step (``decimation`` MuJoCo Warp steps + contact sensor; one
  CUDA graph on GPU) -- the floor everything else is compared with,
- ``env_step``: ``env.step(actions)`` (PD targets, physics, rewards/terminations/resets, FK + observation),
- ``rollout``: the runner's rollout (env steps + policy inference + storage + GAE),
- ``iteration``: a full PPO training iteration (rollout + update), i.e. end-to-end training throughput,
and the ratios env_step/physics and iteration/physics. Table on stdout, JSON to ``--out``.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import warp as wp

from apps.bench_drone import timed
from apps.train_quadruped import quadruped_ppo
from learn.config import cli
from learn.io import write_json
from learn.ppo import PPOConfig
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.protocol import resolve_device
from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig


@dataclass(kw_only=True)
class BenchConfig:
    device: str = "auto"
    sizes: list[int] = field(default_factory=lambda: [1024, 4096])
    min_time_s: float = 2.0
    """Repeat each step measurement until at least this long has passed."""
    iterations: int = 3
    """Training iterations timed (after one warm-up iteration)."""
    env: QuadrupedEnvConfig = field(default_factory=QuadrupedEnvConfig)
    ppo: PPOConfig = field(default_factory=quadruped_ppo)
    """The quadruped's training PPO (apps.train_quadruped)."""
    out: Path | None = None


def bench_size(n: int, cfg: BenchConfig, device: str) -> dict[str, float]:
    t0 = time.perf_counter()
    env = QuadrupedEnv(cfg.env, n, device, seed=0)
    res: dict[str, float] = {"num_envs": n, "build_s": time.perf_counter() - t0}
    actions = torch.zeros(n, env.num_actions, device=env.device)
    t0 = time.perf_counter()
    env.step(actions)  # compiles (and captures the physics graph on CUDA)
    wp.synchronize_device(device)
    res["first_step_s"] = time.perf_counter() - t0
    res["physics"] = n * timed(env.physics_step, device, cfg.min_time_s)
    res["env_step"] = n * timed(lambda: env.step(actions), device, cfg.min_time_s)
    with tempfile.TemporaryDirectory() as out:
        runner = OnPolicyRunner(env, cfg.ppo, RunnerConfig(iterations=10**6, eval_every=0, save_every=10**6,
                                                           progress=False), Path(out))  # fmt: skip
        samples = cfg.ppo.num_steps_per_env * n

        def rollout() -> None:
            runner.rollout()
            runner.storage.clear()

        res["rollout"] = samples * timed(rollout, device, 0.0)
        runner.cfg.iterations = runner.iteration + 1
        runner.learn()  # warm-up iteration
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        runner.cfg.iterations = runner.iteration + cfg.iterations
        runner.learn()
        wp.synchronize_device(device)
        res["iteration"] = samples * cfg.iterations / (time.perf_counter() - t0)
        runner.close_logs()
    res["overflowed_world_substeps"] = int(env.overflow_count.item())
    res["env_step_over_physics"] = res["physics"] / res["env_step"]
    res["iteration_over_physics"] = res["physics"] / res["iteration"]
    return res


def main(argv: list[str] | None = None) -> None:
    cfg = cli(BenchConfig, argv)
    device = resolve_device(cfg.device)
    name = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
    rows = [bench_size(n, cfg, device) for n in cfg.sizes]
    print(f"device {device} ({name}); env-steps/s")
    keys = ["physics", "env_step", "rollout", "iteration", "env_step_over_physics", "iteration_over_physics"]
    print(f"{'envs':>6} " + " ".join(f"{k:>22}" for k in keys))
    for r in rows:
        print(
            f"{r['num_envs']:>6} "
            + " ".join(f"{r[k]:>22,.3f}" if "over" in k else f"{r[k]:>22,.0f}" for k in keys)
        )
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.out, {"device": device, "name": name, "results": rows})


if __name__ == "__main__":
    main()
