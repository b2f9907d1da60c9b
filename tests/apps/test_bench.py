"""The quadruped bench apps run at tiny sizes on the CPU and write their JSON."""

import json

import pytest

from apps.train_drone import drone_ppo

pytestmark = pytest.mark.slow  # every bench app at tiny sizes


def test_bench_quadruped_writes_json(tmp_path):
    from apps.bench.quadruped import main

    out = tmp_path / "bench.json"
    sizes = ["--sizes", "4", "--min-time-s", "0.05", "--iterations", "1", "--ppo.num-steps-per-env", "4"]
    terrain = ["--env.terrain.num-rows", "2", "--env.terrain.types", "flat", "stairs_up"]
    outputs = ["--out", str(out), "--profile", str(tmp_path / "prof")]
    main(["--device", "cpu", *sizes, *terrain, *outputs, "--variants", "trimmed_condim1", "analytic_feet"])
    res = json.loads(out.read_text())
    row = res["results"][0]
    for variant in ("trimmed_condim1", "analytic_feet"):  # measured in turns beside the configured env
        for kind in ("physics", "env_step"):
            own, base = row[f"variant_{variant}_{kind}"], row[f"variant_configured_{kind}"]
            assert own > 0 and base > 0 and row[f"variant_{variant}_{kind}_ratio"] == own / base
    assert res["device"] == "cpu" and row["num_envs"] == 4
    for key in ("physics", "env_step", "rollout", "iteration"):
        assert row[key] > 0
    # the ratios are the measured figures' (their values are timings: benchmarks judge them, not tests)
    assert row["env_step_over_physics"] == row["physics"] / row["env_step"]
    assert row["iteration_over_physics"] == row["physics"] / row["iteration"]
    # the profiled iteration: every phase seen, the env steps (4 of them) inside the rollout's time
    from apps.bench.profiling import PHASES

    phases = {p: row[f"profile/{p}_ms"] for p in PHASES}
    assert all(ms > 0 for ms in phases.values()), phases
    physics_s = (4 * 4) / row["physics"]  # 4 steps of 4 envs at the measured physics rate
    assert phases["env/step"] / 1e3 > 0.5 * physics_s
    text = (tmp_path / "prof" / "profile_4.txt").read_text()
    assert all(p in text for p in PHASES)
    assert (tmp_path / "prof" / "trace_4.json.gz").stat().st_size > 0


def test_a_bench_cut_short_keeps_the_sizes_it_finished(tmp_path, monkeypatch):
    """Each size's row reaches --out as it is measured: a process stopped during the second size (a device
    call's time limit) leaves the first in the JSON."""
    import apps.bench.quadruped as bench

    def first_only(n, cfg, device):
        if n != 4:
            raise TimeoutError("the call's limit")
        return {"num_envs": n, "physics": 123.0}

    monkeypatch.setattr(bench, "bench_size", first_only)
    out = tmp_path / "bench.json"
    with pytest.raises(TimeoutError):
        bench.main(["--device", "cpu", "--sizes", "4", "8", "--out", str(out)])
    assert json.loads(out.read_text())["results"] == [{"num_envs": 4, "physics": 123.0}]


def test_an_unknown_contact_variant_is_one_line_before_any_env_is_built():
    from apps.bench.quadruped import main

    with pytest.raises(SystemExit, match=r"^error: unknown --variants capsules \(known: trimmed, condim1"):
        main(["--device", "cpu", "--variants", "capsules"])


def test_bench_rerun_quadruped_writes_json(tmp_path):
    from apps.bench.rerun import main

    out = tmp_path / "rr.json"
    main(
        [
            "--task",
            "quadruped",
            "--num-envs",
            "4",
            "--iterations",
            "2",
            "--rerun-every",
            "1",
            "--play-envs",
            "0",
            "--out",
            str(out),
        ]
    )
    res = json.loads(out.read_text())
    assert res["task"] == "quadruped" and res["rrd_bytes"] > 0
    assert 0 < res["share"] < 1 and res["scene_ms"] > 0 and "play_s" not in res


