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
