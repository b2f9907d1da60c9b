"""Throughput of the drone simulator: ``python -m apps.bench.drone [--devices cpu cuda:0] [--sizes ...]``.

For each device and env count it measures env-steps/s of
- ``physics``: the fused quadrotor kernel alone (8 RK4 substeps + rate controller + motor lag per policy step),
- ``env_step``: the whole fused env step (physics, gates, reward, termination, resets, observation),
- ``env_step_graph``: the same replayed from a CUDA graph of ``--graph-steps`` steps (CUDA only),
- ``env_step_torch``: ``env.step(actions)`` as the learner calls it (torch action copy + kernel),
and, for reference, the policy's forward pass (``policy_forward``) at the same batch size.
Results print as a table and go to ``--out`` as JSON.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import warp as wp

from apps.train_drone import drone_ppo
from learn.config import cli
from learn.io import write_json
from learn.modules import ActorCritic
from learn.stacked import StackedPolicy
from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.drone.quadrotor import QuadrotorBatch, QuadrotorParams


@dataclass(kw_only=True)
class BenchConfig:
    """What the drone bench measures: the devices, env counts and how long each measurement runs."""

    devices: list[str] = field(
        default_factory=lambda: ["cpu"] + (["cuda:0"] if torch.cuda.is_available() else [])
    )
    sizes: list[int] = field(default_factory=lambda: [100, 4096, 262144])
    min_time_s: float = 1.0
    """Repeat each measurement until at least this long has passed."""
    graph_steps: int = 50
    """Env steps per captured CUDA graph."""
    out: Path | None = None


def timed(fn, device: str, min_time_s: float, per_call: int = 1) -> float:
    """Calls per second of ``fn`` (after a warm-up), synchronising the device around the timed region."""
    fn()
    wp.synchronize_device(device)
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        if calls % 4 == 0 or calls > 1000:
            wp.synchronize_device(device)
            elapsed = time.perf_counter() - start
            if elapsed >= min_time_s:
                return calls * per_call / elapsed


def bench_one(device: str, n: int, cfg: BenchConfig) -> dict[str, float]:
    """Env-steps/s of the bare physics, the env step and a training iteration at ``n`` envs on ``device``."""
    res: dict[str, float] = {}
    params = QuadrotorParams()
    phys = QuadrotorBatch(params, n, device)
    phys.actions.assign(np.tile(params.hover_action(), (n, 1)))
    res["physics"] = n * timed(phys.step, device, cfg.min_time_s)

    env = DroneRacingEnv(DroneEnvConfig(), n, "split_s", device, seed=0)
    env.actions.copy_(env.hover_policy_action())
    res["env_step"] = n * timed(env.step_kernel, device, cfg.min_time_s)
    if env.is_cuda:
        wp.synchronize_device(device)
        with wp.ScopedCapture(
            device=env.warp_device
        ) as cap:  # the env's stream (a Warp stream torch also uses)
            for _ in range(cfg.graph_steps):
                env.step_kernel()
        res["env_step_graph"] = n * timed(
            lambda: wp.capture_launch(cap.graph), device, cfg.min_time_s, per_call=cfg.graph_steps
        )
    actions = env.hover_policy_action().repeat(n, 1)
    res["env_step_torch"] = n * timed(lambda: env.step(actions), device, cfg.min_time_s)

    ppo = drone_ppo()
    policy = ActorCritic(
        env.num_obs, env.num_actions, ppo.actor_hidden, ppo.critic_hidden, ppo.activation
    ).to(env.device)
    obs, stacked, noise = env.obs, StackedPolicy([policy], n), [torch.Generator(device=env.device)]

    @torch.no_grad()
    def forward():
        stacked.act_and_value(obs, noise)

    res["policy_forward"] = n * timed(forward, device, cfg.min_time_s)
    return res


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: a row per device and env count, printed and written as JSON to --out."""
    cfg = cli(BenchConfig, argv)
    rows = []
    for device in cfg.devices:
        for n in cfg.sizes:
            r = bench_one(device, n, cfg)
            rows.append({"device": device, "num_envs": n, **r})
            cols = " ".join(f"{k}={v:.3e}" for k, v in r.items())
            print(f"{device:7s} n={n:7d} env-steps/s: {cols}", flush=True)
    info = {"torch": torch.__version__, "warp": wp.config.version}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.out, {"info": info, "results": rows})


if __name__ == "__main__":
    main()