def test_bench_rerun_times_a_play_recording_with_bodies(tmp_path):
    from apps.bench.rerun import main

    out = tmp_path / "rr.json"
    main(["--task", "drone", "--num-envs", "8", "--iterations", "2", "--play-envs", "2", "--out", str(out)])
    res = json.loads(out.read_text())
    assert res["play_envs"] == 2 and res["play_s"] > 0 and res["play_recorded_s"] > 0
    assert res["play_rrd_bytes"] > 0 and res["play_share"] == pytest.approx(
        res["play_recorded_s"] / res["play_s"] - 1
    )


def test_bench_grid_runs_drone_processes_side_by_side(tmp_path):
    """Two groups (1 and 2 runs of 8 drones, 4 iterations, 1 warm-up): every run's iteration holds 8 x 20
    env-steps, the aggregate of two runs counts both, and the physics floor is measured at 2 x 8 envs."""
    import json

    from apps.bench.grid import main

    out = tmp_path / "grid.json"
    main(
        [
            "--task",
            "drone",
            "--runs",
            "1",
            "2",
            "--num-envs",
            "8",
            "--iterations",
            "4",
            "--warmup",
            "1",
            "--device",
            "cpu",
            "--out",
            str(out),
            "--",
            "--track",
            "circle",
            "--ppo.num-steps-per-env",
            "20",
        ]
    )
    res = json.loads(out.read_text())
    assert [r["runs"] for r in res["results"]] == [1, 2]
    for row in res["results"]:
        assert len(row["per_run"]) == row["runs"]
        assert all(p["steps_per_iteration"] == 160 and p["iteration_s"] > 0 for p in row["per_run"])
        assert row["aggregate_env_steps_per_s"] > 0 and row["physics_env_steps_per_s"] > 0


def test_bench_grid_credits_each_iteration_to_the_common_window_pro_rata():
    """Run A ends its warm-up at t = 0 and its iterations at 1, 2, 3 s; run B at 0.5 and 1.5, 2.5, 3.5 s; 100
    env-steps each. Both run in 0.5..3 s, where each did 2.5 iterations: 2 x 250 steps / 2.5 s = 200 env-steps/s,
    the sum of their rates (100 each); iteration times come from the records."""
    from apps.bench.grid import BenchGridConfig, _Run, group_figures

    def run(stamps):
        r = _Run("r", None, None, None)
        r.records = [
            (t, {"iteration": k + 1, "env_steps": 100 * (k + 1), "time/rollout_s": 0.7, "time/update_s": 0.2})
            for k, t in enumerate(stamps)
        ]
        return r

    fig = group_figures(
        BenchGridConfig(iterations=4, warmup=1), [run([0, 1, 2, 3]), run([0.5, 1.5, 2.5, 3.5])]
    )
    assert fig["overlapped"] and fig["window_s"] == 2.5
    assert fig["aggregate_env_steps_per_s"] == 200.0
    assert [p["env_steps_per_s"] for p in fig["per_run"]] == [100.0, 100.0]
    assert [p["iteration_s"] for p in fig["per_run"]] == pytest.approx([0.9, 0.9])
    assert [p["steps_per_iteration"] for p in fig["per_run"]] == [100, 100]


def test_bench_grid_pack_holds_the_runs_in_one_process(tmp_path):
    """--pack: two runs of 8 drones in one apps.train_pack process; each run's iteration holds 8 x 20 env-steps
    and both are counted in the aggregate."""
    import json

    from apps.bench.grid import main

    out = tmp_path / "pack.json"
    grid = ["--task", "drone", "--runs", "2", "--pack", "--num-envs", "8", "--iterations", "4"]
    bench = ["--warmup", "1", "--device", "cpu", "--no-floor", "--out", str(out)]
    run = ["--track", "circle", "--ppo.num-steps-per-env", "20"]
    main([*grid, *bench, "--", *run])
    res = json.loads(out.read_text())
    (row,) = res["results"]
    assert res["pack"] and row["runs"] == 2 and len(row["per_run"]) == 2 and row["packs"] == 1
    assert all(p["steps_per_iteration"] == 160 for p in row["per_run"])
    assert row["overlapped"] and row["aggregate_env_steps_per_s"] > 0


