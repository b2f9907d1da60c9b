"""The quadruped bench apps run at tiny sizes on the CPU and write their JSON."""

import json


def test_bench_quadruped_writes_json(tmp_path):
    from apps.bench_quadruped import main

    out = tmp_path / "bench.json"
    main(["--device", "cpu", "--sizes", "4", "--min-time-s", "0.05", "--iterations", "1", "--ppo.num-steps-per-env",
          "4", "--env.terrain.num-rows", "2", "--env.terrain.types", "flat", "stairs_up", "--out", str(out)])  # fmt: skip
    res = json.loads(out.read_text())
    row = res["results"][0]
    assert res["device"] == "cpu" and row["num_envs"] == 4
    for key in ("physics", "env_step", "rollout", "iteration"):
        assert row[key] > 0
    assert row["physics"] >= row["iteration"]  # a training iteration does the physics and more
    assert row["env_step_over_physics"] == row["physics"] / row["env_step"]


def test_bench_rerun_quadruped_writes_json(tmp_path):
    from apps.bench_rerun import main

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
            "--out",
            str(out),
        ]
    )
    res = json.loads(out.read_text())
    assert res["task"] == "quadruped" and res["rrd_bytes"] > 0
    assert 0 < res["share"] < 1 and res["scene_ms"] > 0


def test_bench_grid_runs_drone_processes_side_by_side(tmp_path):
    """Two groups (1 and 2 runs of 8 drones, 4 iterations, 1 warm-up): every run's iteration holds 8 x 20
    env-steps, the aggregate of two runs counts both, and the physics floor is measured at 2 x 8 envs."""
    import json

    from apps.bench_grid import main

    out = tmp_path / "grid.json"
    main(["--task", "drone", "--runs", "1", "2", "--num-envs", "8", "--iterations", "4", "--warmup", "1",
          "--device", "cpu", "--out", str(out), "--", "--track", "circle", "--ppo.num-steps-per-env", "20"])  # fmt: skip
    res = json.loads(out.read_text())
    assert [r["runs"] for r in res["results"]] == [1, 2]
    for row in res["results"]:
        assert len(row["per_run"]) == row["runs"]
        assert all(p["steps_per_iteration"] == 160 and p["iteration_s"] > 0 for p in row["per_run"])
        assert row["aggregate_env_steps_per_s"] > 0 and row["physics_env_steps_per_s"] > 0
        if row["overlapped"]:  # counted over a window in which both ran: at most the sum of their own rates
            assert row["aggregate_env_steps_per_s"] <= 1.5 * sum(p["env_steps_per_s"] for p in row["per_run"])


def test_bench_grid_pack_holds_the_runs_in_one_process(tmp_path):
    """--pack: two runs of 8 drones in one apps.train_pack process; each run's iteration holds 8 x 20 env-steps
    and both are counted in the aggregate."""
    import json

    from apps.bench_grid import main

    out = tmp_path / "pack.json"
    main(["--task", "drone", "--runs", "2", "--pack", "--num-envs", "8", "--iterations", "4", "--warmup", "1",
          "--device", "cpu", "--no-floor", "--out", str(out), "--", "--track", "circle",
          "--ppo.num-steps-per-env", "20"])  # fmt: skip
    res = json.loads(out.read_text())
    (row,) = res["results"]
    assert res["pack"] and row["runs"] == 2 and len(row["per_run"]) == 2
    assert all(p["steps_per_iteration"] == 160 for p in row["per_run"])
    assert row["overlapped"] and row["aggregate_env_steps_per_s"] > 0
