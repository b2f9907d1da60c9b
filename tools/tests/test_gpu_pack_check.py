"""tools.same_runs and tools/gpu/gpu_pack_check.sh: a pack's interleaved updates against one after another, and its
eager rollout against the rollout graph (on the CPU the plumbing: the graph variant reaches its runs and stays
eager, with a note)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools import same_runs

pytestmark = pytest.mark.slow  # the pack check script's CPU grids

ROOT = Path(__file__).resolve().parents[2]


def _grid(root: Path, runs: dict[str, list[dict]]) -> Path:
    for name, records in runs.items():
        (root / name).mkdir(parents=True)
        (root / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return root


def test_same_runs_leaves_out_wall_clock_figures_and_names_what_differs(tmp_path):
    line = {"iteration": 1, "loss/kl": 0.01, "time/update_s": 0.5, "buffer/select_s": 0.1}
    a = _grid(tmp_path / "a", {"none_s0": [line, {**line, "iteration": 2}], "cl_s2": [line]})
    b = _grid(
        tmp_path / "b",
        {"none_s0": [{**line, "time/update_s": 9.0}, {**line, "iteration": 2}], "cl_s2": [line]},
    )
    assert same_runs.compare(a, b) == {"cl_s2": "same", "none_s0": "same"}
    assert same_runs.main([str(a), str(b)]) == 0
    c = _grid(tmp_path / "c", {"none_s0": [line, {**line, "iteration": 2, "loss/kl": 0.02}]})
    assert same_runs.compare(a, c) == {
        "cl_s2": f"missing in {c}",
        "none_s0": "differs from iteration 2 in loss/kl",
    }
    assert same_runs.main([str(a), str(c)]) == 1
    assert same_runs.main([str(tmp_path / "none"), str(b)]) == 1  # no runs at all is no agreement


def _pack_check(tmp_path: Path, **extra: str) -> subprocess.CompletedProcess:
    flags = (
        "--track circle --num-envs 8 --ppo.num-steps-per-env 20 --eval-every 0 --isb-size 16 --num-clusters 4 "
        "--visited-capacity 500 --cl-num-segments 8 --cl-min-len 4"
    )
    env = {
        **os.environ,
        "OUT": str(tmp_path / "out"),
        "PACK_CHECK_DEVICE": "cpu",
        "PACK_CHECK_ITERATIONS": "3",
        "PACK_CHECK_ARGS": flags,
        "PACK_CHECK_WORK": str(tmp_path / "work"),
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache/warp")),
        **extra,
    }
    return subprocess.run(
        ["bash", "tools/gpu/gpu_pack_check.sh"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_pack_check_finds_interleaved_and_serial_updates_equal_on_the_cpu(tmp_path):
    res = _pack_check(tmp_path)
    log = res.stdout + res.stderr
    assert res.returncode == 0, log[-3000:]
    for name in ("none_s0", "random_s1", "cl_s2"):
        assert f"{name}: same" in log
        assert len((tmp_path / "work" / "serial" / name / "metrics.jsonl").read_text().splitlines()) == 3
    assert "pack check: interleaved == serial" in log


def test_the_rollout_graph_check_compares_the_eager_rollout_twice_and_with_the_graph(tmp_path):
    res = _pack_check(tmp_path, PACK_CHECK="rollout-graph", PACK_CHECK_RUNS="random_s0 cl_s1")
    log = res.stdout + res.stderr
    assert res.returncode == 0, log[-3000:]
    assert "pack check: eager == eager_again" in log and "pack check: eager == graph" in log
    for name in ("random_s0", "cl_s1"):
        assert f"{name}: same" in log
        assert len((tmp_path / "work" / "graph" / name / "metrics.jsonl").read_text().splitlines()) == 3
    graph = (tmp_path / "work" / "graph.log").read_text()
    assert (
        "the rollout graph needs CUDA" in graph
        and "the rollout graph" not in (tmp_path / "work" / "eager.log").read_text()
    )  # --rollout-graph reached the graph variant's runs only
    bad = _pack_check(tmp_path, PACK_CHECK="graphs")
    assert bad.returncode == 2 and "PACK_CHECK must be updates or rollout-graph" in bad.stdout
