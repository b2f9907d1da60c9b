"""The grid runner on CPU with tiny drone runs: parallel processes, resume of unfinished runs, no rework."""

import pytest

from apps.experiment import main, method_flags
from learn.io import read_metrics

TINY = ["--", "--device", "cpu", "--track", "circle", "--num-envs", "8", "--ppo.num-steps-per-env", "16",
        "--eval-every", "0", "--save-every", "1", "--num-clusters", "4", "--isb-size", "8"]  # fmt: skip


def test_method_flags():
    assert method_flags("cl+argpartition") == ["--buffer", "cl", "--cl-authors-argpartition"]
    assert method_flags("cl+allanchors") == ["--buffer", "cl", "--cl-anchors", "all"]
    assert method_flags("random+accumulate") == ["--buffer", "random", "--isb-mode", "accumulate"]
    for bad in ("bogus", "none+accumulate", "obs+argpartition", "random+allanchors", "cl+nope"):
        with pytest.raises(ValueError):
            method_flags(bad)


def test_grid_runs_in_parallel_resumes_and_skips_finished(tmp_path, capsys):
    out = tmp_path / "grid"
    base = [
        "--task",
        "drone",
        "--methods",
        "none",
        "random",
        "--seeds",
        "0",
        "--parallel",
        "2",
        "--out",
        str(out),
    ]
    main([*base, "--iterations", "2", *TINY])
    for name in ("none_s0", "random_s0"):
        assert [r["iteration"] for r in read_metrics(out / name / "metrics.jsonl")] == [1, 2]
    assert capsys.readouterr().out.count(": start") == 2
    main([*base, "--iterations", "3", *TINY])  # both unfinished for 3 iterations: resumed, not restarted
    assert capsys.readouterr().out.count(": resume") == 2
    for name in ("none_s0", "random_s0"):
        assert [r["iteration"] for r in read_metrics(out / name / "metrics.jsonl")] == [1, 2, 3]
    stamp = (out / "none_s0" / "checkpoint.pt").stat().st_mtime_ns
    main([*base, "--iterations", "3", *TINY])
    assert capsys.readouterr().out.count(": finished") == 2
    assert (out / "none_s0" / "checkpoint.pt").stat().st_mtime_ns == stamp


def test_bad_grid_is_rejected(tmp_path):
    with pytest.raises(SystemExit, match="unknown method"):
        main(["--methods", "nope", "--out", str(tmp_path)])
