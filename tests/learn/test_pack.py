"""Several runs in one process on one batched env (learn.pack, apps.train_pack): every run gives the numbers it
gives alone with the same seed -- metrics, evaluation and final policy -- and keeps its own folder and resume."""

from __future__ import annotations

import pytest
import torch

from apps.experiment import ExperimentConfig, run_command
from apps.train_pack import main as pack_main
from learn.config import parse_cli
from learn.io import load_checkpoint, read_metrics

pytestmark = pytest.mark.slow  # packs of runs trained against the same runs alone

FLAGS = [
    *["--track", "circle", "--num-envs", "8", "--num-eval-envs", "8", "--ppo.num-steps-per-env", "20"],
    *["--eval-every", "2", "--save-every", "2"],
    *["--isb-size", "16", "--num-clusters", "4", "--visited-capacity", "500"],
    *["--cl-num-segments", "8", "--cl-min-len", "4"],
]
RUNS = ["none_s0", "random_s1", "cl_s2", "random+guard_s3"]
"""Vanilla, two ISB strategies, and a remedy whose p follows each rollout (``--isb-fail-guard``)."""


def _alone(out, name, iterations):
    """The run as apps.experiment starts it alone (same flags), in this process."""
    from apps.train_drone import DroneTrainConfig, run_drone

    cfg = ExperimentConfig(task="drone", iterations=iterations, out=out)
    method, _, seed = name.rpartition("_s")
    cmd = run_command(cfg, method, int(seed), FLAGS)
    run_drone(parse_cli(DroneTrainConfig, [*cmd[cmd.index("--no-progress") :], "--device", "cpu"]))


def _same_run(a, b):
    ra, rb = read_metrics(a / "metrics.jsonl"), read_metrics(b / "metrics.jsonl")
    assert [r["iteration"] for r in ra] == [r["iteration"] for r in rb]
    for x, y in zip(ra, rb, strict=True):
        keys = {
            k
            for k in x
            if not k.startswith("time/") and not k.startswith("buffer/time") and k != "buffer/cl_s"
        }
        keys = {k for k in keys if not k.endswith("_s")}
        assert {k: x[k] for k in keys} == {k: y[k] for k in keys}, x["iteration"]
    ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    for k in ca["policy"]:
        assert torch.equal(ca["policy"][k], cb["policy"][k]), k


@pytest.fixture(scope="module")
def alone_and_packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("pack")
    for name in RUNS:
        _alone(root / "alone", name, 3)
    packed = ["--out", str(root / "packed"), "--iterations", "3", "--device", "cpu", "--no-progress"]
    pack_main(["--task", "drone", "--runs", *RUNS, *packed, "--", *FLAGS])
    return root


@pytest.mark.parametrize("name", RUNS)
def test_a_packed_run_equals_the_run_alone(alone_and_packed, name):
    _same_run(alone_and_packed / "alone" / name, alone_and_packed / "packed" / name)


def test_the_guarded_runs_p_moved_in_the_pack_as_alone(alone_and_packed):
    """The remedy's p is refreshed into the pack's restarts after every rollout: it moved off 0.8, the same way."""
    alone, packed = (
        [
            r["buffer/isb_prob"]
            for r in read_metrics(alone_and_packed / where / "random+guard_s3" / "metrics.jsonl")
        ]
        for where in ("alone", "packed")
    )
    assert alone == packed and min(alone[1:]) < 0.8


def test_the_rollouts_device_work_is_timed_apart_from_the_buffers_end_of_rollout_work(alone_and_packed):
    """``time/collect_s`` is the steps' work; the buffer's insert and selection (``buffer/insert_s``,
    ``buffer/select_s``) come after it within ``time/rollout_s``. A pack's stacked steps are one collect, the same
    figure for all its runs."""
    for where in ("alone", "packed"):
        for name in RUNS:
            for r in read_metrics(alone_and_packed / where / name / "metrics.jsonl"):
                assert 0.0 < r["time/collect_s"] <= r["time/rollout_s"]
                after = r.get("buffer/insert_s", 0.0) + r.get("buffer/select_s", 0.0)
                assert r["time/collect_s"] + after <= r["time/rollout_s"], (where, name)
    packed = [read_metrics(alone_and_packed / "packed" / name / "metrics.jsonl") for name in RUNS]
    for records in zip(*packed, strict=True):
        assert len({r["time/collect_s"] for r in records}) == 1


