"""The ISB wired into short drone training runs (CPU)."""

import numpy as np
import pytest
import torch

from apps.train_drone import DroneTrainConfig, drone_ppo, run_drone
from buffer.isb import BufferConfig, InitialStateBuffer, validate_buffer
from learn.io import read_metrics
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.drone import kernels as K
from sim.drone.env import DroneEnvConfig, DroneRacingEnv

EPISODE_COLS = [K.STEPS, K.PASSED]


def small_buffer(strategy: str, **kw) -> BufferConfig:
    return BufferConfig(
        buffer=strategy,
        isb_size=32,
        num_clusters=8,
        visited_capacity=4000,
        only_nominal_starts=True,
        cl_num_segments=32,
        cl_min_len=8,
        isb_log_every=0,
        **kw,
    )


class CheckedBuffer(InitialStateBuffer):
    """Checks, through the env's own state, which ended episodes were restarted from ISB states."""

    checked_dones = 0
    matched = 0

    def after_env_step(self, env, dones, extras):
        super().after_env_step(env, dones, extras)
        if self.isb.shape[0] == 0 or not bool(dones.any()):
            return
        keep = [c for c in range(env.state_dim) if c not in EPISODE_COLS]
        now = env.capture()[dones][:, keep]
        isb = self.isb[:, keep]
        hit = (now[:, None, :] == isb[None, :, :]).all(-1).any(1)
        assert (env.capture()[dones][hit][:, K.STEPS] == 0).all()  # restarted envs begin a new episode
        assert torch.equal(hit, self.episode_from_isb[dones])
        self.checked_dones += int(dones.sum())
        self.matched += int(hit.sum())


def test_cl_run_restarts_about_p_of_episodes_from_isb(tmp_path):
    env = DroneRacingEnv(DroneEnvConfig(), 32, "circle", "cpu", seed=1)
    ppo = drone_ppo()
    hooks = CheckedBuffer(small_buffer("cl"), env, tmp_path, seed=1, gamma=ppo.gamma, lam=ppo.lam)
    ppo.num_steps_per_env = 50
    runner = OnPolicyRunner(
        env, ppo, RunnerConfig(iterations=12, eval_every=0, progress=False), tmp_path, seed=1, hooks=hooks
    )
    runner.learn()
    assert hooks.checked_dones > 300
    frac = hooks.matched / hooks.checked_dones
    assert abs(frac - 0.8) < 0.07, frac
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert records[0]["buffer/isb_start_fraction"] == 0.0  # no ISB during the first rollout
    weighted = sum(r["buffer/isb_start_fraction"] * r["train/episodes"] for r in records[1:])
    assert abs(weighted / sum(r["train/episodes"] for r in records[1:]) - 0.8) < 0.07
    assert "buffer/cl_loss" in records[-1] and records[-1]["buffer/time_s"] > 0


def test_the_guarded_p_in_force_is_what_the_next_rollout_restarts_with(tmp_path):
    """``--isb-fail-guard``: after every rollout the p in force follows the restarts' failures against the nominal
    ones, and the next rollout restarts that share of its ended episodes from the ISB."""
    env = DroneRacingEnv(DroneEnvConfig(), 32, "circle", "cpu", seed=3)
    ppo = drone_ppo()
    ppo.num_steps_per_env = 50
    hooks = CheckedBuffer(
        small_buffer("random", isb_fail_guard=1.0), env, tmp_path, seed=3, gamma=ppo.gamma, lam=ppo.lam
    )
    runner = OnPolicyRunner(
        env, ppo, RunnerConfig(iterations=12, eval_every=0, progress=False), tmp_path, seed=3, hooks=hooks
    )
    runner.learn()
    records = read_metrics(tmp_path / "metrics.jsonl")
    prob = [r["buffer/isb_prob"] for r in records]  # the p in force for the next rollout
    assert min(prob[1:]) < 0.7 and max(prob) <= 0.8  # restarts crashed more often: the guard cut p
    episodes = [r["train/episodes"] for r in records[1:]]
    expected = sum(p * n for p, n in zip(prob[:-1], episodes, strict=True)) / sum(episodes)
    assert hooks.matched / hooks.checked_dones == pytest.approx(expected, abs=0.07)
    assert all("buffer/falls_per_1k_steps_restarted" in r for r in records[2:])


@pytest.mark.parametrize("strategy", ["random", "obs", "cl", "terminal", "value"])
def test_every_strategy_trains_and_records_where_its_states_lie(tmp_path, strategy):
    ppo = drone_ppo()
    ppo.num_steps_per_env = 40
    cfg = DroneTrainConfig(
        device="cpu",
        num_envs=32,
        iterations=3,
        track="circle",
        out=tmp_path,
        num_eval_envs=4,
        eval_every=0,
        progress=False,
        ppo=ppo,
        isb=small_buffer(strategy),
    )
    cfg.isb.isb_log_every = 1
    run_drone(cfg)
    snap = np.load(tmp_path / "isb" / "iter_000003.npz")
    assert snap["states"].shape == (32, K.STATE_DIM)
    np.testing.assert_array_equal(snap["positions"], snap["states"][:, K.POS : K.POS + 3])
    assert snap["labels"].min() >= 0 and snap["labels"].max() < 8
    if strategy in ("obs", "cl"):
        assert len(set(snap["labels"].tolist())) == 8  # N/K = 4 states per cluster
    assert (snap["positions"][:, 2] > 0).all()  # states of flights, not of crashes below ground


