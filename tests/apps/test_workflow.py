"""The user's workflow: config reload, exact resume, corrupt checkpoints, non-finite states, SIGKILL + resume,
SIGTERM's clean stop."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from apps.train_drone import DroneTrainConfig, drone_ppo, run_drone
from buffer.isb import BufferConfig
from learn.config import load_config, parse_cli, to_dict
from learn.io import load_checkpoint, read_metrics
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.drone import kernels as K
from sim.drone.env import DroneEnvConfig, DroneRacingEnv

ROOT = Path(__file__).resolve().parents[2]
TRAIN = [sys.executable, "-m", "apps.train_drone", "--device", "cpu", "--track", "circle", "--num-envs", "16"]


def tiny(out: Path, iterations: int, buffer: str = "cl", **kw) -> DroneTrainConfig:
    ppo = drone_ppo()
    ppo.num_steps_per_env = 30
    isb = BufferConfig(
        buffer=buffer,
        isb_size=16,
        num_clusters=4,
        visited_capacity=2000,
        only_nominal_starts=True,
        cl_num_segments=16,
        cl_min_len=4,
        isb_log_every=0,
    )
    return DroneTrainConfig(
        device="cpu",
        num_envs=16,
        iterations=iterations,
        track="circle",
        out=out,
        eval_every=0,
        save_every=2,
        progress=False,
        ppo=ppo,
        isb=isb,
        **kw,
    )


def test_config_round_trip_and_cli_overrides(tmp_path):
    cfg = tiny(tmp_path / "a", 3)
    run_drone(cfg)
    saved = load_config(DroneTrainConfig, tmp_path / "a" / "config.json")
    assert saved == cfg
    again = parse_cli(DroneTrainConfig, ["--config", str(tmp_path / "a" / "config.json"), "--seed", "5"])
    assert again.seed == 5 and again.ppo.num_steps_per_env == 30 and again.isb.buffer == "cl"
    assert again.ppo.actor_hidden == cfg.ppo.actor_hidden  # tuples survive JSON


def test_resume_continues_bit_for_bit(tmp_path):
    straight, half = tiny(tmp_path / "straight", 4), tiny(tmp_path / "halves", 2)
    for cfg in (straight, half):
        cfg.ppo.schedule = "adaptive"  # a learning rate that moves, for the resume to restore
    run_drone(straight)
    run_drone(half)
    lr_at_2 = load_checkpoint(tmp_path / "halves" / "checkpoint.pt")["learning_rate"]
    resumed = parse_cli(DroneTrainConfig, ["--resume", str(tmp_path / "halves"), "--iterations", "4"])
    assert resumed.out == tmp_path / "halves" and resumed.iterations == 4
    run_drone(resumed)
    a = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "halves" / "checkpoint.pt")
    assert a["iteration"] == b["iteration"] == 4
    for k in a["policy"]:
        assert torch.equal(a["policy"][k], b["policy"][k]), k
    for k in a["hooks"]["projection"]:
        assert torch.equal(a["hooks"]["projection"][k], b["hooks"]["projection"][k]), k
    assert torch.equal(a["hooks"]["isb"], b["hooks"]["isb"])
    assert a["learning_rate"] == b["learning_rate"]
    assert lr_at_2 != drone_ppo().learning_rate  # the adaptive schedule moved it: resume restored that value
    iters = [r["iteration"] for r in read_metrics(tmp_path / "halves" / "metrics.jsonl")]
    assert iters == [1, 2, 3, 4]


def test_corrupt_checkpoint_is_reported_and_the_previous_one_used(tmp_path, capsys):
    run_drone(tiny(tmp_path / "r", 4))  # checkpoints at 2 (-> prev) and 4
    ck = tmp_path / "r" / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:1000])  # truncated
    with pytest.raises(ValueError, match="is unreadable"):
        load_checkpoint(ck)
    run_drone(parse_cli(DroneTrainConfig, ["--resume", str(tmp_path / "r"), "--iterations", "5"]))
    out = capsys.readouterr().out
    assert "trying the previous checkpoint" in out and "at iteration 2" in out
    assert [r["iteration"] for r in read_metrics(tmp_path / "r" / "metrics.jsonl")] == [1, 2, 3, 4, 5]


def test_non_finite_state_is_reset_counted_and_kept_from_the_update(tmp_path):
    env = DroneRacingEnv(DroneEnvConfig(), 8, "circle", "cpu", seed=0)
    ppo = drone_ppo()
    ppo.num_steps_per_env = 20
    runner = OnPolicyRunner(env, ppo, RunnerConfig(iterations=1, eval_every=0, progress=False), tmp_path)
    states = env.capture()
    states[0, K.VEL] = float("nan")
    mask = torch.zeros(8, dtype=torch.bool)
    mask[0] = True
    env.restore(states, mask)  # inject through the scatter kernel
    assert not torch.isfinite(env.obs[0]).all()
    stats = runner.rollout()
    assert stats["train/nonfinite_resets"] == 1.0
    s = runner.storage
    for t in (s.observations, s.actions, s.rewards, s.values, s.returns, s.advantages, s.log_probs):
        assert torch.isfinite(t).all()
    assert torch.isfinite(env.states).all()
    runner.ppo.update(runner.storage)  # runs: the loss is finite


def _resume(out, env: dict) -> subprocess.CompletedProcess:
    """``apps.train_drone --resume out`` in a process of its own, its output captured."""
    cmd = [sys.executable, "-m", "apps.train_drone", "--resume", str(out)]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow  # a training process killed and resumed
def test_sigkill_then_resume_loses_at_most_one_interval(tmp_path):
    out = tmp_path / "killed"
    run = ["--ppo.num-steps-per-env", "30", "--iterations", "12", "--save-every", "3", "--eval-every", "0"]
    args = [*TRAIN, *run, "--no-progress", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline:
        if len(read_metrics(out / "metrics.jsonl")) >= 7:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = read_metrics(out / "metrics.jsonl")
    assert 7 <= len(done) < 12
    ck = load_checkpoint(out / "checkpoint.pt")
    assert len(done) - ck["iteration"] <= 3  # at most one checkpoint interval lost
    res = _resume(out, env)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in lines] == list(range(1, 13))


@pytest.mark.slow  # a training process stopped and resumed
def test_sigterm_stops_after_the_iteration_with_a_checkpoint_and_the_resume_repeats_nothing(tmp_path):
    """SIGTERM (a grid's time limit, a preemption) mid-run: the run ends the iteration in progress, checkpoints it
    although no periodic checkpoint is due, and exits 143; the resume then continues from the last logged
    iteration, repeating none."""
    out = tmp_path / "stopped"
    run = ["--ppo.num-steps-per-env", "30", "--iterations", "12", "--save-every", "100", "--eval-every", "0"]
    args = [*TRAIN, *run, "--no-progress", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.time() + 240
    while time.time() < deadline and len(read_metrics(out / "metrics.jsonl")) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    log = proc.communicate(timeout=120)[0]
    assert proc.returncode == 143, log[-2000:]
    done = read_metrics(out / "metrics.jsonl")
    assert 3 <= len(done) < 12
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == len(done)  # no periodic one was due
    assert f"stopped by SIGTERM after iteration {len(done)}" in log
    res = _resume(out, env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert [r["iteration"] for r in read_metrics(out / "metrics.jsonl")] == list(range(1, 13))


def test_the_stop_handler_absorbs_repeated_sigterms_and_is_removed_after_the_loop():
    from learn.stop import stop_on_sigterm

    before = signal.getsignal(signal.SIGTERM)
    with stop_on_sigterm() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested
        os.kill(
            os.getpid(), signal.SIGTERM
        )  # a second one (timeout's, then the grid's) stops no less cleanly
    assert signal.getsignal(signal.SIGTERM) == before
    with stop_on_sigterm(enabled=False) as off:
        assert signal.getsignal(signal.SIGTERM) == before and not off.requested


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    cfg = tiny(tmp_path / "fresh", 2)
    cfg.out.mkdir(parents=True)
    (cfg.out / "config.json").write_text(json.dumps({"seed": 1}))
    with pytest.raises(SystemExit, match="no checkpoint to resume from"):
        from apps.train_drone import main

        main(["--resume", str(cfg.out)])


class TermEnv:
    """Two envs with fixed per-step reward terms (a, b): env 0 ends every 2 steps, env 1 every 4; dt 0.5 s."""

    num_envs, num_obs, num_actions, state_dim, device, policy_dt = 2, 3, 1, 0, "cpu", 0.5
    max_episode_length = 4
    reward_term_names = ("a", "b")

    def __init__(self):
        self.t = 0
        self.reward_terms = torch.tensor([[1.0, -2.0], [3.0, 0.0]])

    def get_observations(self) -> torch.Tensor:
        return torch.zeros(2, 3)

    def step(self, actions):
        self.t += 1
        dones = torch.tensor([self.t % 2 == 0, self.t % 4 == 0])
        return (
            self.get_observations(),
            self.reward_terms.sum(1),
            dones,
            {"time_outs": torch.zeros(2, dtype=torch.bool)},
        )


def test_reward_terms_are_logged_per_second_of_finished_episodes(tmp_path):
    """legged_gym's per-term episode log: env 0 finishes two 1-s episodes (a 2/s, b -4/s), env 1 one 2-s
    episode (a 6/s, b 0/s) -> means over the three episodes."""
    ppo = drone_ppo()
    ppo.num_steps_per_env = 4
    runner = OnPolicyRunner(
        TermEnv(), ppo, RunnerConfig(iterations=1, eval_every=0, progress=False), tmp_path
    )
    stats = runner.rollout()
    assert stats["train/episodes"] == 3
    assert stats["rew/a"] == pytest.approx(10 / 3)
    assert stats["rew/b"] == pytest.approx(-8 / 3)
    assert stats["train/episode_return"] == pytest.approx((-2 - 2 + 12) / 3)


def test_warp_is_quiet_unless_verbose(tmp_path, capsys):
    """Warp's banner and per-module lines only with --verbose; a cold kernel cache gets one line instead."""
    import warp as wp

    from apps.common import quiet_warp

    level, cache = wp.config.log_level, wp.config.kernel_cache_dir
    try:
        wp.config.kernel_cache_dir = str(tmp_path)  # holds none of the project's modules
        quiet_warp(False)
        assert wp.config.log_level == wp.LOG_WARNING
        assert "compiling the Warp kernels" in capsys.readouterr().out
        quiet_warp(True)
        assert wp.config.log_level == wp.LOG_INFO and "compiling" not in capsys.readouterr().out
    finally:
        wp.config.log_level, wp.config.kernel_cache_dir = level, cache


def test_a_config_saved_before_tanh_actions_loads_with_clipped_actions():
    """The first Split-S grid (docs/data/grid_drone_h200 until 2026-12-25; its none_s0 config is in tests/data)
    was saved before ``env.actions`` existed: it loads with the clipped actions it trained with, and with the PPO
    it saved, not today's defaults; a new config keeps tanh."""
    old = load_config(DroneTrainConfig, ROOT / "tests/data/drone_config_2026-12-14.json")
    assert old.env.actions == "clip"
    assert old.ppo.schedule == "adaptive" and old.ppo.actor_hidden == (128, 128)
    assert DroneTrainConfig().env.actions == "tanh" and DroneTrainConfig().ppo.schedule == "fixed"
    assert "SAVED_BEFORE" not in to_dict(DroneTrainConfig())["env"]  # a class value, not a saved field
