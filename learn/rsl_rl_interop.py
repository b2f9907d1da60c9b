"""Use our envs with rsl-rl-lib (>= 5): an adapter to its ``VecEnv`` and a train config mirroring our PPOConfig.

    from learn.rsl_rl_interop import RslRlVecEnv, rsl_rl_train_cfg
    from rsl_rl.runners import OnPolicyRunner
    runner = OnPolicyRunner(RslRlVecEnv(env), rsl_rl_train_cfg(ppo_cfg), log_dir=None, device=env.device)
    runner.learn(100)

Observations go out as a TensorDict with one group, "policy"; ``extras["time_outs"]`` carries the time-outs that
rsl_rl bootstraps, and ``extras["log"]`` the task's episode metrics.
"""

from __future__ import annotations

import torch
from rsl_rl.env import VecEnv as RslVecEnv
from tensordict import TensorDict

from learn.ppo import PPOConfig
from sim.protocol import EpisodeMetrics, VecEnv, supports


class RslRlVecEnv(RslVecEnv):
    """Wraps any ``sim.protocol.VecEnv``; returned tensors are copies (our envs reuse their output buffers)."""

    def __init__(self, env: VecEnv):
        self.env = env
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = env.device
        self.cfg = {}
        self.episode_length_buf = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)

    def _obs(self, obs: torch.Tensor) -> TensorDict:
        return TensorDict({"policy": obs.clone()}, batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._obs(self.env.get_observations())

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        obs, rewards, dones, extras = self.env.step(actions)
        self.episode_length_buf += 1
        self.episode_length_buf[dones] = 0
        log = {}
        if "episode" in extras and bool(dones.any()) and supports(self.env, EpisodeMetrics):
            ep = extras["episode"]
            m = self.env.episode_metrics(ep["outcome"][dones], ep["steps"][dones])
            log["/episode/success_rate"] = m["success"].float().mean()
        out = {"time_outs": extras["time_outs"].clone(), "log": log}
        return self._obs(obs), rewards.clone(), dones.to(torch.long), out


def rsl_rl_train_cfg(cfg: PPOConfig) -> dict:
    """rsl-rl-lib's train_cfg dict with the same hyper-parameters and networks as our PPOConfig."""
    return {
        "num_steps_per_env": cfg.num_steps_per_env,
        "save_interval": 10**9,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": cfg.num_epochs,
            "num_mini_batches": cfg.num_minibatches,
            "clip_param": cfg.clip,
            "gamma": cfg.gamma,
            "lam": cfg.lam,
            "value_loss_coef": cfg.value_loss_coef,
            "entropy_coef": cfg.entropy_coef,
            "learning_rate": cfg.learning_rate,
            "max_grad_norm": cfg.max_grad_norm,
            "use_clipped_value_loss": cfg.use_clipped_value_loss,
            "schedule": cfg.schedule,
            "desired_kl": cfg.desired_kl,
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(cfg.actor_hidden),
            "activation": cfg.activation,
            "obs_normalization": cfg.normalize_obs,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": cfg.init_std},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": list(cfg.critic_hidden),
            "activation": cfg.activation,
            "obs_normalization": cfg.normalize_obs,
        },
    }
