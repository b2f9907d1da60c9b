"""apps.report --maps: top-down maps of V's states and the ISB's picks from a run's snapshots."""

import json

import numpy as np

from apps.report import main
from viz.maps import draw_maps, terrain_config


def _run(root, name, buffer, seed, snapshots):
    d = root / name
    (d / "isb").mkdir(parents=True)
    terrain = {"layout": "legged_gym", "num_rows": 2, "num_cols": 5, "proportions": [0.2, 0.2, 0.2, 0.2, 0.2]}
    (d / "config.json").write_text(
        json.dumps({"seed": seed, "isb": {"buffer": buffer}, "env": {"terrain": terrain}})
    )
    rows = [{"iteration": i, "train/episode_return": 1.0} for i in (1, 2)] + [
        {"iteration": 2, "eval/return": 1.0}
    ]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    for it in snapshots:
        np.savez(
            d / "isb" / f"iter_{it:06d}.npz",
            positions=np.full((4, 3), 30.0),
            visited_positions=np.full((8, 3), 31.0),
            labels=np.zeros(4),
            iteration=it,
        )
    return d


def test_maps_need_a_snapshot_and_take_the_runs_terrain(tmp_path):
    a = _run(tmp_path, "random_s0", "random", 0, [2])
    cfg = terrain_config(a)
    assert (cfg.layout, cfg.num_cols, cfg.proportions) == ("legged_gym", 5, (0.2, 0.2, 0.2, 0.2, 0.2))
    assert not draw_maps({"random": [a]}, [7], tmp_path / "none.png") and not (tmp_path / "none.png").exists()
    assert draw_maps({"random": [a]}, [2], tmp_path / "m.png")
    assert (tmp_path / "m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_draws_the_maps_of_the_isb_runs_only(tmp_path):
    _run(tmp_path, "random_s0", "random", 0, [2])
    _run(tmp_path, "none_s0", "none", 0, [])
    out = tmp_path / "report"
    main([str(tmp_path), "--out", str(out), "--maps", "2"])
    assert (out / "quadruped_maps.png").exists() and "![quadruped](quadruped_maps.png)" in (
        out / "summary.md"
    ).read_text()
    main(
        [str(tmp_path), "--out", str(tmp_path / "r2"), "--maps", "9"]
    )  # no snapshot there: no maps, no error
    assert not (tmp_path / "r2" / "quadruped_maps.png").exists()
