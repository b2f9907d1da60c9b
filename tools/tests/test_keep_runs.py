"""tools.keep_runs: a brought-back grid_runs.tgz into docs/data's form, whole runs only."""

import io
import json
import tarfile

import pytest

from learn.io import read_metrics
from tools.keep_runs import keep, main


def _metrics(iterations) -> bytes:
    return "".join(json.dumps({"iteration": i, "eval/return": 0.5 * i}) + "\n" for i in iterations).encode()


def _archive(path, runs: dict[str, tuple[int, bytes]]):
    """grid_runs.tgz as tools/gpu/gpu_grid.sh packs it: GRID/<run>/{config.json,metrics.jsonl}."""
    with tarfile.open(path, "w:gz") as tar:
        for name, (target, metrics) in runs.items():
            for file, data in (
                ("config.json", json.dumps({"iterations": target}).encode()),
                ("metrics.jsonl", metrics),
            ):
                info = tarfile.TarInfo(f"grid_d2/{name}/{file}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return path


def test_whole_runs_are_kept_compacted_and_the_same_metrics_give_the_same_bytes(tmp_path):
    archive = _archive(
        tmp_path / "grid_runs.tgz", {"none_s5": (3, _metrics([1, 2, 3])), "cl_s5": (2, _metrics([1, 2]))}
    )
    assert keep(archive, tmp_path / "data") == ["cl_s5", "none_s5"]
    kept = tmp_path / "data" / "none_s5"
    assert json.loads((kept / "config.json").read_text()) == {"iterations": 3}
    assert sorted(p.name for p in kept.iterdir()) == ["config.json", "metrics.jsonl.xz"]
    assert read_metrics(kept / "metrics.jsonl") == [
        json.loads(line) for line in _metrics([1, 2, 3]).splitlines()
    ]
    first = (kept / "metrics.jsonl.xz").read_bytes()
    keep(archive, tmp_path / "again")
    assert (tmp_path / "again" / "none_s5" / "metrics.jsonl.xz").read_bytes() == first  # no timestamp inside


def test_an_unfinished_or_gappy_run_is_refused_and_nothing_is_written(tmp_path):
    archive = _archive(
        tmp_path / "a.tgz", {"cl_s4": (2000, _metrics(range(1, 1505))), "none_s0": (2, _metrics([1, 2]))}
    )
    with pytest.raises(ValueError, match="cl_s4: unfinished, at iteration 1504 of 2000"):
        keep(archive, tmp_path / "data")
    assert not (tmp_path / "data").exists()  # the whole none_s0 was not written either: checks come first
    assert keep(archive, tmp_path / "data", ["none_s0"]) == ["none_s0"]
    gappy = _archive(tmp_path / "b.tgz", {"obs_s1": (3, _metrics([1, 3, 4]))})
    with pytest.raises(ValueError, match="obs_s1: its metrics are not iterations 1, 2"):
        keep(gappy, tmp_path / "data")


def test_a_kept_run_is_overwritten_only_with_replace_and_bad_input_is_one_line(tmp_path, capsys):
    archive = _archive(tmp_path / "a.tgz", {"random_s1": (1, _metrics([1]))})
    main([str(archive), str(tmp_path / "data")])
    assert "kept 1 runs" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=r"random_s1 exists \(--replace"):
        main([str(archive), str(tmp_path / "data")])
    (tmp_path / "data" / "random_s1" / "metrics.jsonl.gz").write_bytes(b"an older form")
    main([str(archive), str(tmp_path / "data"), "--replace"])
    assert not (tmp_path / "data" / "random_s1" / "metrics.jsonl.gz").exists()  # it would shadow the new one
    with pytest.raises(SystemExit, match=r"not in .*: cl_s9 \(it holds random_s1\)"):
        main([str(archive), str(tmp_path / "data"), "--runs", "cl_s9"])
    with pytest.raises(SystemExit, match="error: no archive"):
        main([str(tmp_path / "missing.tgz"), str(tmp_path / "data")])


def test_a_runs_provenance_comes_along_where_the_archive_has_it(tmp_path):
    archive = _archive(tmp_path / "a.tgz", {"cl_s0": (1, _metrics([1]))})
    with tarfile.open(archive, "r:gz") as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    record = b'{"card": "NVIDIA H200", "commit": "750b5dd"}\n'
    with tarfile.open(archive, "w:gz") as tar:
        for m, data in [*members, (tarfile.TarInfo("grid_d2/cl_s0/provenance.jsonl"), record)]:
            m.size = len(data)
            tar.addfile(m, io.BytesIO(data))
    keep(archive, tmp_path / "data")
    assert (tmp_path / "data" / "cl_s0" / "provenance.jsonl").read_bytes() == record
