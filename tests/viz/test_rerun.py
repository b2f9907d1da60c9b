"""Training recordings read back with Rerun's own reader: what was logged, per iteration."""

from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from apps.train_drone import DroneTrainConfig, drone_ppo, run_drone
from apps.view_clusters import find_recording
from apps.view_clusters import main as view_main
from buffer.isb import BufferConfig
from learn.io import read_metrics
from viz.recording import Recording


def column(store, entity, component):
    """{iteration: list of values} of one component of an entity (static data under key None)."""
    out = {}
    for ch in store.stream().filter(content=entity, components=component):
        rb = ch.to_record_batch()
        its = rb.column("iteration").to_pylist() if "iteration" in rb.schema.names else [None] * rb.num_rows
        for it, v in zip(its, rb.column(component).to_pylist(), strict=True):
            out[it] = v
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rr")
    ppo = drone_ppo()
    ppo.num_steps_per_env = 40
    isb = BufferConfig(
        buffer="cl",
        isb_size=32,
        num_clusters=8,
        visited_capacity=4000,
        only_nominal_starts=True,
        cl_num_segments=32,
        cl_min_len=8,
        isb_log_every=0,
    )
    cfg = DroneTrainConfig(
        device="cpu",
        num_envs=32,
        iterations=4,
        track="circle",
        out=out,
        eval_every=2,
        num_eval_envs=8,
        progress=False,
        ppo=ppo,
        isb=isb,
        rerun=Path("train.rrd"),
        rerun_every=2,
    )
    run_drone(cfg)
    return out, RrdReader(str(out / "train.rrd")).stream().collect()


def test_isb_points_per_logged_iteration(recorded):
    _, store = recorded
    pos = column(store, "/buffer/isb", "Points3D:positions")
    ids = column(store, "/buffer/isb", "Points3D:class_ids")
    assert sorted(pos) == [2, 4]  # every --rerun-every iterations
    for it in pos:
        assert len(pos[it]) == 32  # N
        assert min(ids[it]) >= 0 and max(ids[it]) < 8  # cluster ids in [0, K)
    centers = column(store, "/embedding/centers", "Points2D:positions")
    assert all(len(c) == 8 for c in centers.values())
    assert all(len(v) == 32 for v in column(store, "/embedding/isb", "Points2D:positions").values())


def test_scene_trajectories_scalars_and_blueprint(recorded):
    out, store = recorded
    gates = column(store, "/scene/gates", "Boxes3D:centers")
    assert len(gates[None]) == 4  # the circle track, static
    strips = column(store, "/buffer/trajectories", "LineStrips3D:strips")
    assert strips and all(1 <= len(s) <= 8 for s in strips.values())
    returns = column(store, "/metrics/train_return", "Scalars:scalars")
    logged = [r["iteration"] for r in read_metrics(out / "metrics.jsonl") if "train/episode_return" in r]
    assert sorted(returns) == logged and len(logged) >= 3  # every iteration in which an episode ended
    success = column(store, "/metrics/success_rate", "Scalars:scalars")
    assert sorted(success) == [2, 4] and all(0.0 <= v[0] <= 1.0 for v in success.values())
    assert RrdReader(str(out / "train.rrd")).blueprints()
    assert find_recording(out) == out / "train.rrd"


def test_view_clusters_prints_the_recording(recorded, capsys):
    out, _ = recorded
    view_main([str(out), "--print-path"])
    assert capsys.readouterr().out.strip() == str(out / "train.rrd")
    with pytest.raises(SystemExit):
        view_main([str(out / "nothing-here"), "--print-path"])


def test_a_failing_recording_is_reported_once_and_ignored(tmp_path, capsys):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    rec = Recording(blocker / "x.rrd")  # its folder cannot be created
    rec.set_time("iteration", 1)
    rec.scalar("metrics/x", 1.0)  # no-ops after the failure
    rec.close()
    assert capsys.readouterr().out.count("failed") == 1
    assert rec.failed


def test_training_goes_on_when_the_recording_cannot_be_written(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    ppo = drone_ppo()
    ppo.num_steps_per_env = 20
    cfg = DroneTrainConfig(
        device="cpu",
        num_envs=8,
        iterations=2,
        track="circle",
        out=tmp_path / "run",
        eval_every=0,
        progress=False,
        ppo=ppo,
        rerun=blocker / "x.rrd",
        rerun_every=1,
    )
    run_drone(cfg)
    assert capsys.readouterr().out.count("recording") == 1
    assert (tmp_path / "run" / "checkpoint.pt").exists()


def test_bodies_move_along_the_isb_trajectories_of_a_snapshot(recorded):
    """The drone's body along the first ISB trajectories of each logged iteration: its transforms on the step
    timeline, at the iteration of the snapshot, where the trajectory's positions are."""
    _, store = recorded
    rows = []
    for ch in store.stream().filter(
        content="/buffer/bodies/traj0/body", components="Transform3D:translation"
    ):
        rb = ch.to_record_batch()
        rows += zip(
            rb.column("iteration").to_pylist(),
            rb.column("step").to_pylist(),
            rb.column("Transform3D:translation").to_pylist(),
            strict=True,
        )
    assert rows and {it for it, _, _ in rows} <= {2, 4}
    first = sorted(r for r in rows if r[0] == rows[0][0])
    assert [s for _, s, _ in first] == list(range(len(first)))  # one frame per policy step from the start
    strip = column(store, "/buffer/trajectories", "LineStrips3D:strips")[rows[0][0]][0]
    assert first[0][2][0] == pytest.approx(strip[0], abs=1e-5)  # the body starts where the trajectory does


def test_view_clusters_opens_the_training_recording_not_a_newer_play_one(tmp_path):
    """The README's own `apps.play RUN --rerun play.rrd` writes a newer .rrd into the run; the run's config names
    train.rrd, and that is the one to open. Without a config (or a named file) the newest .rrd is taken."""
    import json
    import os

    (tmp_path / "config.json").write_text(json.dumps({"rerun": "train.rrd"}))
    (tmp_path / "train.rrd").write_bytes(b"t")
    (tmp_path / "play.rrd").write_bytes(b"p")
    os.utime(tmp_path / "train.rrd", (1, 1))
    assert find_recording(tmp_path) == tmp_path / "train.rrd"
    (tmp_path / "config.json").write_text(json.dumps({"rerun": None}))
    assert find_recording(tmp_path) == tmp_path / "play.rrd"
