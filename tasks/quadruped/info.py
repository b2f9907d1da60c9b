"""The quadruped task's name, CLI and report metadata (``tasks.base.TaskInfo``), with the paper's Table I: plain
data, no simulator (the terrain module it reads is numpy only)."""

from __future__ import annotations

from sim.quadruped.terrain import KNOWN_TYPES, TerrainConfig
from tasks.base import TaskInfo

PAPER_TABLE_I = {  # validation reward Overall / Easy / Hard, 5 seeds (Messikommer et al. 2024, Table I)
    method: dict(zip(("eval/return", "eval/return_easy", "eval/return_hard"), cells, strict=True))
    for method, cells in {
        "none": ((9.21, 0.43), (10.19, 0.46), (7.62, 0.44)),
        "random": ((9.58, 0.36), (10.45, 0.35), (8.14, 0.43)),
        "obs": ((10.40, 0.33), (11.13, 0.30), (9.19, 0.38)),
        "cl": ((10.90, 0.15), (11.81, 0.08), (9.46, 0.36)),
    }.items()
}


def paper_protocol(data: dict) -> bool:
    """Whether a run's config.json (as a dict) has Table I's setting: our field of one column per default type
    (layout ``columns``), the robots starting from its middle. Other layouts and spawns are the regime study's:
    the paper's figures do not belong beside them."""
    env = data.get("env", {})
    terrain = env.get("terrain", {})
    default = TerrainConfig()
    return (
        terrain.get("layout", default.layout) == "columns"
        and tuple(terrain.get("types", default.types)) == default.types
        and env.get("spawn", "middle") == "middle"
    )


INFO = TaskInfo(
    name="quadruped",
    app="apps.train_quadruped",
    owns=lambda data: "track" not in data,
    paper_protocol=paper_protocol,
    progress_keys={
        "easy": "eval/return_easy",
        "hard": "eval/return_hard",
        "isb": "buffer/isb_start_fraction",
    },
    report_metrics=(("eval/return", "Overall"), ("eval/return_easy", "Easy"), ("eval/return_hard", "Hard")),
    report_groups=tuple((f"eval/return_{kind}", kind.replace("_", " ")) for kind in KNOWN_TYPES),
    training_curves=(
        ("env/terrain_level", "mean terrain level"),
        ("train/episode_length", "episode length [steps]"),
    ),
    diagnostics=(
        ("train/episode_return", "training return", None),
        ("train/rewarded_step_share", "rewarded steps", None),
        ("buffer/isb_start_fraction", "ISB starts", None),
        ("buffer/filter_kept", "V's filter kept", None),
        ("env/off_field", "off field / ended", "train/episodes"),
        ("train/nonfinite_resets", "diverged / ended", "train/episodes"),
        *[
            (f"buffer/{share}_share/{kind}", f"{who} on {kind.replace('_', ' ')}", None)
            for kind in ("stairs_up", "rough_slope")
            for share, who in (("isb", "picks"), ("visited", "V"))
        ],
        ("buffer/visited", "V's size", None),
        ("buffer/isb_prob", "p in force", None),
        ("buffer/reward_per_step_nominal", "reward/step nominal", None),
        ("buffer/reward_per_step_restarted", "reward/step restarted", None),
        ("buffer/falls_per_1k_steps_nominal", "falls/1k steps nominal", None),
        ("buffer/falls_per_1k_steps_restarted", "falls/1k steps restarted", None),
        ("buffer/visited_reach_mean", "V's reach [m]", None),
        ("buffer/isb_reach_mean", "picks' reach [m]", None),
    ),
    paper_results=PAPER_TABLE_I,
    final_note="validation return: the dt-scaled reward of one 20 s episode per robot; standing still scores ~6.2, a "
    "policy trained on a GPU (1024 robots, 2000 iterations) ~21; success_rate: robots that walk the 20 s "
    "without a base contact; episode_length in 20 ms policy steps",
    paper_note="paper: Table I, mean ± std over 5 seeds at iteration 2000. Our validation sums the dt-scaled reward "
    "over 20 s episodes, so the absolute scale differs; compare ratios and the order of the methods.",
)