def test_bench_grid_packs_of_a_size_deal_the_methods(tmp_path, capsys):
    """--pack --pack-size 2 --methods none random over 3 runs: two pack processes (none_s0 + none_s2, random_s1),
    every run's iterations counted; a size without --pack, or an unknown method, is a one-line error."""
    from apps.bench.grid import main
    from apps.experiment import dealt_runs

    assert dealt_runs(["none", "random", "cl"], 4) == ["none_s0", "random_s1", "cl_s2", "none_s3"]
    out = tmp_path / "packs.json"
    grid = ["--task", "drone", "--runs", "3", "--pack", "--pack-size", "2", "--methods", "none", "random"]
    bench = ["--num-envs", "8", "--iterations", "3", "--warmup", "1", "--device", "cpu", "--no-floor"]
    run = ["--track", "circle", "--ppo.num-steps-per-env", "10", "--isb-size", "4", "--num-clusters", "2"]
    main([*grid, *bench, "--out", str(out), "--", *run])
    res = json.loads(out.read_text())
    (row,) = res["results"]
    assert row["packs"] == 2 and row["runs"] == 3 and res["methods"] == ["none", "random"]
    assert all(p["steps_per_iteration"] == 80 for p in row["per_run"])
    assert "3 x 8 envs in 2 packs" in capsys.readouterr().out
    for bad in (["--pack-size", "2"], ["--pack", "--methods", "bogus"]):
        with pytest.raises(SystemExit, match="error: "):
            main(["--task", "drone", "--runs", "2", *bad, "--device", "cpu", "--no-floor"])


def test_bench_rollout_writes_json_and_says_why_no_graph_on_the_cpu(tmp_path):
    """The drone's rollout comparison at 8 envs on the CPU: the eager figures, no torch host syncs (the CPU has
    none to count), and the reason there is no graph."""
    from apps.bench.profiling import PACK_ITERATION_PHASES
    from apps.bench.rollout import main

    out, prof = tmp_path / "rollout.json", tmp_path / "prof"
    tiny = ["--device", "cpu", "--task", "drone", "--num-envs", "8", "--iterations", "1", "--pack-runs", "3"]
    main([*tiny, "--profile", str(prof), "--out", str(out)])
    row = json.loads(out.read_text())["results"][0]
    assert row["task"] == "drone" and row["num_envs"] == 8 and row["steps_per_rollout"] == 250
    assert (
        row["iteration"] > 0 and row["collect_eager"] > row["iteration"]
    )  # a collect is part of an iteration
    assert row["collect_eager_syncs"] == 0 and "needs CUDA" in row["rollout_graph_error"]
    assert "collect_graph" not in row and "iteration_rollout_graph" not in row
    # what a GPU would launch per step: ~46 torch ops (policy 24, bookkeeping and storage ~20, GAE ~1); a copy
    # per storage field, a sum per episode figure, six ops per GAE step and Normal.log_prob made it ~78
    assert 30 < row["launches_per_step"] < 50
    # three runs in a pack: one stacked policy and bookkeeping, one noise draw per run (3 runs alone: ~138)
    assert row["pack_runs"] == 3 and row["pack_collect_eager"] > 0 and "pack_collect_graph" not in row
    assert row["launches_per_step"] < row["pack_launches_per_step"] < row["launches_per_step"] + 10
    # the pack's profiled rollout: its phases labelled, one env step and one storage write per step (three runs'
    # storages), no restarts in a pack without an ISB run
    text = (prof / "profile_pack_collect.txt").read_text()
    calls = {
        line.split()[0]: int(line.split()[-1]) for line in text.splitlines()[2:9] if line.startswith("  ")
    }
    assert (
        calls["env/step"] == calls["rollout/act"] == calls["rollout/observe"] == 250
        and "restarts/step" not in calls
    )
    assert calls["rollout/take"] == 3 and calls["rollout/returns"] == 1 and calls["restarts/flush"] == 251
    assert (prof / "trace_pack_collect.json.gz").stat().st_size > 0 and row["pack_profile/env/step_ms"] > 0
    # then one whole iteration of the pack: its rollout holds the collect and the runs' ends of rollout, one call
    # each; the updates come after it
    phase_lines = (prof / "profile_pack_iteration.txt").read_text().split("\n\n")[0].splitlines()[2:]
    calls = {line.split()[0]: int(line.split()[-1]) for line in phase_lines}
    assert all(calls[name] == 1 for name in PACK_ITERATION_PHASES)
    ms = {name: row[f"pack_profile/{name}_ms"] for name in PACK_ITERATION_PHASES}
    assert ms["pack/rollout"] >= ms["pack/collect"] + ms["pack/end_rollouts"] > ms["pack/collect"]
    with pytest.raises(SystemExit, match="pack_runs >= 0"):
        main(["--device", "cpu", "--pack-runs", "-1"])
    with pytest.raises(SystemExit, match="it needs --pack-runs"):
        main(["--device", "cpu", "--profile", str(prof)])


