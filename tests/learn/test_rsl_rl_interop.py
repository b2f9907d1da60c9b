"""rsl-rl-lib's OnPolicyRunner trains our drone env through the VecEnv adapter."""

import contextlib
import io

import pytest
import torch

from apps.bench.ppo import EpisodeReturns
from apps.train_drone import drone_ppo
from learn.rsl_rl_interop import RslRlVecEnv, rsl_rl_train_cfg
from sim.drone.env import DroneEnvConfig, DroneRacingEnv


def test_adapter_follows_rsl_rl_contract():
    env = DroneRacingEnv(DroneEnvConfig(), 8, "circle", "cpu", seed=0)
    vec = RslRlVecEnv(env)
    obs = vec.get_observations()
    assert obs["policy"].shape == (8, 18) and obs.batch_size == torch.Size([8])
    assert obs["policy"].data_ptr() != env.obs.data_ptr()  # a copy: the env reuses its buffer
    states = env.capture()
    states[:, 24] = env.max_episode_length - 1  # every env times out at the next step
    env.restore(states, torch.ones(8, dtype=torch.bool))
    _, rew, dones, extras = vec.step(torch.zeros(8, 4))
    assert dones.dtype == torch.long and bool(dones.all())
    assert bool(extras["time_outs"].all()) and rew.shape == (8,)
    assert (vec.episode_length_buf == 0).all()


@pytest.mark.slow  # rsl-rl-lib's runner trains a few iterations
def test_rsl_rl_runner_trains_our_env():
    from rsl_rl.runners import OnPolicyRunner

    torch.manual_seed(0)
    env = DroneRacingEnv(DroneEnvConfig(), 64, "circle", "cpu", seed=0)
    returns = EpisodeReturns(env)
    ppo = drone_ppo()
    ppo.num_steps_per_env = 100
    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(RslRlVecEnv(env), rsl_rl_train_cfg(ppo), log_dir=None, device="cpu")
        before = [p.detach().clone() for p in runner.alg.actor.parameters()]
        curve = []
        for _ in range(12):
            runner.learn(1)
            curve.append(returns.pop_mean())
    after = list(runner.alg.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert sum(curve[-3:]) / 3 > sum(curve[:3]) / 3 + 1.0, curve  # deterministic on CPU (fixed seeds)
