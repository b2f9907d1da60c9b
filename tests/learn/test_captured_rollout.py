"""The rollout as one CUDA graph (learn.captured_rollout), what the CPU can check of it: a replay runs no Python,
so the rollout must change nothing on the host -- every buffer written in place, no counter kept in Python -- and
the graph is only taken where nothing between the steps needs the host. The GPU benchmark compares the replayed
rollout with the eager one there."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from buffer.isb import BufferConfig, InitialStateBuffer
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


def drone_runner(env, tmp_path, hooks=None, ppo=PPO_SMALL, **cfg) -> OnPolicyRunner:
    run_cfg = RunnerConfig(iterations=3, eval_every=0, save_every=100, progress=False, **cfg)
    return OnPolicyRunner(env, ppo, run_cfg, tmp_path, seed=0, hooks=hooks)


def small_isb(env, buffer: str = "random") -> InitialStateBuffer:
    cfg = BufferConfig(
        buffer=buffer,
        isb_size=4,
        num_clusters=2,
        visited_capacity=500,
        min_steps_since_start=0,
        only_nominal_starts=False,
        isb_prob=1.0,
        isb_log_every=0,
    )
    return InitialStateBuffer(cfg, env, gamma=PPO_SMALL.gamma, lam=PPO_SMALL.lam)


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
    moved = [k for k in footprint_changes(first, last) if first.get(k, ("new",))[0] not in ("value", "host")]
    assert [k for k in moved if not k.startswith("hooks.")] == []  # the hooks' inputs: their graph_key
    assert "runner.iteration" in footprint_changes(first, last)  # the iterations did run


def test_drone_rollout_changes_nothing_on_the_host(drone_env, tmp_path):
    runner = drone_runner(drone_env, tmp_path)
    assert_rollout_is_static(runner)
    assert runner.storage.step == 0 and runner.iteration == 2  # the run did move on


def test_isb_rollout_changes_nothing_on_the_host_and_keys_its_isb(drone_env, tmp_path):
    """With the ISB's restarts in the rollout: still nothing on the host; the graph key moves once, when the first
    selection gives the ISB its size, and not at the next selection (same tensor, written in place)."""
    isb = small_isb(drone_env)
    ppo = PPOConfig(**{**vars(PPO_SMALL), "num_steps_per_env": 60})  # long enough for episodes to end
    runner = drone_runner(drone_env, tmp_path, hooks=isb, ppo=ppo)
    keys, restart_states = [isb.graph_key()], []
    runner.open_logs()
    for _ in range(3):
        before = host_footprint(runner)
        runner.collect()
        assert footprint_changes(before, host_footprint(runner)) == []
        runner.finish_iteration(runner.end_rollout(), 0.0)
        keys.append(isb.graph_key())
        restart_states.append(isb.restarts.states.data_ptr())  # what a replay gathers restarts from
    runner.close_logs()
    assert keys[0][0] is False and keys[1][0] is True and keys[1] == keys[2] == keys[3]
    assert restart_states[0] == restart_states[1] == restart_states[2]  # in place while the key stays
    assert isb.isb.shape[0] == 4 and isb._last_rollout[1] > 0  # it restarted envs
    assert isb.graph_generators() == [isb.device_generator]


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
    runner.storage.step, runner.tally.t = 3, 3  # the rollout's own counters, reset after every replay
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
        def after_env_step(self, env, dones, extras): ...

    for hooks in (StateHooks(), StepHooks()):
        assert "between env steps" in rollout_graph_blocker(SimpleNamespace(**{**cuda, "hooks": hooks}))
    isb = InitialStateBuffer(BufferConfig(buffer="random"), drone_env, gamma=0.99, lam=0.95)
    assert rollout_graph_blocker(SimpleNamespace(**{**cuda, "hooks": isb})) is None

    class CheckingBuffer(InitialStateBuffer):
        def after_env_step(self, env, dones, extras):
            super().after_env_step(env, dones, extras)

    checking = CheckingBuffer(BufferConfig(buffer="random"), drone_env, gamma=0.99, lam=0.95)
    assert "between env steps" in rollout_graph_blocker(SimpleNamespace(**{**cuda, "hooks": checking}))
    with pytest.raises(ValueError, match="needs CUDA"):
        CapturedRollout(drone_runner(drone_env, tmp_path))


def test_rollout_graph_flag_on_the_cpu_trains_eagerly_and_says_so(drone_env, tmp_path, capsys):
    import learn.captured_rollout as cr

    cr._noted.clear()
    runner = drone_runner(drone_env, tmp_path, rollout_graph=True)
    assert runner.captured_rollout is None
    assert "the rollout graph needs CUDA" in capsys.readouterr().out
    assert runner.learn()["iteration"] == 3


class ReplayingCapture:
    """Stands in for the CUDA capture on the CPU: the 'graph' runs the runner's collect when replayed, and counts
    the captures; ``refuse`` makes the next replay fail as a driver would."""

    def __init__(self, monkeypatch):
        self.captures, self.refuse = [], False
        stand_in = self

        class Graph:
            def replay(self):
                if stand_in.refuse:
                    raise RuntimeError("graph launch refused")
                self.runner.collect()

        def capture(captured):
            graph = Graph()
            graph.runner = captured.owner
            captured.graph = graph
            self.captures.append(captured.rollouts)

        monkeypatch.setattr(CapturedRollout, "_capture", capture)
        monkeypatch.setattr("learn.captured_rollout.rollout_graph_blocker", lambda runner: None)


def test_capture_after_an_eager_rollout_again_when_the_key_moves_and_eager_after_a_refused_replay(
    drone_env, tmp_path, monkeypatch
):
    """The schedule of captures: the ISB's first selection (after rollout 0) moves the hooks' key, so rollout 1
    runs eagerly too and rollout 2 is recorded; later selections write the ISB in place and the graph replays;
    a moved key drops the graph, one eager rollout, then a new capture; a refused replay ends the graph."""
    stand_in = ReplayingCapture(monkeypatch)
    isb = small_isb(drone_env)
    runner = drone_runner(drone_env, tmp_path, hooks=isb, rollout_graph=True)
    captured = runner.captured_rollout

    def train_to(iteration: int) -> None:
        runner.cfg.iterations = iteration
        runner.learn()

    train_to(3)
    assert stand_in.captures == [2] and captured.recaptures == 0 and runner.storage.step == 0
    train_to(5)  # rollouts 3 and 4 replayed
    assert stand_in.captures == [2] and captured.key == isb.graph_key()
    captured.key = ("an ISB of another size",)
    train_to(7)  # rollout 5 eager, rollout 6 recorded again
    assert stand_in.captures == [2, 6] and captured.recaptures == 1
    stand_in.refuse = True
    train_to(8)
    assert "graph launch refused" in captured.failed and captured.graph is None
    assert runner.iteration == 8 and stand_in.captures == [2, 6]  # the refused rollout ran eagerly


@pytest.mark.parametrize("syncs_per_check", [[], [1], [1, 1]])
def test_the_first_rollout_warms_up_unchecked_then_a_checked_one_decides(
    drone_env, tmp_path, monkeypatch, syncs_per_check
):
    """Without an ISB the hooks' key never moves: rollout 0 warms up (a one-time host sync there, as the first
    drone rollout on an H200 had, must not cost the run its graph), rollout 1 is counted and rollout 2 recorded;
    a host sync in the counted rollout has the next one counted too (a one-time sync costs one eager rollout),
    and syncs in both keep every later rollout eager."""
    stand_in = ReplayingCapture(monkeypatch)
    counted = []

    def host_sync_sites(fn):
        fn()
        counted.append(runner.captured_rollout.rollouts)
        n = syncs_per_check[len(counted) - 1] if len(counted) <= len(syncs_per_check) else 0
        return ["learn/somewhere.py:1 (f)"] * n

    monkeypatch.setattr("learn.captured_rollout.host_sync_sites", host_sync_sites)
    runner = drone_runner(drone_env, tmp_path, rollout_graph=True)
    runner.cfg.iterations = 5
    runner.learn()
    assert runner.iteration == 5
    if syncs_per_check == [1, 1]:
        assert counted == [1, 2] and stand_in.captures == []
        assert (
            "synchronised with the host 1 times, first at learn/somewhere.py:1"
            in runner.captured_rollout.failed
        )
    else:
        assert counted == [1, 2][: 1 + len(syncs_per_check)]
        assert stand_in.captures == [2 + len(syncs_per_check)] and runner.captured_rollout.failed is None


def test_a_capture_that_is_not_kept_leaves_the_host_as_before(drone_env, tmp_path):
    """What a failed capture undoes: the Python side of a rollout (counters, the pending step, the ISB's row
    counter) back to before it -- a capture ran nothing on the device, so the host must not move on either."""
    from learn.captured_rollout import _host_state, _put_back

    isb = small_isb(drone_env)
    runner = drone_runner(drone_env, tmp_path, hooks=isb)
    before, saved = host_footprint(runner), _host_state(runner)
    runner.collect()
    assert runner.storage.step == PPO_SMALL.num_steps_per_env and isb.rows.t == PPO_SMALL.num_steps_per_env
    _put_back(saved)
    assert runner.storage.step == 0 and isb.rows.t == 0 and runner.tally.pending == ()
    assert host_footprint(runner) == before


def test_host_sync_sites_name_the_projects_lines_that_synced(monkeypatch):
    """What a refused rollout graph reports: per sync torch warned of, the innermost lines of our code that made
    the op (innermost first), not torch's; other warnings are not syncs. Torch's warning is stood in for (CPU)."""
    import warnings

    import torch

    from learn import graph_capture

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_sync_debug_mode", lambda mode: None)

    def synced_op():
        warnings.warn("called a synchronizing CUDA operation", stacklevel=1)

    def rollout():
        synced_op()
        warnings.warn("something else", stacklevel=1)
        synced_op()

    sites = graph_capture.host_sync_sites(rollout)
    assert len(sites) == 2 and graph_capture.count_host_syncs(rollout) == 2
    here = "tests/learn/test_captured_rollout.py"
    assert sites[0].startswith(f"{here}:") and "(synced_op) <- " in sites[0] and "(rollout) <- " in sites[0]
    assert "graph_capture" not in sites[0] and "site-packages" not in sites[0]
    assert warnings.showwarning is not None and graph_capture.host_sync_sites(lambda: None) == []


class KeyedHooks(RunnerHooks):
    """Device-free per-step work whose graph key moves after the rollout ``move_after`` (0-based)."""

    def __init__(self, move_after: int):
        self.move_after, self.rollouts = move_after, 0

    def steps_graph_safe(self) -> bool:
        return True

    def graph_key(self) -> tuple:
        return (self.rollouts > self.move_after,)

    def after_rollout(self, storage, episode_starts) -> None:
        self.rollouts += 1


def test_a_moved_key_forgives_one_sync_again(drone_env, tmp_path, monkeypatch):
    """A one-time sync is forgiven once per graph key: a sync in the first checked rollout (1), a capture at 3;
    the key moves after rollout 3, the next checked rollout (4) syncs once more and is forgiven too (new
    per-step work may have a lazy set-up of its own), and the graph records again at 6."""
    stand_in = ReplayingCapture(monkeypatch)
    syncs = {1: 1, 4: 1}

    def host_sync_sites(fn):
        fn()
        return ["learn/somewhere.py:1 (f)"] * syncs.get(runner.captured_rollout.rollouts, 0)

    monkeypatch.setattr("learn.captured_rollout.host_sync_sites", host_sync_sites)
    runner = drone_runner(drone_env, tmp_path, hooks=KeyedHooks(move_after=3), rollout_graph=True)
    runner.cfg.iterations = 7
    runner.learn()
    assert stand_in.captures == [3, 6] and runner.captured_rollout.failed is None