def test_bench_buffer_times_each_strategy_and_profiles_the_cl_buffer(tmp_path):
    """k-means against scikit-learn on the same points, then a vanilla and a CL-Buffer run of 16 drone envs on
    the CPU: the CL run's buffer work is timed (its projection steps run), and its profile labels the buffer's
    hooks, one ``after_grad_step`` per PPO gradient step."""
    from apps.bench.buffer import main

    out, prof = tmp_path / "buffer.json", tmp_path / "prof"
    timing = ["--num-envs", "16", "--num-steps-per-env", "16", "--iterations", "3", "--warmup", "1"]
    points = ["--kmeans-points", "512", "--kmeans-dim", "4", "--kmeans-k", "4"]
    fit = ["--kmeans-iters", "20", "--kmeans-max-points", "600"]
    outputs = ["--profile", str(prof), "--out", str(out)]
    main(["--device", "cpu", *timing, "--strategies", "none", "cl", *points, *fit, *outputs])
    res = json.loads(out.read_text())
    assert res["settings"] == {
        "num_envs": 16,
        "num_steps_per_env": 16,
        "rollout_graph": False,
        "cuda_graph": True,
    }
    km = res["kmeans"]
    assert km["torch_ms"] > 0 and 0.8 < km["torch_inertia"] / km["sklearn_inertia"] < 1.25
    assert km["graph_ms"] > 0 and km["graph_captures"] == 0 and km["graph_failed"] is None  # eager on the CPU
    # three clusterings one after another and side by side: the same numbers, no graphs on the CPU
    assert km["many_runs"] == 3 and km["many_same_numbers"] is True and km["many_graph_captures"] == 0
    assert km["many_serial_ms"] > 0 and km["many_side_by_side_ms"] > 0 and len(km["many_iterations"]) == 3
    none, cl = res["strategies"]["none"], res["strategies"]["cl"]
    assert none["buffer_ms"] == 0.0 and cl["buffer_ms"] > 0.0 and 0.0 < cl["buffer_share"] < 1.0
    assert (
        cl["rollout_graph_failed"] is None and cl["update_graph_failed"] is None
    )  # none asked for / on the CPU
    text = (prof / "profile_cl.txt").read_text()
    # one projection step after each of the drone PPO's gradient steps (agile_flight's: 10 epochs x 1 batch)
    grad_steps = next(line for line in text.splitlines() if "hooks/after_grad_step" in line)
    assert int(grad_steps.split()[-1]) == drone_ppo().num_epochs * drone_ppo().num_minibatches == 10
    assert (
        cl["profile/hooks/after_grad_step_ms"] > 0
        and cl["profile/update_ms"] > cl["profile/hooks/after_grad_step_ms"]
    )
    assert (prof / "trace_none.json.gz").stat().st_size > 0


def test_bench_kmeans_times_each_way_of_summing_and_checks_its_bits(tmp_path, capsys):
    """The torch-only k-means bench: a row per dimension and way of summing, with its time, seeding time, Lloyd
    iterations and whether the same clustering twice gave the same bits; bad sizes are one-line errors."""
    from apps.bench.kmeans import main

    out = tmp_path / "kmeans.json"
    main(
        ["--device", "cpu", "--points", "600", "--k", "6", "--dims", "8", "--repeats", "2", "--out", str(out)]
    )
    rows = json.loads(out.read_text())["results"]
    assert [(r["dim"], r["sums"]) for r in rows] == [(8, "sorted"), (8, "onehot")]
    assert all(
        r["same_bits"] and r["lloyd_iterations"] >= 1 and 0 < r["seeding_ms"] < r["select_ms"] for r in rows
    )
    assert "same bits twice: True" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--device", "cpu", "--points", "4", "--k", "6"])
