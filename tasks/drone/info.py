"""The drone-racing task's name, CLI and report metadata (``tasks.base.TaskInfo``): plain data, no simulator."""

from __future__ import annotations

from tasks.base import TaskInfo

INFO = TaskInfo(
    name="drone",
    app="apps.train_drone",
    owns=lambda data: "track" in data,
    progress_keys={
        "success": "eval/success_rate",
        "lap_s": "eval/lap_time",
        "isb": "buffer/isb_start_fraction",
    },
    report_metrics=(
        ("eval/success_rate", "success rate"),
        ("eval/lap_time", "lap time [s]"),
        ("eval/return", "validation return"),
    ),
    training_curves=(("train/episode_length", "training episode length [steps]"),),
    diagnostics=(
        ("train/episode_return", "training return", None),
        ("train/success_rate", "successful episodes", None),
        ("buffer/isb_start_fraction", "ISB starts", None),
        ("buffer/isb_prob", "p in force", None),
        ("buffer/falls_per_1k_steps_nominal", "crashes/1k steps nominal", None),
        ("buffer/falls_per_1k_steps_restarted", "crashes/1k steps restarted", None),
        ("buffer/success_share_nominal", "laps / ended nominal", None),
        ("buffer/success_share_restarted", "laps / ended restarted", None),
    ),
    paper_results={"none": {"eval/success_rate": (0.2, None)}, "cl": {"eval/success_rate": (0.9, None)}},
    paper_note="paper: Split-S, 10 seeds; its success rate is the share of seeds whose policy completes a lap "
    "(Sec. V), ours the share of evaluation envs (the mean over seeds of it); 'seeds completing the lap' "
    "counts ours the paper's way (a seed counts at success >= 0.5).",
    seed_share=("eval/success_rate", "seeds completing the lap"),
    paper_protocol=lambda data: data.get("track") == "split_s" and data.get("track_data") is None,
    final_note="success_rate: the share of validation drones that complete a lap from the start; lap_time: their "
    "mean lap [s], nan when none did; episode_length in 20 ms policy steps",
)
