"""torch.distributed training on the CPU with gloo and 2 processes."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from learn.io import read_metrics

pytestmark = pytest.mark.slow  # torchrun processes

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _join(rank: int, world: int, port: int):
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        WORLD_SIZE=str(world),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
    )
    sys.path.insert(0, str(ROOT))
    from learn.distributed import init_from_env

    return init_from_env("cpu")


def synthetic_storage(num_envs: int, env_slice: slice):
    """A fixed rollout of 2E envs (same numbers in every process); this process keeps ``env_slice``."""
    from learn.storage import RolloutStorage

    g = torch.Generator().manual_seed(123)
    T, O, A, N = 6, 5, 2, 2 * num_envs
    full = {
        "obs": torch.randn(T, N, O, generator=g),
        "actions": torch.randn(T, N, A, generator=g),
        "rewards": torch.randn(T, N, generator=g),
        "dones": torch.rand(T, N, generator=g) < 0.2,
        "values": torch.randn(T, N, generator=g),
        "log_probs": torch.randn(T, N, generator=g) - 2.0,
        "mu": torch.randn(T, N, A, generator=g) * 0.1,
        "last": torch.randn(N, generator=g),
    }
    n = env_slice.stop - env_slice.start
    s = RolloutStorage(T, n, O, A, "cpu")
    fields = ("obs", "actions", "rewards", "dones", "values", "log_probs", "mu")
    for t in range(T):
        obs, actions, rewards, dones, values, log_probs, mu = (full[k][t, env_slice] for k in fields)
        no_time_outs, sigma = torch.zeros(n, dtype=torch.bool), torch.ones(n, A)
        s.add(obs, actions, rewards, dones, no_time_outs, values, log_probs, mu, sigma)
    s.compute_returns(full["last"][env_slice], 0.99, 0.95)
    return s


def one_update(world_slice: slice, num_envs: int) -> dict:
    from learn.ppo import PPO, PPOConfig, build_policy

    cfg = PPOConfig(num_epochs=2, num_minibatches=1, actor_hidden=(16,), critic_hidden=(16,))
    torch.manual_seed(0)
    policy = build_policy(5, 2, cfg)
    ppo = PPO(policy, cfg, torch.Generator().manual_seed(0))
    ppo.update(synthetic_storage(num_envs, world_slice))
    return {"params": {k: v.clone() for k, v in policy.state_dict().items()}, "lr": ppo.learning_rate}


def _first_update_worker(rank: int, world: int, port: int, out: str):
    _join(rank, world, port)
    e = 4
    res = one_update(slice(rank * e, (rank + 1) * e), e)
    from learn.distributed import shutdown

    shutdown()  # and the process leaves the group before it exits (gloo's threads could abort it at exit)
    res["left_group"] = not torch.distributed.is_initialized()
    torch.save(res, Path(out) / f"rank{rank}.pt")


def test_two_processes_match_one_process_with_twice_the_envs(tmp_path):
    """Per-rank minibatches of E envs with averaged gradients, global advantage normalisation and averaged KL give
    the same update as one process with 2E envs (one minibatch, equal shares)."""
    mp.spawn(_first_update_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    single = one_update(slice(0, 8), 4)
    for k in single["params"]:
        assert torch.equal(r0["params"][k], r1["params"][k]), k  # identical across ranks
        torch.testing.assert_close(r0["params"][k], single["params"][k], atol=2e-6, rtol=1e-5)
    assert r0["lr"] == single["lr"]
    assert r0["left_group"] and r1["left_group"]
    torch.manual_seed(0)
    from learn.ppo import PPOConfig, build_policy

    before = build_policy(5, 2, PPOConfig(actor_hidden=(16,), critic_hidden=(16,))).state_dict()
    assert not torch.equal(
        before["actor.0.weight"], single["params"]["actor.0.weight"]
    )  # the update did move


def test_training_keeps_parameters_identical_across_ranks(tmp_path):
    """Two ranks train with their own envs; afterwards policy and CL projection agree bit for bit."""
    port = free_port()
    mp.spawn(_train_parameters_worker, args=(2, port, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "params0.pt", weights_only=True)
    b = torch.load(tmp_path / "params1.pt", weights_only=True)
    for name in ("policy", "projection"):
        for k in a[name]:
            assert torch.equal(a[name][k], b[name][k]), (name, k)
    assert not torch.equal(a["states"], b["states"])  # but the ranks simulated different envs
    records = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [r["iteration"] for r in records] == [1, 2, 3]
    assert records[-1]["env_steps"] == 3 * 20 * 8 * 2  # samples of both ranks


def _train_parameters_worker(rank: int, world: int, port: int, out: str):
    _join(rank, world, port)
    from apps.train_drone import drone_ppo
    from buffer.isb import BufferConfig, InitialStateBuffer
    from learn.runner import OnPolicyRunner, RunnerConfig
    from sim.drone.env import DroneEnvConfig, DroneRacingEnv

    ppo = drone_ppo()
    ppo.num_steps_per_env = 20
    env = DroneRacingEnv(DroneEnvConfig(), 8, "circle", "cpu", seed=1000 * rank)
    isb = BufferConfig(
        buffer="cl",
        isb_size=16,
        num_clusters=4,
        visited_capacity=1000,
        only_nominal_starts=True,
        cl_num_segments=16,
        cl_min_len=4,
        isb_log_every=0,
    )
    torch.manual_seed(rank)  # different global RNG per rank: the broadcast must make the nets agree
    hooks = InitialStateBuffer(isb, env, None, seed=1000 * rank, gamma=ppo.gamma, lam=ppo.lam)
    runner = OnPolicyRunner(
        env,
        ppo,
        RunnerConfig(iterations=3, eval_every=0, progress=False),
        Path(out) / "run",
        seed=rank,
        hooks=hooks,
    )
    runner.learn()
    torch.save(
        {
            "policy": runner.policy.state_dict(),
            "projection": hooks.projection.state_dict(),
            "states": env.capture(),
        },
        Path(out) / f"params{rank}.pt",
    )
    from learn.distributed import shutdown

    shutdown()


def test_torchrun_launches_the_train_app(tmp_path):
    out = tmp_path / "tr"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    torchrun = ["-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(free_port())]
    run = ["--device", "cpu", "--track", "circle", "--num-envs", "8", "--ppo.num-steps-per-env", "20"]
    schedule = ["--iterations", "2", "--eval-every", "2", "--num-eval-envs", "4", "--no-progress"]
    cmd = [sys.executable, *torchrun, "-m", "apps.train_drone", *run, *schedule, "--out", str(out)]
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    records = read_metrics(out / "metrics.jsonl")
    assert [r["iteration"] for r in records] == [1, 2]  # rank 0 alone writes
    assert records[-1]["env_steps"] == 2 * 20 * 8 * 2
    assert "eval/success_rate" in records[-1] and (out / "checkpoint.pt").exists()


def test_all_mean_stays_on_the_tensors_device():
    """The KL of the adaptive learning rate is averaged where it lives: a host copy would sync a GPU per minibatch
    and mix devices (it broke the update on CUDA once); the meta device stands in for a GPU here."""
    from learn.distributed import all_mean

    out = all_mean(torch.ones((), device="meta"))
    assert out.device.type == "meta" and out.dtype == torch.float64
    assert all_mean(torch.tensor(0.25)).item() == 0.25
