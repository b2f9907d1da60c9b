"""Evaluation from the nominal start: run the mean action until every env has ended its first episode."""

from __future__ import annotations

import time

import torch

from sim.protocol import EvalGroups, Stateful, VecEnv, supports

CHECK_EVERY = 8
"""Steps between two reads of "has every env ended?" (a host sync each); the steps past the last end change
nothing, their rewards and ends are masked."""


@torch.no_grad()
def evaluate_first_episodes(env: VecEnv, policy, check_every: int = CHECK_EVERY) -> dict[str, float]:
    """Reset ``env`` to its nominal start and roll the deterministic policy (``policy.act_inference``) for one
    episode per env.

    Returns the mean episode return and length, plus the means of the task's ``env.episode_metrics`` (e.g.
    success rate; lap time is averaged over successful episodes only, NaN when there are none). A task with
    ``env.eval_groups()`` (name -> env mask) also gets ``eval/return_<name>``: the mean return over those envs."""
    return evaluate_blocks(env, policy, 1, check_every=check_every)[0]


@torch.no_grad()
def evaluate_blocks(
    env: VecEnv, policy, blocks: int, start: dict | None = None, check_every: int = CHECK_EVERY
) -> list[dict[str, float]]:
    """``evaluate_first_episodes`` for ``blocks`` equal blocks of envs at once, one summary per block: the runs
    of a pack (``learn.pack``) evaluate on one batched env with their stacked policy, block k being run k's
    validation envs. With ``start`` (a ``Stateful`` env's ``state_dict()``, taken once) the env is first put
    back to that state -- its random streams and clocks included -- so every evaluation sees the same validation
    episodes, whatever the env did before: a run's evaluations then do not depend on earlier ones (nor on a
    resume, nor on the steps a batched evaluation runs past the end of a block's episodes)."""
    if env.num_envs % blocks:
        raise ValueError(f"{env.num_envs} evaluation envs do not split into {blocks} blocks")
    if start is not None:
        env.load_state_dict(start)
    obs = env.reset()
    n = env.num_envs
    finished = torch.zeros(n, dtype=torch.bool, device=env.device)
    returns = torch.zeros(n, device=env.device)
    lengths = torch.zeros(n, device=env.device)
    outcome = torch.zeros(n, dtype=torch.int32, device=env.device)
    steps = torch.zeros(n, dtype=torch.int32, device=env.device)
    for step in range(1, env.max_episode_length + 2):
        obs, rew, dones, extras = env.step(policy.act_inference(obs))
        active = ~finished
        returns += rew * active
        lengths += active.float()
        newly = dones & active
        outcome = torch.where(newly, extras["episode"]["outcome"], outcome)
        steps = torch.where(newly, extras["episode"]["steps"], steps)
        finished |= dones
        if step % check_every == 0 and bool(finished.all()):
            break
    metrics = env.episode_metrics(outcome, steps)
    groups = env.eval_groups() if supports(env, EvalGroups) else {}
    lap = metrics.get("lap_time")
    size = n // blocks
    summaries = []
    for k in range(blocks):
        sl = slice(k * size, (k + 1) * size)
        success = metrics["success"][sl]
        out = {
            "eval/return": returns[sl].mean().item(),
            "eval/episode_length": lengths[sl].mean().item(),
            "eval/success_rate": success.float().mean().item(),
        }
        for name, group in groups.items():
            if bool(group[sl].any()):
                out[f"eval/return_{name}"] = returns[sl][group[sl]].mean().item()
        if lap is not None:
            out["eval/lap_time"] = lap[sl][success].mean().item() if bool(success.any()) else float("nan")
        summaries.append(out)
    env.reset()
    return summaries


class Validation:
    """A run's (or a pack's runs') evaluation envs, ``blocks`` equal blocks of them, and the state they were built
    in: every call evaluates ``policy`` from that state (``evaluate_blocks``), one summary per block, each with
    the call's duration as ``time/eval_s``."""

    def __init__(self, env: VecEnv, blocks: int = 1):
        if env.num_envs % blocks:
            raise ValueError(f"{env.num_envs} evaluation envs do not split into {blocks} blocks")
        self.env, self.blocks = env, blocks
        self.start = env.state_dict() if supports(env, Stateful) else None

    def __call__(self, policy) -> list[dict[str, float]]:
        t0 = time.perf_counter()
        summaries = evaluate_blocks(self.env, policy, self.blocks, self.start)
        seconds = time.perf_counter() - t0
        return [{**summary, "time/eval_s": seconds} for summary in summaries]
