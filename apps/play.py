"""Run a trained policy: ``python -m apps.play RUN_DIR [--episodes 100] [--rerun play.rrd] [--stand-still]``.

Loads RUN_DIR/config.json (a drone-racing or quadruped run) and the newest readable checkpoint, runs the
deterministic policy for one episode per env -- drone: from the nominal start; quadruped: robots at the tile centres,
as in validation -- and prints the task's figures. With ``--rerun`` the trajectories and the scene (gates or
terrain) are written to a Rerun recording (open it with ``rerun FILE.rrd``). ``--stand-still`` replaces the
policy by zero actions (quadruped: PD targets at the default pose) on the same task -- the reference a trained
policy must beat.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from apps.common import Task, quiet_warp
from apps.tasks import task_of_run
from learn.config import cli, load_config
from learn.evaluate import evaluate_first_episodes
from learn.modules import ActorCritic, load_weights
from learn.ppo import build_policy
from learn.runner import load_latest_checkpoint
from sim.protocol import resolve_device


@dataclass(kw_only=True)
class PlayConfig:
    run_dir: tyro.conf.Positional[Path]
    """Run directory written by apps.train_drone or apps.train_quadruped."""
    episodes: int = 100
    """Episodes to run (one per env, in parallel)."""
    device: str = "cpu"
    seed: int = 12345
    rerun: Path | None = None
    """Write the episodes' trajectories to this .rrd file."""
    bodies: int = 4
    """With --rerun: animate the bodies of this many of the played envs at every step (0: trajectories only)."""
    stand_still: bool = False
    """Zero actions instead of the checkpoint's policy (a baseline on the run's task)."""


class StandStill:
    """Zero actions: the quadruped's PD targets stay at the default joint angles."""

    def __init__(self, num_actions: int):
        self.num_actions = num_actions

    def act_inference(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], self.num_actions, device=obs.device)


def load_run(run_dir: Path, device: str) -> tuple[Task, object, dict]:
    """The run's task, its config and its newest readable checkpoint (falls back to the previous one)."""
    task = task_of_run(run_dir)
    cfg = load_config(task.config, run_dir / "config.json")
    return task, cfg, load_latest_checkpoint(run_dir, device)[1]


def load_policy(run_dir: Path, device: str) -> tuple[Task, object, ActorCritic]:
    """The run's task and config, and its deterministic policy in eval mode."""
    task, cfg, ck = load_run(run_dir, device)
    policy = build_policy(task.env.num_obs, task.env.num_actions, cfg.ppo).to(device)
    load_weights(policy, ck["policy"], f"the checkpoint of {run_dir}")
    policy.eval()
    return task, cfg, policy


@torch.no_grad()
def record_episodes(env, policy: ActorCritic | StandStill, path: Path, bodies: int = 4) -> None:
    """Run one episode per env and write the trajectories (until each env's first episode ends), the scene and,
    for the first ``bodies`` envs of a task with bodies (``sim.protocol.Bodies``), their bodies at every step."""
    from sim.protocol import Bodies, supports
    from viz.bodies import BodyAnimation
    from viz.recording import Recording

    rec = Recording(path, "warp-isb-play")
    rec.scene(env.scene())
    obs = env.reset()
    shown = range(min(bodies, env.num_envs))
    animation = BodyAnimation.of_envs(rec, env, shown) if shown and supports(env, Bodies) else None
    if animation is not None:
        animation.capture(env, shown)
    positions = [env.positions(env.capture())]  # (N, 3) per step
    length = torch.full(
        (env.num_envs,), env.max_episode_length + 1, device=env.device
    )  # points per trajectory
    for t in range(env.max_episode_length):
        obs, _, dones, _ = env.step(policy.act_inference(obs))
        positions.append(env.positions(env.capture()))
        if animation is not None:
            animation.capture(env, shown)
        length = torch.where(dones & (length > t + 1), torch.full_like(length, t + 1), length)
        if bool((length <= t + 1).all()):
            break
    pos = (
        torch.stack(positions, dim=1).cpu().numpy()
    )  # (N, T+1, 3); after a done the row holds the reset state
    traj = [pos[i, : int(n)] for i, n in enumerate(length.tolist())]
    rec.trajectories("episodes/trajectories", traj)
    if animation is not None:
        animation.write(env.policy_dt)
    rec.close()


def main(argv: list[str] | None = None) -> None:
    cfg = cli(PlayConfig, argv)
    try:
        if cfg.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {cfg.episodes}")
        device = resolve_device(cfg.device)
        task, train_cfg, policy = load_policy(cfg.run_dir, device)
        quiet_warp(train_cfg.verbose)
        env = task.make_play_env(train_cfg, cfg.episodes, device, cfg.seed)
        if cfg.stand_still:
            policy = StandStill(env.num_actions)
    except ValueError as e:
        sys.exit(f"error: {e}")
    metrics = evaluate_first_episodes(env, policy)
    print(" ".join(f"{k.removeprefix('eval/')}={v:.4g}" for k, v in metrics.items()))
    if cfg.rerun is not None:
        record_episodes(env, policy, cfg.rerun, cfg.bodies)
        print(f"recording: {cfg.rerun}")


if __name__ == "__main__":
    main()
