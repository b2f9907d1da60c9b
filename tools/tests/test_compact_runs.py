"""tools.compact_runs: docs/data's metrics small, the validation figures exact, everything still readable."""

import gzip
import json
import lzma

import pytest

from learn.io import read_metrics
from tools.compact_runs import compact_metrics, main

RECORD = {
    "iteration": 7,
    "env_steps": 172032,
    "eval/return": 20.123456789012345,
    "train/episode_return": 3.14159265358979,
    "loss/kl": 0.000123456789,
    "time/rollout_s": 1234.5678,
    "buffer/cl_loss": None,
}


def test_floats_keep_four_significant_digits_and_validation_figures_all_of_theirs():
    (back,) = [json.loads(line) for line in lzma.decompress(compact_metrics([RECORD])).decode().splitlines()]
    assert back == {
        "iteration": 7,
        "env_steps": 172032,
        "eval/return": 20.123456789012345,  # the tables' input, exact
        "train/episode_return": 3.142,
        "loss/kl": 0.0001235,
        "time/rollout_s": 1235.0,
        "buffer/cl_loss": None,
    }
    assert compact_metrics([RECORD]) == compact_metrics([dict(RECORD)])  # the same bytes every time


def test_a_grid_folder_is_compacted_in_place_and_reads_back(tmp_path, capsys):
    run = tmp_path / "grid" / "cl_s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    lines = "".join(json.dumps({**RECORD, "iteration": i}) + "\n" for i in (1, 2))
    (run / "metrics.jsonl.gz").write_bytes(gzip.compress(lines.encode()))
    (tmp_path / "grid" / "notes").mkdir()  # not a run: left alone
    main([str(tmp_path / "grid")])
    assert "1 runs" in capsys.readouterr().out
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "metrics.jsonl.xz"]
    records = read_metrics(run / "metrics.jsonl")
    assert [r["iteration"] for r in records] == [1, 2] and records[0]["train/episode_return"] == 3.142
    main([str(tmp_path / "grid")])  # again: the same file
    assert read_metrics(run / "metrics.jsonl") == records
    with pytest.raises(SystemExit, match="error: not a folder"):
        main([str(tmp_path / "nowhere")])
