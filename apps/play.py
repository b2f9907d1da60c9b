"""Run a trained policy: ``python -m apps.play RUN_DIR [--episodes 100] [--rerun play.rrd] [--still play.png]
[--stand-still]``.

Loads RUN_DIR/config.json (a drone-racing or quadruped run) and the newest readable checkpoint, runs the
deterministic policy for one episode per env -- drone: from the nominal start; quadruped: robots at the tile centres,
as in validation -- and prints the task's figures. With ``--rerun`` the trajectories and the scene (gates or
terrain) are written to a Rerun recording (open it with ``rerun FILE.rrd``); ``--still`` draws the first env's
bodies at a few instants of its episode as a PNG (``viz.strobe``). ``--stand-still`` replaces the
policy by zero actions (quadruped: PD targets at the default pose) on the same task -- the reference a trained
policy must beat.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from apps.common import quiet_warp
from learn.config import cli, load_config
from learn.evaluate import evaluate_first_episodes
from learn.modules import ActorCritic, load_weights
from learn.ppo import build_policy
from learn.runner import load_latest_checkpoint
from sim.protocol import Bodies, resolve_device, supports
from tasks import task_of_run
from tasks.base import Task


@dataclass(kw_only=True)
class PlayConfig:
    """Play a trained policy: the run, how many episodes, where and how to record them (Rerun, a still image)."""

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
    still: Path | None = None
    """Write a PNG of one env's bodies at a few instants of its episode (a task with bodies)."""
    still_env: int = 0
    """With --still: the env drawn (quadruped: env k plays on the k-th tile of the validation layout)."""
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
def record_episodes(
    env,
    policy: ActorCritic | StandStill,
    path: Path | None,
    bodies: int = 4,
    still: Path | None = None,
    still_env: int = 0,
) -> None:
    """Run one episode per env and write the trajectories (until each env's first episode ends), the scene and,
    for the first ``bodies`` envs of a task with bodies (``sim.protocol.Bodies``), their bodies at every step to
    the Rerun recording ``path``; with ``still``, env ``still_env``'s bodies at a few instants as a PNG."""
    from viz.bodies import BodyAnimation
    from viz.recording import Recording

    rec = Recording(path, "warp-isb-play") if path is not None else None
    scene = env.scene()
    if rec is not None:
        rec.scene(scene)
    obs = env.reset()
    shown = range(min(max(bodies, still_env + 1 if still else 0), env.num_envs))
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
    if still is not None:
        from viz.strobe import write_strobe

        k = still_env
        frames = np.stack(animation.poses)[: int(length[k]), k]  # env k's frames until its episode ended
        write_strobe(still, animation.geometry, frames, scene, title=f"{type(env).__name__}, env {k}")
    if rec is None:
        return
    rec.trajectories("episodes/trajectories", traj)
    if animation is not None:
        animation.write(env.policy_dt)
    rec.close()


def main(argv: list[str] | None = None) -> None:
    """The play CLI: the episodes' figures printed, the recording written where asked, or a one-line error."""
    cfg = cli(PlayConfig, argv)
    try:
        if cfg.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {cfg.episodes}")
        if not 0 <= cfg.still_env < cfg.episodes:
            raise ValueError(f"--still-env must be in [0, episodes = {cfg.episodes}), got {cfg.still_env}")
        device = resolve_device(cfg.device)
        task, train_cfg, policy = load_policy(cfg.run_dir, device)
        quiet_warp(train_cfg.verbose)
        env = task.make_play_env(train_cfg, cfg.episodes, device, cfg.seed)
        if cfg.stand_still:
            policy = StandStill(env.num_actions)
        if cfg.still is not None and not supports(env, Bodies):
            raise ValueError(f"--still draws bodies: the {task.name} env has none (sim.protocol.Bodies)")
    except ValueError as e:
        sys.exit(f"error: {e}")
    metrics = evaluate_first_episodes(env, policy)
    print(" ".join(f"{k.removeprefix('eval/')}={v:.4g}" for k, v in metrics.items()))
    if cfg.rerun is not None or cfg.still is not None:
        bodies = cfg.bodies if cfg.rerun is not None else 0
        record_episodes(env, policy, cfg.rerun, bodies, cfg.still, cfg.still_env)
        for name, written in (("recording", cfg.rerun), ("still", cfg.still)):
            if written is not None:
                print(f"{name}: {written}")


if __name__ == "__main__":
    main()