def test_a_clustering_runs_records_log_the_lloyd_iterations_of_its_selection(alone_and_packed):
    """The CL run clusters once V holds N states, and says how many Lloyd iterations its k-means took (at most
    the default budget of 100); the runs that do not cluster have no such figure."""
    records = read_metrics(alone_and_packed / "alone" / "cl_s2" / "metrics.jsonl")
    selecting = [r for r in records if r["buffer/visited"] >= 16]
    assert selecting and all(1 <= r["buffer/kmeans_iterations"] <= 100 for r in selecting)
    for name in ("none_s0", "random_s1"):
        assert not any(
            "buffer/kmeans_iterations" in r
            for r in read_metrics(alone_and_packed / "alone" / name / "metrics.jsonl")
        )


def test_a_packed_grid_resumes_each_run_from_its_checkpoint(alone_and_packed, tmp_path):
    """The pack continues runs from their checkpoints (iteration 2, the last one's record 3 dropped) to 4, and
    each equals its run alone continued to 4."""
    import shutil

    root = alone_and_packed
    for name in RUNS:
        for kind in ("alone", "packed"):
            shutil.copytree(root / kind / name, tmp_path / kind / name)
            ck = tmp_path / kind / name
            (ck / "checkpoint.prev.pt").replace(
                ck / "checkpoint.pt"
            )  # as if it died after iteration 3's record
    for name in RUNS:
        from apps.train_drone import DroneTrainConfig, run_drone

        run_drone(
            parse_cli(
                DroneTrainConfig,
                ["--resume", str(tmp_path / "alone" / name), "--iterations", "4", "--no-progress"],
            )
        )
    resumed = ["--out", str(tmp_path / "packed"), "--iterations", "4", "--device", "cpu", "--no-progress"]
    pack_main(["--task", "drone", "--runs", *RUNS, *resumed])
    for name in RUNS:
        _same_run(tmp_path / "alone" / name, tmp_path / "packed" / name)


def test_sigterm_stops_a_pack_with_every_run_checkpointed_and_the_resume_equals_the_runs_alone(
    alone_and_packed, tmp_path
):
    """SIGTERM after the pack's first iteration (checkpoints are due every 2): every run checkpoints iteration 1
    and the pack stops; resumed to 3, each run equals its run alone (nothing repeated, nothing lost)."""
    import os
    import signal

    pack = _pack("drone", tmp_path, RUNS, FLAGS, iterations=3)
    try:
        pack.learn(on_iteration=lambda records: os.kill(os.getpid(), signal.SIGTERM))
    finally:
        pack.close()
    assert pack.stopped
    for name in RUNS:
        assert load_checkpoint(tmp_path / name / "checkpoint.pt")["iteration"] == 1
        assert [r["iteration"] for r in read_metrics(tmp_path / name / "metrics.jsonl")] == [1]
    resumed = ["--out", str(tmp_path), "--iterations", "3", "--device", "cpu", "--no-progress"]
    pack_main(["--task", "drone", "--runs", *RUNS, *resumed])
    for name in RUNS:
        _same_run(alone_and_packed / "alone" / name, tmp_path / name)


