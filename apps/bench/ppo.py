"""Our PPO against rsl-rl-lib's on the same drone env and seed: ``python -m apps.bench.ppo [--iterations 60]``.

Both learners get the same PPOConfig (rsl-rl through ``learn.rsl_rl_interop``), the same env settings and seed.
Reported per learner: the learning curve (mean return of the episodes finished in each iteration), the mean update
time and the mean iteration time. Results print and go to ``--out`` as JSON.
"""

from __future__ import annotations

import contextlib
import io
import time
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import torch

from apps.train_drone import drone_ppo
from learn.config import cli
from learn.io import read_metrics, write_json
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.protocol import resolve_device


@dataclass(kw_only=True)
class BenchPPOConfig:
    """What the PPO comparison runs: the device, track, env count, iterations and seed shared by both
    learners."""

    device: str = "cpu"
    track: str = "circle"
    num_envs: int = 64
    num_steps_per_env: int = 100
    iterations: int = 60
    seed: int = 0
    out: Path | None = None


class EpisodeReturns:
    """Mean return of the episodes that finished since the last call, tracked around env.step."""

    def __init__(self, env: DroneRacingEnv):
        self.env, self._step = env, env.step
        self.running = torch.zeros(env.num_envs, device=env.device)
        self.finished: list[torch.Tensor] = []
        env.step = self.step

    def step(self, actions):
        obs, rew, dones, extras = self._step(actions)
        self.running += rew
        self.finished.append(self.running[dones].clone())
        self.running[dones] = 0.0
        return obs, rew, dones, extras

    def pop_mean(self) -> float:
        done = torch.cat(self.finished) if self.finished else torch.zeros(0)
        self.finished = []
        return float(done.mean()) if done.numel() else float("nan")


def run_ours(cfg: BenchPPOConfig, device: str) -> dict:
    """Our runner's iterations on the drone env: seconds per iteration and the returns it reached."""
    ppo = drone_ppo()
    ppo.num_steps_per_env = cfg.num_steps_per_env
    env = DroneRacingEnv(DroneEnvConfig(), cfg.num_envs, cfg.track, device, seed=cfg.seed)
    with TemporaryDirectory() as tmp:
        runner = OnPolicyRunner(
            env,
            ppo,
            RunnerConfig(iterations=cfg.iterations, eval_every=0, save_every=10**9, progress=False),
            Path(tmp),
            seed=cfg.seed,
        )
        runner.learn()
        recs = read_metrics(Path(tmp) / "metrics.jsonl")
    return {
        "curve": [r.get("train/episode_return") for r in recs],
        "update_s": float(np.mean([r["time/update_s"] for r in recs])),
        "iteration_s": float(np.mean([r["time/update_s"] + r["time/rollout_s"] for r in recs])),
    }


def run_rsl_rl(cfg: BenchPPOConfig, device: str) -> dict:
    """rsl-rl-lib's runner on the same env and PPO settings: seconds per iteration and the returns it reached."""
    from rsl_rl.runners import OnPolicyRunner as RslRunner

    from learn.rsl_rl_interop import RslRlVecEnv, rsl_rl_train_cfg

    ppo = drone_ppo()
    ppo.num_steps_per_env = cfg.num_steps_per_env
    torch.manual_seed(cfg.seed)
    env = DroneRacingEnv(DroneEnvConfig(), cfg.num_envs, cfg.track, device, seed=cfg.seed)
    returns = EpisodeReturns(env)
    with contextlib.redirect_stdout(io.StringIO()):
        runner = RslRunner(RslRlVecEnv(env), rsl_rl_train_cfg(ppo), log_dir=None, device=device)
    update = runner.alg.update
    update_times: list[float] = []

    def timed_update(*a, **kw):
        t0 = time.perf_counter()
        out = update(*a, **kw)
        update_times.append(time.perf_counter() - t0)
        return out

    runner.alg.update = timed_update
    curve, it_times = [], []
    for _ in range(cfg.iterations):
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            runner.learn(1)
        it_times.append(time.perf_counter() - t0)
        curve.append(returns.pop_mean())
    return {"curve": curve, "update_s": float(np.mean(update_times)), "iteration_s": float(np.mean(it_times))}


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: both learners, printed and written as JSON to --out."""
    cfg = cli(BenchPPOConfig, argv)
    device = resolve_device(cfg.device)
    res = {
        "config": {k: str(v) for k, v in vars(cfg).items()},
        "ours": run_ours(cfg, device),
        "rsl_rl": run_rsl_rl(cfg, device),
    }
    for name in ("ours", "rsl_rl"):
        r = res[name]
        tail = [v for v in r["curve"][-5:] if v is not None and np.isfinite(v)]
        print(
            f"{name:7s} update {1e3 * r['update_s']:.1f} ms  iteration {1e3 * r['iteration_s']:.1f} ms  "
            f"return(first) {r['curve'][0]:.2f}  return(last 5) {np.mean(tail):.2f}"
        )
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.out, res)


if __name__ == "__main__":
    main()