def test_accumulate_mode_grows_the_isb(tmp_path):
    env = DroneRacingEnv(DroneEnvConfig(), 32, "circle", "cpu", seed=2)
    ppo = drone_ppo()
    hooks = InitialStateBuffer(
        small_buffer("random", isb_mode="accumulate", isb_capacity=80),
        env,
        None,
        seed=2,
        gamma=ppo.gamma,
        lam=ppo.lam,
    )
    ppo.num_steps_per_env = 40
    runner = OnPolicyRunner(
        env, ppo, RunnerConfig(iterations=3, eval_every=0, progress=False), tmp_path, hooks=hooks
    )
    runner.learn()
    assert hooks.isb.shape[0] == 80  # 3 x 32 selected, capped at the capacity


@pytest.mark.parametrize(
    "change, message",
    [
        ({"isb_prob": 1.5}, "isb_prob must be in"),
        ({"buffer": "obs", "num_clusters": 512}, "num_clusters"),
        ({"isb_size": 0}, "isb_size"),
    ],
)
def test_bad_buffer_config_is_rejected(change, message):
    with pytest.raises(ValueError, match=message):
        validate_buffer(BufferConfig(**change))


def _cl_run(tmp_path, monkeypatch, static: bool, capture_fails: bool = False):
    """Two iterations of a small CL drone run; ``static``: the projection step through ``buffer.cl_step.CLStep``
    (padded segments; on the CPU its step runs eagerly), ``capture_fails``: its (forced) capture is refused."""
    import buffer.cl_step as cl_step_module
    import buffer.isb as isb_module
    from learn.graph_capture import CaptureFailed

    if static:
        monkeypatch.setattr(InitialStateBuffer, "_static_cl_step", lambda self: self.cl_graph_failed is None)
    if capture_fails:

        def refuse(*args):
            raise CaptureFailed("RuntimeError: capture refused")

        monkeypatch.setattr(cl_step_module, "record_step", refuse)
        monkeypatch.setattr(
            isb_module, "CLStep", lambda isb, seg, capture: cl_step_module.CLStep(isb, seg, True)
        )
    env = DroneRacingEnv(DroneEnvConfig(), 16, "circle", "cpu", seed=3)
    ppo = drone_ppo()
    ppo.num_steps_per_env = 24
    hooks = InitialStateBuffer(small_buffer("cl"), env, tmp_path, seed=3, gamma=ppo.gamma, lam=ppo.lam)
    runner = OnPolicyRunner(
        env, ppo, RunnerConfig(iterations=2, eval_every=0, progress=False), tmp_path, seed=3, hooks=hooks
    )
    runner.learn()
    return hooks, read_metrics(tmp_path / "metrics.jsonl")


def test_static_cl_step_trains_the_projection_as_the_eager_step(tmp_path, monkeypatch):
    """The projection step on segments padded to the rollout's length (what the CUDA graph records) moves the
    projection as the eager step does on unpadded segments: the same segments, the same mined sets, the same
    losses, to float rounding."""
    from buffer.cl_step import padded_length

    eager, eager_recs = _cl_run(tmp_path / "eager", monkeypatch, static=False)
    static, static_recs = _cl_run(tmp_path / "static", monkeypatch, static=True)
    assert (
        static._cl_step is not None and static._cl_step.seg.obs.shape[0] == padded_length(24, None) + 1 == 25
    )
    assert eager._cl_step is None
    untrained = InitialStateBuffer(
        small_buffer("cl"),
        DroneRacingEnv(DroneEnvConfig(), 16, "circle", "cpu"),
        None,
        seed=3,
        gamma=0.99,
        lam=0.95,
    ).projection
    for a, b, before in zip(
        eager.projection.parameters(), static.projection.parameters(), untrained.parameters(), strict=True
    ):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6) and not torch.equal(
            a, before
        )  # 2 x 20 steps moved it
    for r_e, r_s in zip(eager_recs, static_recs, strict=True):
        assert r_s["buffer/cl_loss"] == pytest.approx(r_e["buffer/cl_loss"], rel=1e-4)
    assert padded_length(250, 64) == 64 and padded_length(24, 64) == 24


def test_refused_cl_step_capture_goes_on_eagerly(tmp_path, monkeypatch, capsys):
    """A CL step whose capture is refused leaves a note and the eager step takes over from its state: the same
    projection as an eager run, Adam back in its eager form."""
    eager, _ = _cl_run(tmp_path / "eager", monkeypatch, static=False)
    fell_back, _ = _cl_run(tmp_path / "refused", monkeypatch, static=True, capture_fails=True)
    assert "no CUDA graph of the CL projection step" in capsys.readouterr().out
    assert fell_back.cl_graph_failed == "RuntimeError: capture refused" and fell_back._cl_step is None
    assert all(not g["capturable"] for g in fell_back.proj_optimizer.param_groups)
    for a, b in zip(eager.projection.parameters(), fell_back.projection.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)