def test_bad_packs_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit, match="is not METHOD_sSEED"):
        pack_main(["--runs", "cl", "--out", str(tmp_path), "--device", "cpu"])
    with pytest.raises(SystemExit, match="distinct"):
        pack_main(["--runs", "none_s0", "none_s0", "--out", str(tmp_path), "--device", "cpu"])
    from apps.bench.grid import main as bench_grid
    from apps.experiment import main as experiment

    with pytest.raises(SystemExit, match="--no-interleave-updates needs --pack K > 1"):
        experiment(["--methods", "none", "--seeds", "0", "--no-interleave-updates", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--no-interleave-updates needs --pack"):
        bench_grid(["--task", "drone", "--runs", "2", "--no-interleave-updates", "--device", "cpu"])


def test_experiment_packs_the_grid_into_processes(alone_and_packed, tmp_path, capsys):
    """--pack 2 over 2 methods x 1 seed: one apps.train_pack process for both runs; its none_s0 equals the run
    alone, and a repeat of the command finds both finished."""
    from apps.experiment import main as experiment

    grid = ["--task", "drone", "--methods", "none", "random", "--seeds", "0", "--iterations", "3"]
    args = [*grid, "--pack", "2", "--out", str(tmp_path), "--", *FLAGS, "--device", "cpu"]
    experiment([*args[: args.index("--")], "--dry-run", *args[args.index("--") :]])
    plan = capsys.readouterr().out
    assert plan.count("apps.train_pack") == 1 and "--runs none_s0 random_s0" in plan
    assert "--no-interleave-updates" not in plan
    experiment([*args[: args.index("--")], "--dry-run", "--no-interleave-updates", *args[args.index("--") :]])
    assert "--no-progress --no-interleave-updates --runs none_s0 random_s0" in capsys.readouterr().out
    experiment(args)
    _same_run(alone_and_packed / "alone" / "none_s0", tmp_path / "none_s0")
    assert read_metrics(tmp_path / "random_s0" / "metrics.jsonl")[-1]["iteration"] == 3
    experiment(args)
    assert "none_s0: finished" in capsys.readouterr().out


QUAD_FLAGS = [
    *["--num-envs", "4", "--ppo.num-steps-per-env", "8"],
    *["--env.terrain.num-rows", "2", "--env.terrain.types", "flat", "rough_slope"],
    *["--eval-every", "2", "--eval-envs-per-tile", "1", "--eval-episode-s", "0.5"],
    *["--isb-size", "8", "--num-clusters", "2"],
    *["--min-steps-since-start", "2", "--min-accumulated-reward", "-1000"],
]


def test_a_packs_clustering_runs_cluster_side_by_side_with_the_numbers_they_get_alone(
    tmp_path, side_by_side_calls
):
    """Two clustering runs (Obs seed 0, CL seed 1) in a pack: once V is full (its k-means problem seen before),
    their k-means run side by side (buffer.kmeans.kmeans_many, both problems in one call) and every run still
    equals its run alone, bit for bit."""
    runs, side_by_side = ["obs_s0", "cl_s1"], side_by_side_calls
    for name in runs:
        _alone(tmp_path / "alone", name, 7)
    assert side_by_side == []  # a run alone answers its k-means at once
    packed = ["--out", str(tmp_path / "packed"), "--iterations", "7", "--device", "cpu", "--no-progress"]
    pack_main(["--task", "drone", "--runs", *runs, *packed, "--", *FLAGS])
    assert side_by_side.count(2) >= 2, side_by_side  # both problems seen before, in one call
    for name in runs:
        _same_run(tmp_path / "alone" / name, tmp_path / "packed" / name)


def test_packed_quadruped_runs_equal_the_runs_alone(tmp_path):
    """Two quadruped runs (Vanilla seed 0, Random-Buffer seed 1) of 4 robots in one batched Newton model: each
    equals its run alone -- the same friction, mass, RNG and episode-length draws per block, the same physics."""
    from apps.train_quadruped import main as train_quadruped

    runs = ["none_s0", "random_s1"]
    for name in runs:
        cfg = ExperimentConfig(task="quadruped", iterations=2, out=tmp_path / "alone")
        method, _, seed = name.rpartition("_s")
        cmd = run_command(cfg, method, int(seed), QUAD_FLAGS)
        train_quadruped([*cmd[cmd.index("--no-progress") :], "--device", "cpu"])
    packed = ["--out", str(tmp_path / "packed"), "--iterations", "2", "--device", "cpu", "--no-progress"]
    pack_main(["--task", "quadruped", "--runs", *runs, *packed, "--", *QUAD_FLAGS])
    for name in runs:
        _same_run(tmp_path / "alone" / name, tmp_path / "packed" / name)
    last = read_metrics(tmp_path / "packed" / "random_s1" / "metrics.jsonl")[-1]  # compared above, alone too
    assert sum(last[f"buffer/isb_share/{t}"] for t in ("flat", "rough_slope", "border")) == pytest.approx(1.0)


def _pack(task_name, out, runs, flags, iterations=6, interleave=True):
    """A pack of the task's runs as apps.train_pack builds it, on the CPU."""
    from apps.train_pack import PackConfig, build_pack, run_config
    from tasks import get_task

    task = get_task(task_name)
    cfg = PackConfig(task=task_name, runs=runs, out=out, iterations=iterations, device="cpu", progress=False)
    cfgs = [run_config(task, cfg, name, flags) for name in runs]
    for c in cfgs:
        task.prepare(c, "cpu")
    return build_pack(task, cfgs, "cpu", progress=False, interleave=interleave)


def _drone_pack(out, runs, *flags):
    """A pack of drone runs (``FLAGS``) as apps.train_pack builds it, on the CPU."""
    return _pack("drone", out, runs, [*FLAGS, *flags])


def _rollout_footprint_changes(pack, iterations: int) -> list[list[str]]:
    """Per iteration, what the pack's collect changed on the host (``learn.captured_rollout``); the rest of the
    iteration's rollout work (end_rollout: the buffers' selections) runs between them."""
    from learn.captured_rollout import footprint_changes, host_footprint

    changes = []
    for _ in range(iterations):
        before = host_footprint(pack)
        pack.collect()
        changes.append(footprint_changes(before, host_footprint(pack)))
        for runner, stats in zip(pack.runners, pack._each(lambda r: r.end_rollout()), strict=True):
            runner.finish_iteration(stats, 0.0)
    return changes


def test_a_packs_stacked_rollout_changes_nothing_on_the_host(tmp_path):
    """What a rollout graph of the pack needs (learn.captured_rollout): its collect -- every run's policy,
    noise, bookkeeping and ISB restarts -- changes no host-side state of the pack or of any run, while the ISB
    runs do restart envs from their buffers (written into the pack's shared restore, applied once a step)."""
    from learn.captured_rollout import host_footprint

    pack = _drone_pack(tmp_path, RUNS, "--ppo.num-steps-per-env", "60")
    assert pack.captured is None  # no --rollout-graph
    assert _rollout_footprint_changes(pack, 4) == [[], [], [], []]
    assert pack.shared_restore is not None and pack.runners[1].env.shared is pack.shared_restore
    restarted = [r.hooks._last_rollout[1] for r in pack.runners[1:]]
    assert all(n > 0 for n in restarted), restarted
    assert {"run0.storage.step", "run2.hooks_rollout.t", "rollout.t"} <= set(host_footprint(pack))
    pack.close()


def test_a_pack_with_the_rollout_graph_flag_records_its_whole_rollout_once(tmp_path, monkeypatch, capsys):
    """--rollout-graph in a pack: on the CPU a note and the eager rollout; with the capture stood in for, the
    pack's rollout (not the runs' own) is recorded at rollout 2, after the ISB's first selection moved the key,
    and the replays fill every run's storage as the eager rollouts do."""
    import learn.captured_rollout as cr
    from tests.learn.test_captured_rollout import ReplayingCapture

    cr._noted.clear()
    pack = _drone_pack(tmp_path / "cpu", ["none_s0"], "--rollout-graph")
    assert pack.captured is None and "needs CUDA" in capsys.readouterr().out
    pack.close()
    stand_in = ReplayingCapture(monkeypatch)
    graphed = _drone_pack(tmp_path / "graph", RUNS, "--rollout-graph")
    assert graphed.captured is not None and all(r.captured_rollout is None for r in graphed.runners)
    eager = _drone_pack(tmp_path / "eager", RUNS)
    for pack in (graphed, eager):
        pack.learn()
        pack.close()
    assert stand_in.captures == [2] and graphed.captured.failed is None
    for name in RUNS:
        _same_run(tmp_path / "eager" / name, tmp_path / "graph" / name)


@pytest.mark.parametrize("interleave", [True, False])
def test_a_packs_updates_take_one_optimiser_step_of_each_run_in_turn(tmp_path, monkeypatch, interleave):
    """RunPack.update interleaves the runs' updates (so that on a GPU one run's step runs while the host launches
    the next run's): the PPO steps go run 0, 1, 2, 0, 1, 2, ... -- each run's own minibatches in its own order,
    every run's full count -- and the CL run's projection steps follow its own PPO steps. With
    ``--no-interleave-updates`` each run's whole update comes after the one before."""
    from learn.ppo import PPO

    pack = _pack(
        "drone", tmp_path, RUNS[:3], FLAGS, iterations=1, interleave=interleave
    )  # Vanilla, Random, CL
    owner = {id(r.ppo): k for k, r in enumerate(pack.runners)}
    order = []
    losses = PPO.minibatch_losses
    monkeypatch.setattr(
        PPO, "minibatch_losses", lambda self, b: (order.append(owner[id(self)]), losses(self, b))[1]
    )
    cl = pack.runners[2].hooks
    cl_step = type(cl).after_grad_step
    monkeypatch.setattr(
        type(cl),
        "after_grad_step",
        lambda self, ppo: (self is cl and order.append("cl"), cl_step(self, ppo))[1],
    )
    pack.learn()
    pack.close()
    cfg = pack.runners[0].ppo_cfg
    steps = cfg.num_epochs * cfg.num_minibatches
    want = [0, 1, 2, "cl"] * steps if interleave else [0] * steps + [1] * steps + [2, "cl"] * steps
    assert steps > 1 and order == want
    assert pack.runners[0].iteration == 1


def test_a_non_finite_loss_in_one_run_ends_the_packs_interleaved_update_with_the_error(tmp_path, monkeypatch):
    """A run whose loss turns non-finite mid-update stops the pack with the eager update's FloatingPointError (the
    other runs' updates are closed where they were; nothing is checkpointed for the bad iteration)."""
    from learn.ppo import PPO

    pack = _pack("drone", tmp_path, RUNS[:3], FLAGS, iterations=1)
    bad, calls = pack.runners[1].ppo, []
    losses = PPO.minibatch_losses

    def poisoned(self, batch):
        loss, stats = losses(self, batch)
        calls.append(self is bad)
        return (loss * float("nan"), stats) if self is bad and sum(calls) == 2 else (loss, stats)

    monkeypatch.setattr(PPO, "minibatch_losses", poisoned)
    with pytest.raises(FloatingPointError, match="non-finite PPO loss"):
        pack.learn()
    pack.close()
    assert calls == [False, True, False, False, True]  # run 1's second step raised; no step after it
    assert all(r.iteration == 0 for r in pack.runners)
    assert not (tmp_path / "random_s1" / "checkpoint.pt").exists()


def test_blocks_restores_wait_for_the_shared_flush_and_then_equal_restores_at_once():
    """Two env blocks' restores through a SharedRestore change nothing until the flush, which leaves the batched env
    as the two blocks' own immediate restores do; a block of a pack refuses a restore that is not a new episode."""
    from sim.drone.env import DroneEnvConfig, DroneRacingEnv
    from sim.env_slice import EnvSlice, SharedRestore

    envs = [DroneRacingEnv(DroneEnvConfig(), 8, "circle", "cpu", seed=(0, 1)) for _ in range(2)]
    for env in envs:
        env.step(torch.zeros(8, env.num_actions))
    states = envs[0].capture().flip(0) + 0.01  # other envs' states, moved a little
    mask = torch.tensor([True, False, True, False])
    shared = SharedRestore(envs[0])
    blocks = {
        0: (EnvSlice(envs[0], 0, 4, shared), EnvSlice(envs[1], 0, 4)),
        1: (EnvSlice(envs[0], 4, 8, shared), EnvSlice(envs[1], 4, 8)),
    }
    before = envs[0].capture()
    for k, (deferred, at_once) in blocks.items():
        rows = slice(4 * k, 4 * k + 4)
        deferred.restore(states[rows], mask, new_episode=True)
        at_once.restore(states[rows], mask, new_episode=True)
    assert torch.equal(envs[0].capture(), before)
    shared.flush()
    assert torch.equal(envs[0].capture(), envs[1].capture()) and not torch.equal(envs[0].capture(), before)
    assert torch.equal(envs[0].obs, envs[1].obs) and not shared.mask.any() and not shared.pending
    with pytest.raises(ValueError, match="new episodes only"):
        blocks[0][0].restore(states[:4], mask)
    # two restores of one block before a flush: both apply, the later one where they overlap
    first, second = torch.tensor([True, True, False, False]), torch.tensor([False, True, True, False])
    blocks[0][0].restore(states[4:], first, new_episode=True)
    blocks[0][0].restore(states[:4], second, new_episode=True)
    blocks[0][1].restore(states[4:], first, new_episode=True)
    blocks[0][1].restore(states[:4], second, new_episode=True)
    shared.flush()
    assert torch.equal(envs[0].capture(), envs[1].capture())


def test_a_quadruped_packs_rollout_changes_nothing_on_the_host(tmp_path):
    """The quadruped pack's rollout, what a graph of it records (learn.captured_rollout): with the ISB run's
    restarts (written into the shared restore, one masked FK and solver reset of the batched model per step
    that restored; 10-step episodes, so that some end) it changes no host-side state of the pack or its runs
    over 3 iterations."""
    flags = [*QUAD_FLAGS, "--ppo.num-steps-per-env", "24", "--env.episode-length-s", "0.2"]
    pack = _pack("quadruped", tmp_path, ["none_s0", "random_s1"], flags, iterations=3)
    assert len(pack.packed) == 1 and pack.unpacked == [
        pack.runners[0]
    ]  # the ISB run restarts through the pack
    assert _rollout_footprint_changes(pack, 3) == [[], [], []]
    assert pack.runners[1].hooks._last_rollout[1] > 0  # it restarted envs from its ISB
    pack.close()
