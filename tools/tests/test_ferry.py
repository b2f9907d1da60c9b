"""tools/ferry.py: a grid's unfinished runs leave one machine in numbered parts, a few per call, and arrive
on the next one byte for byte; finished runs stay behind, a missing part is named, a newer local run is kept."""

import json
import os
from pathlib import Path

import pytest

from tools import ferry


def _run(grid: Path, name: str, done: int, target: int, checkpoint_bytes: int = 0) -> Path:
    run = grid / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"iterations": target}))
    (run / "metrics.jsonl").write_text(
        "".join(json.dumps({"iteration": i}) + "\n" for i in range(1, done + 1))
    )
    (run / "train.log").write_text(f"{name} log\n")
    if checkpoint_bytes:
        (run / "checkpoint.pt").write_bytes(
            os.urandom(checkpoint_bytes)
        )  # incompressible, like float weights
        (run / "checkpoint.prev.pt").write_bytes(b"older")
    return run


def test_unfinished_runs_travel_in_parts_and_arrive_unchanged(tmp_path):
    grid, work, dest = tmp_path / "grid", tmp_path / "work", tmp_path / "out"
    _run(grid, "none_s0", 2000, 2000, 1000)  # finished: its metrics come back with the grid's tarball
    a = _run(grid, "random_s0", 700, 2000, 150_000)
    b = _run(grid, "cl_s0", 700, 2000, 150_000)
    _run(grid, "obs_s0", 0, 2000)  # never checkpointed: starts afresh anyway
    assert [r.name for r in ferry.unfinished_runs(grid)] == ["cl_s0", "random_s0"]
    (dest / "call1").mkdir(parents=True)
    (dest / "call1" / "grid_runs.tgz").write_bytes(b"x" * 50_000)  # what the call brings back already
    first = ferry.ferry_out(grid, dest / "call1", 100_000, work, max_files=8, max_bytes=260_000)
    rest = ferry.ferry_out(grid, dest / "call2", 100_000, work, max_files=8, max_bytes=260_000)  # the rest
    assert len(first) == 2 and len(rest) == 2  # ~300 kB in 100 kB parts; 2 fit beside the 50 kB file
    assert ferry.ferry_out(grid, dest / "call3", 100_000, work) == []  # everything sent
    (again,) = ferry.ferry_out(grid, dest / "call4", 100_000, work, resend=(2,))  # a part lost on the way
    assert again.read_bytes() == first[1].read_bytes()
    folders = ferry.sort_parts([dest / "call1", dest / "call2"], tmp_path / "carry", 3)
    assert [len(list(f.iterdir())) for f in folders] == [3, 1]
    new = tmp_path / "next"
    assert ferry.ferry_in(new, folders) == ["cl_s0", "random_s0"]
    for run in (a, b):
        for name in ("checkpoint.pt", "metrics.jsonl", "config.json", "train.log"):
            assert (new / run.name / name).read_bytes() == (run / name).read_bytes()
        assert not (new / run.name / "checkpoint.prev.pt").exists()
    assert not (new / "none_s0").exists()


def test_a_missing_part_is_named_and_a_newer_local_run_is_kept(tmp_path, capsys):
    grid, work = tmp_path / "grid", tmp_path / "work"
    _run(grid, "cl_s0", 300, 2000, 150_000)
    _run(grid, "random_s0", 300, 2000, 1000)
    parts = ferry.ferry_out(grid, tmp_path / "out", 60_000, work)
    assert len(parts) >= 3  # ~160 kB of tar
    parts[1].unlink()
    with pytest.raises(ValueError, match=rf"parts \[2\] of {len(parts)} missing"):
        ferry.ferry_in(tmp_path / "next", [tmp_path / "out"])
    parts = ferry.ferry_out(grid, tmp_path / "again", 60_000, tmp_path / "work2")
    here = tmp_path / "warm"
    _run(here, "cl_s0", 400, 2000, 10)  # this machine went on further
    assert ferry.ferry_in(here, [tmp_path / "again"]) == ["random_s0"]
    assert "cl_s0 kept (here at iteration 400, carried 300)" in capsys.readouterr().out
    assert (here / "cl_s0" / "checkpoint.pt").stat().st_size == 10


def test_a_changed_run_is_packed_again(tmp_path):
    grid, work = tmp_path / "grid", tmp_path / "work"
    run = _run(grid, "cl_s0", 300, 2000, 5000)
    (before,) = ferry.ferry_out(grid, tmp_path / "o1", 100_000, work)
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"iteration": 301}) + "\n" + '{"iteration": 30')  # then a torn line (SIGKILL)
    (run / "checkpoint.pt").write_bytes(os.urandom(5000))
    assert ferry.last_iteration(run) == 301
    (after,) = ferry.ferry_out(grid, tmp_path / "o2", 100_000, work)
    assert before.name != after.name  # a new packing (digest), sent from its first part
    with pytest.raises(ValueError, match="different packings"):
        ferry.complete_set([tmp_path / "o1", tmp_path / "o2"])
