"""The rollout as one CUDA graph (learn.captured_rollout), what the CPU can check of it: a replay runs no Python,
so the rollout must change nothing on the host -- every buffer written in place, no counter kept in Python -- and
the graph is only taken where nothing between the steps needs the host. The GPU benchmark compares the replayed
rollout with the eager one there."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from learn.captured_rollout import (
    PER_ROLLOUT,
    CapturedRollout,
    footprint_changes,
    host_footprint,
    rollout_graph_blocker,
)
from learn.hooks import RunnerHooks
from learn.ppo import PPOConfig
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.drone.env import DroneEnvConfig, DroneRacingEnv

PPO_SMALL = PPOConfig(
    num_steps_per_env=6, num_epochs=1, num_minibatches=2, actor_hidden=(8,), critic_hidden=(8,)
)


@pytest.fixture(scope="module")
def drone_env():
    return DroneRacingEnv(DroneEnvConfig(), 6, "circle", "cpu", seed=0)


def drone_runner(env, tmp_path, **cfg) -> OnPolicyRunner:
    run_cfg = RunnerConfig(iterations=3, eval_every=0, save_every=100, progress=False, **cfg)
    return OnPolicyRunner(env, PPO_SMALL, run_cfg, tmp_path, seed=0)


def assert_rollout_is_static(runner: OnPolicyRunner) -> None:
    """Over two training iterations: the rollout's device work (``collect``, what a graph records) changes nothing
    on the host, and nothing else moves a buffer or swaps an object the recorded rollout would keep using (the
    eager rest of an iteration may count: plain values, NumPy arrays)."""
    runner.open_logs()
    first, within = host_footprint(runner), []
    for _ in range(2):
        before = host_footprint(runner)
        runner.collect()
        within += footprint_changes(before, host_footprint(runner))
        runner.end_rollout()
        runner.finish_iteration({}, 0.0)
    last = host_footprint(runner)
    runner.close_logs()
    assert within == []
    moved = [k for k in footprint_changes(first, last) if first[k][0] not in ("value", "host")]
    assert moved == []
    assert "runner.iteration" in footprint_changes(first, last)  # the iterations did run


def test_drone_rollout_changes_nothing_on_the_host(drone_env, tmp_path):
    runner = drone_runner(drone_env, tmp_path)
    assert_rollout_is_static(runner)
    assert runner.storage.step == 0 and runner.iteration == 2  # the run did move on


def test_footprint_sees_a_rebound_buffer_and_a_python_counter(drone_env, tmp_path):
    """The check itself: a rollout that reassigns the env's observation tensor or counts steps in Python is
    named -- the two ways a replayed rollout would go wrong silently."""
    runner = drone_runner(drone_env, tmp_path)
    before = host_footprint(runner)
    obs = drone_env.obs
    drone_env.obs = obs.clone()
    runner.steps_seen = 1  # a new attribute
    try:
        assert footprint_changes(before, host_footprint(runner)) == ["env.obs", "runner.steps_seen"]
    finally:
        drone_env.obs = obs
    runner.storage.step, runner._roll.t = 3, 3  # the rollout's own counters, reset after every replay
    assert footprint_changes(before, host_footprint(runner)) == ["runner.steps_seen"]
    assert {"storage.step", "rollout.t"} <= PER_ROLLOUT


def test_graph_only_where_nothing_between_steps_needs_the_host(drone_env, tmp_path):
    """CUDA, one process, a graph-safe env, hooks without per-step work; each refusal names its reason."""
    cuda = {"device": "cuda:0", "env": drone_env, "hooks": RunnerHooks()}
    assert rollout_graph_blocker(SimpleNamespace(**cuda)) is None
    assert "needs CUDA" in rollout_graph_blocker(SimpleNamespace(**{**cuda, "device": "cpu"}))
    eager_env = SimpleNamespace(graph_safe_step=False)
    assert "graph-safe step" in rollout_graph_blocker(SimpleNamespace(**{**cuda, "env": eager_env}))

    class StateHooks(RunnerHooks):
        needs_states = True

    class StepHooks(RunnerHooks):
        def after_env_step(self, env, dones): ...

    for hooks in (StateHooks(), StepHooks()):
        assert "between env steps" in rollout_graph_blocker(SimpleNamespace(**{**cuda, "hooks": hooks}))
    with pytest.raises(ValueError, match="needs CUDA"):
        CapturedRollout(drone_runner(drone_env, tmp_path))


def test_rollout_graph_flag_on_the_cpu_trains_eagerly_and_says_so(drone_env, tmp_path, capsys):
    import learn.captured_rollout as cr

    cr._noted.clear()
    runner = drone_runner(drone_env, tmp_path, rollout_graph=True)
    assert runner.captured_rollout is None
    assert "the rollout graph needs CUDA" in capsys.readouterr().out
    assert runner.learn()["iteration"] == 3
