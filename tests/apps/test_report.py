"""apps.report over synthetic run directories: grouping by method, mean/std over seeds, curves written."""

import json
from pathlib import Path

import pytest

from apps.report import find_runs, main, summarise


def fake_run(root, name, task, buffer, seed, finals, **isb):
    d = root / name
    d.mkdir(parents=True)
    cfg = {"seed": seed, "isb": {"buffer": buffer, **isb}}
    if task == "drone":
        cfg["track"] = "split_s"
    (d / "config.json").write_text(json.dumps(cfg))
    lines = []
    for it in (1, 50, 100):
        rec = {"iteration": it, "train/episode_length": 10.0 * it}
        if it % 50 == 0:
            frac = it / 100
            for k, v in finals.items():
                rec[k] = v * frac
        lines.append(json.dumps(rec))
    (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return d


@pytest.fixture
def grid(tmp_path):
    for seed, (o, e, h) in enumerate([(9.0, 10.0, 8.0), (11.0, 12.0, 10.0)]):
        fake_run(
            tmp_path,
            f"q_cl_{seed}",
            "quadruped",
            "cl",
            seed,
            {"eval/return": o, "eval/return_easy": e, "eval/return_hard": h},
        )
    fake_run(
        tmp_path,
        "q_none_0",
        "quadruped",
        "none",
        0,
        {"eval/return": 5.0, "eval/return_easy": 6.0, "eval/return_hard": 4.0},
    )
    finals = {"eval/success_rate": 0.5, "eval/lap_time": 10.0, "eval/return": 20.0}
    fake_run(
        tmp_path, "d_cl_acc", "drone", "cl", 0, finals, isb_mode="accumulate", cl_authors_argpartition=True
    )
    return tmp_path


def test_summary_groups_methods_and_averages_seeds(grid):
    s = summarise(find_runs([grid]))
    cl = s["quadruped"]["cl"]
    assert cl["eval/return"]["mean"] == pytest.approx(10.0)
    assert cl["eval/return"]["std"] == pytest.approx(1.0)
    assert cl["eval/return_hard"]["n"] == 2 and cl["eval/return_hard"]["iteration"] == 100
    assert list(s["quadruped"]) == ["none", "cl"]  # the paper's method order
    assert s["drone"]["cl+accumulate+argpartition"]["eval/success_rate"]["mean"] == pytest.approx(0.5)


def test_report_writes_table_and_curves(grid, tmp_path):
    out = tmp_path / "report"
    main([str(grid), "--out", str(out)])
    md = (out / "summary.md").read_text()
    assert "| cl | 10.000 ± 1.000 | 11.000 ± 1.000 | 9.000 ± 1.000 | 2 | 100 |" in md
    for name in (
        "quadruped_return.png",
        "quadruped_return_hard.png",
        "drone_success_rate.png",
        "quadruped_train_episode_length.png",
    ):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert not (out / "quadruped_train_terrain_level.png").exists()  # no run logged a terrain level
    assert "![quadruped](quadruped_train_episode_length.png)" in md
    assert json.loads((out / "summary.json").read_text())["quadruped"]["none"]["eval/return"]["mean"] == 5.0


def test_the_report_names_the_cards_and_code_its_runs_were_trained_on(grid, tmp_path):
    """Two quadruped runs recorded their starts (one resumed on another card, with uncommitted changes); the
    third and the drone run are from before provenance records."""
    from learn.provenance import append_start

    h100 = {"card": "NVIDIA H100 80GB HBM3", "commit": "d858539aaaa", "dirty": False}
    append_start(grid / "q_cl_0", h100)
    append_start(grid / "q_cl_1", h100)
    append_start(grid / "q_cl_1", {**h100, "card": "NVIDIA H200", "dirty": True})
    out = tmp_path / "report"
    main([str(grid), "--out", str(out)])
    md = (out / "summary.md").read_text()
    assert (
        "- quadruped: cards NVIDIA H100 80GB HBM3 (2), NVIDIA H200 (1); code d858539 (2); 1 run(s) with "
        "uncommitted changes; 1 run(s) from before provenance records" in md
    )
    assert "- drone: cards none recorded; code none recorded; 1 run(s) from before provenance records" in md
    assert json.loads((out / "provenance.json").read_text())["quadruped"]["unrecorded"] == 1


def test_a_figure_no_seed_has_is_a_dash(tmp_path):
    """A drone method none of whose evaluations completed a lap has no lap time: a dash, not 'nan ± nan'."""
    fake_run(tmp_path / "runs", "d_none_0", "drone", "none", 0, {"eval/success_rate": 0.0})
    out = tmp_path / "report"
    main([str(tmp_path / "runs"), "--out", str(out)])
    assert "| none | 0.000 | – | – | 0 / 1 | 1 | 100 |" in (out / "summary.md").read_text()


def test_no_runs_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit, match="no evaluated runs"):
        main([str(tmp_path)])


@pytest.mark.parametrize("suffix", [".gz", ".xz"])
def test_packed_metrics_read_like_plain_ones(grid, suffix):
    """docs/data keeps finished runs as metrics.jsonl.xz (older ones .gz): the report finds them and reads the same
    records."""
    import gzip
    import lzma

    pack = {".gz": gzip.compress, ".xz": lzma.compress}[suffix]
    plain = summarise(find_runs([grid]))
    for path in grid.rglob("metrics.jsonl"):
        path.with_name("metrics.jsonl" + suffix).write_bytes(pack(path.read_bytes()))
        path.unlink()
    assert summarise(find_runs([grid])) == plain
    assert plain["quadruped"]["cl"]["eval/return"]["mean"] == pytest.approx(10.0)


def test_paper_figures_beside_ours_and_the_order_check(grid, tmp_path):
    """The quadruped table carries Table I's figures; CL (10 ± 1, 2 seeds) above Vanilla (5, 1 seed) is
    undecided (one seed); with two Vanilla seeds it holds, and a third method inside CL's band breaks it."""
    from scipy.stats import ttest_ind

    from apps.report import ordering, ordering_line, welch_p

    out = tmp_path / "report"
    main([str(grid), "--out", str(out)])
    md = (out / "summary.md").read_text()
    assert "| paper Overall | paper Easy | paper Hard |" in md
    assert "| cl | 10.000 ± 1.000 | 11.000 ± 1.000 | 9.000 ± 1.000 | 2 | 100 | 10.900 ± 0.150 |" in md
    assert "| none | 5.000 | " in md  # one seed: its figure, no "± 0.000" that would read as no spread
    assert "The paper's order (cl > none): undecided, needs at least two seeds per method." in md
    assert (  # drone: success >= 0.5 counts the seed as completing the lap, the paper's success rate
        "| cl+accumulate+argpartition | 0.500 | 10.000 | 20.000 | 1 / 1 | 1 | 100 | – |" in md
    )
    assert "| seeds completing the lap | seeds | iteration | paper success rate |" in md
    s = summarise(find_runs([grid]))
    s["quadruped"]["none"]["eval/return"]["n"] = 2
    assert ordering(s["quadruped"], "eval/return")["holds"] is True
    s["quadruped"]["obs"] = {"eval/return": {"mean": 9.5, "std": 0.2, "n": 2, "iteration": 100}}
    result = ordering(s["quadruped"], "eval/return")
    assert result["methods"] == ["none", "obs", "cl"] and result["holds"] is False
    assert [(p["lower"], p["upper"], p["separated"]) for p in result["pairs"]] == [
        ("none", "obs", True),
        ("obs", "cl", False),
    ]
    # Welch's p from the summaries equals the test on the seeds themselves (the summaries' std has ddof 0)
    s["quadruped"]["none"]["eval/return"]["std"] = 0.5
    result = ordering(s["quadruped"], "eval/return")
    seeds = {"none": [4.5, 5.5], "obs": [9.3, 9.7], "cl": [9.0, 11.0]}
    for pair in result["pairs"]:
        raw = ttest_ind(seeds[pair["lower"]], seeds[pair["upper"]], equal_var=False).pvalue
        assert pair["welch_p"] == pytest.approx(raw, rel=1e-9)
    assert result["pairs"][1]["welch_p"] == pytest.approx(0.7049, abs=1e-4)
    line = ordering_line(result)
    assert line.endswith("Welch's t-test (two-sided) per pair: obs vs none p = 0.043, cl vs obs p = 0.7.")
    assert welch_p(s["quadruped"]["obs"]["eval/return"], {"mean": 1.0, "std": 0.0, "n": 1}) is None
    s["quadruped"]["obs"]["eval/return"]["iteration"] = 50
    assert (
        ordering(s["quadruped"], "eval/return")["undecided"]
        == "the methods' last evaluations are at different iterations"
    )
    assert json.loads((out / "paper_order.json").read_text())["quadruped"]["methods"] == ["none", "cl"]


def test_the_headline_figure_over_training_per_method(grid, tmp_path):
    """summary.md and progress.json: each method's mean ± std at the iterations every run evaluated, and its last
    mean against Vanilla's."""
    out = tmp_path / "report"
    main([str(grid), "--out", str(out)])
    md = (out / "summary.md").read_text()
    assert "| method | 50 | 100 | / none at 100 |" in md
    assert "| cl | 5.000 ± 0.500 | 10.000 ± 1.000 | 2.000 |" in md  # seeds 4.5 / 5.5 at 50, 9 / 11 at 100
    assert "| none | 2.500 | 5.000 | 1.000 |" in md  # one seed: no spread
    table = json.loads((out / "progress.json").read_text())["quadruped"]
    assert table["metric"] == "eval/return" and table["iterations"] == [50, 100]
    assert table["methods"]["cl"][1] == {"mean": 10.0, "std": 1.0, "n": 2}
    assert not (out / "progress_more.json").exists()
    main(
        [str(grid), "--out", str(out), "--over-training", "eval/return_hard"]
    )  # another metric, the same way
    md = (out / "summary.md").read_text()
    assert "Validation Hard over training" in md and "| cl | 4.500 ± 0.500 | 9.000 ± 1.000 | 2.250 |" in md
    more = json.loads((out / "progress_more.json").read_text())["eval/return_hard"]["quadruped"]
    assert more["metric"] == "eval/return_hard" and more["methods"]["none"][1]["mean"] == 4.0


def test_over_training_keeps_at_most_eight_evaluations_and_the_last():
    import numpy as np

    from apps.report import PROGRESS_COLUMNS, Run, progress

    its = np.arange(100, 2100, 100.0)  # 20 evaluations
    runs = [Run(Path(f"r{s}"), "quadruped", "none", s, {"eval/return": (its, its / 100 + s)}) for s in (0, 1)]
    table = progress(runs)["quadruped"]
    assert len(table["iterations"]) == PROGRESS_COLUMNS == 8
    assert table["iterations"][0] == 100 and table["iterations"][-1] == 2000
    assert [c["mean"] for c in table["methods"]["none"]] == [i / 100 + 0.5 for i in table["iterations"]]


def test_random_seeding_is_a_method_of_its_own():
    from apps.report import method_name

    assert method_name({"isb": {"buffer": "obs", "kmeans_seeding": "random"}}) == "obs+randomseeding"
    assert method_name({"isb": {"buffer": "cl", "kmeans_seeding": "kmeans++"}}) == "cl"
    assert method_name({"isb": {"buffer": "obs"}}) == "obs"  # runs saved before the option: k-means++


def test_over_training_skips_a_task_without_its_headline_figure_and_a_nan_vanilla():
    import numpy as np

    from apps.report import Run, progress, progress_markdown

    its = np.array([100.0, 200.0])
    easy_only = Run(Path("e"), "quadruped", "cl", 0, {"eval/return_easy": (its, its)})
    assert progress([easy_only]) == {}  # no run of the task logged eval/return: no table, no crash
    runs = [
        Run(Path("n"), "quadruped", "none", 0, {"eval/return": (its, np.array([1.0, np.nan]))}),
        Run(Path("c"), "quadruped", "cl", 0, {"eval/return": (its, its)}),
    ]
    lines = progress_markdown(progress(runs)["quadruped"], "Overall")
    assert lines[-1] == "| cl | 100.000 | 200.000 | – |"  # against a NaN Vanilla: no ratio


def test_training_figures_over_iteration_windows(tmp_path):
    """--windows 1 5 6 10: each run's window mean (or its sum per ended episode), then mean [min, max] over the
    seeds; a figure a method never logs (Vanilla's ISB starts) is a dash; the ISB's picks and V on stairs up sit
    beside each other; bad windows are a one-line error."""
    for seed, scale, off_from in ((0, 1.0, 6), (1, 2.0, 99)):
        d = tmp_path / f"cl_s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"seed": seed, "isb": {"buffer": "cl"}}))
        rows = [
            {
                "iteration": i,
                "train/episode_return": scale * i,
                "train/episodes": 2.0 * scale,
                "env/off_field": float(i >= off_from),
                "buffer/isb_start_fraction": 0.8,
                "buffer/isb_share/stairs_up": 0.3 + 0.1 * seed,
                "buffer/visited_share/stairs_up": 0.2,
            }
            for i in range(1, 11)
        ]
        rows[-1]["eval/return"] = 1.0
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    d = tmp_path / "none_s0"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"seed": 0, "isb": {"buffer": "none"}}))
    rows = [{"iteration": i, "train/episode_return": 1.0} for i in range(1, 11)] + [
        {"iteration": 10, "eval/return": 1.0}
    ]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "report"
    main([str(tmp_path), "--out", str(out), "--windows", "1", "5", "6", "10"])
    figures = json.loads((out / "diagnostics.json").read_text())["quadruped"]
    early, late = figures["1-5"]["cl"], figures["6-10"]["cl"]
    assert early["train/episode_return"] == {"mean": 4.5, "min": 3.0, "max": 6.0, "n": 2}  # means 3 and 6
    assert late["env/off_field"]["mean"] == pytest.approx(0.25)  # 5 of 10 ended episodes, 0 of 20
    assert early["env/off_field"]["max"] == 0.0 and "buffer/isb_start_fraction" not in figures["1-5"]["none"]
    md = (out / "summary.md").read_text()
    assert "Training figures over iterations 6-10" in md
    assert "| cl | 4.5 [3, 6] | – | 0.8 | – | 0 % | – |" in md
    assert "| none | 1 | – | – | – | – | – |" in md
    assert late["buffer/isb_share/stairs_up"] == pytest.approx({"mean": 0.35, "min": 0.3, "max": 0.4, "n": 2})
    assert "| 0.35 [0.3, 0.4] | 0.2 | – | – |" in md  # picks, V on stairs up; rough slope never logged
    for bad in (["5", "1"], ["1", "5", "6"], ["-1", "3"]):
        with pytest.raises(SystemExit, match="--windows takes pairs"):
            main([str(tmp_path), "--out", str(out), "--windows", *bad])


def test_validation_per_terrain_type_beside_the_table(tmp_path):
    """The quadruped's per-group validation figures (eval/return_<type>) as a second table, only the types some
    run logged, mean ± std over seeds; a method without the figure gets a dash."""
    for seed, stairs in enumerate((4.0, 6.0)):
        fake_run(
            tmp_path,
            f"cl_{seed}",
            "quadruped",
            "cl",
            seed,
            {"eval/return": 9.0, "eval/return_stairs_up": stairs},
        )
    fake_run(tmp_path, "none_0", "quadruped", "none", 0, {"eval/return": 8.0})
    out = tmp_path / "report"
    main([str(tmp_path), "--out", str(out)])
    md = (out / "summary.md").read_text()
    assert "| method | stairs up |" in md and "| cl | 5.000 ± 1.000 |" in md and "| none | – |" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary["quadruped"]["cl"]["eval/return_stairs_up"]["n"] == 2


def test_a_window_figure_leaves_out_non_finite_values_and_runs_that_stopped_short():
    import numpy as np

    from apps.report import Run, window_figure

    it = np.arange(1.0, 11.0)
    run = Run(
        Path("r"),
        "quadruped",
        "cl",
        0,
        curves={"a": (it, np.where(it == 3, np.nan, it)), "n": (it, np.where(it == 4, np.inf, 2.0))},
    )
    assert window_figure(run, "a", None, 1, 5) == pytest.approx((1 + 2 + 4 + 5) / 4)
    assert window_figure(run, "a", "n", 1, 5) == pytest.approx((1 + 2 + 5) / 6)  # iteration 4's count is inf
    assert np.isnan(window_figure(run, "a", None, 6, 11))  # the run ended at 10: not the whole window
    assert np.isnan(window_figure(run, "missing", None, 1, 5))


def test_the_remedies_are_methods_of_their_own_as_the_experiment_names_them():
    """apps.experiment's random+gate+ramp run and its report row carry one name: a run of the remedies never pools
    with the paper's Random-Buffer."""
    from apps.experiment import method_flags
    from apps.report import method_name
    from apps.train_quadruped import QuadrupedTrainConfig
    from learn.config import parse_cli, to_dict

    cfg = parse_cli(QuadrupedTrainConfig, ["--device", "cpu", *method_flags("random+gate+ramp")])
    assert method_name(to_dict(cfg)) == "random+gate+ramp"
    assert method_name({"isb": {"buffer": "random", "isb_min_visited": 0, "isb_prob_ramp": 0}}) == "random"
    assert method_name({"isb": {"buffer": "none", "isb_min_visited": 16384}}) == "none"


def test_over_training_gives_welch_p_against_vanilla_under_each_cell():
    import numpy as np
    from scipy.stats import ttest_ind

    from apps.report import Run, progress, progress_markdown

    its = np.array([100.0, 200.0])
    seeds = {"none": ([1.0, 2.0], [3.0, 5.0]), "random": ([2.0, 4.0], [3.0, 6.0])}
    runs = [
        Run(Path(f"{m}{s}"), "quadruped", m, s, {"eval/return": (its, np.array([a[s], b[s]]))})
        for m, (a, b) in seeds.items()
        for s in (0, 1)
    ]
    row = progress_markdown(progress(runs)["quadruped"], "Overall")[-1]
    p100 = ttest_ind([2.0, 4.0], [1.0, 2.0], equal_var=False).pvalue
    p200 = ttest_ind([3.0, 6.0], [3.0, 5.0], equal_var=False).pvalue
    assert row == f"| random | 3.000 ± 1.000<br>p {p100:.2g} | 4.500 ± 1.500<br>p {p200:.2g} | 1.125 |"


def test_table_i_figures_sit_beside_the_paper_field_only(grid, tmp_path):
    """A quadruped grid on legged_gym's randomized layout (or spawned on every tile) is the regime study's, not
    Table I's protocol: no paper columns; on our default field, with the layout saved or not, they are there."""
    for setting in (
        {"terrain": {"layout": "random"}},
        {"spawn": "tiles"},
        {"terrain": {"layout": "columns"}},
    ):
        for cfg_path in grid.glob("q_*/config.json"):
            cfg = json.loads(cfg_path.read_text())
            cfg_path.write_text(json.dumps({**cfg, "env": setting}))
        out = tmp_path / "report"
        main([str(grid), "--out", str(out)])
        md = (out / "summary.md").read_text().split("## quadruped")[1].split("## drone")[0]
        assert ("paper Overall" in md) == (setting == {"terrain": {"layout": "columns"}}), setting


def test_a_circle_track_grid_gets_no_split_s_figures_and_an_empty_window_one_line(tmp_path):
    """The paper's Split-S success rates sit beside Split-S runs only; a window no run reached is one line, not a
    table of dashes."""
    for seed in (0, 1):
        d = fake_run(tmp_path / "runs", f"none_{seed}", "drone", "none", seed, {"eval/success_rate": 1.0})
        cfg = json.loads((d / "config.json").read_text())
        (d / "config.json").write_text(json.dumps({**cfg, "track": "circle"}))
    out = tmp_path / "report"
    main([str(tmp_path / "runs"), "--out", str(out), "--windows", "1", "100", "5000", "6000"])
    md = (out / "summary.md").read_text()
    assert "paper success rate" not in md and "paper: Split-S" not in md
    assert "Training figures over iterations 5000-6000: no run logged any." in md
    assert "| none | – | – | – |" not in md  # no row of dashes for the windows without figures


def test_the_area_under_the_curve_and_its_interval_against_vanilla():
    """Each seed's mean over the evaluations every run logged (the 300 of one run is left out), and the
    differences to Vanilla with the interval and p scipy's Welch test gives from the seeds themselves."""
    import numpy as np
    from scipy.stats import ttest_ind

    from apps.report import Run, areas, areas_markdown

    its = np.array([100.0, 200.0])
    curves = {
        "none": [[0.0, 1.0], [1.0, 1.0], [0.0, 0.0]],
        "cl": [[1.0, 1.0], [0.5, 1.0], [1.0, 0.5]],
    }
    runs = [
        Run(Path(f"{m}{s}"), "drone", m, s, {"eval/success_rate": (its, np.array(v))})
        for m, seeds in curves.items()
        for s, v in enumerate(seeds)
    ]
    runs[0].curves["eval/success_rate"] = (np.array([100.0, 200.0, 300.0]), np.array([0.0, 1.0, 1.0]))
    table = areas(runs)["drone"]
    assert table["iterations"] == {"first": 100, "last": 200, "count": 2}
    none_area, cl_area = [0.5, 1.0, 0.0], [1.0, 0.75, 0.75]
    assert table["methods"]["cl"]["area"]["mean"] == pytest.approx(np.mean(cl_area))
    assert table["methods"]["none"]["last"]["mean"] == pytest.approx(2 / 3)
    for key, a, b in (("area", none_area, cl_area), ("last", [1.0, 1.0, 0.0], [1.0, 1.0, 0.5])):
        ref = ttest_ind(b, a, equal_var=False)
        low, high = ref.confidence_interval(0.95)
        got = table["against_none"]["cl"][key]
        assert got["difference"] == pytest.approx(np.mean(b) - np.mean(a))
        assert (got["ci_low"], got["ci_high"], got["p"]) == pytest.approx((low, high, ref.pvalue))
    rows = areas_markdown(table, "success rate")
    assert rows[-1].startswith("| cl | 0.833 ± 0.118 | +0.333 [")
    assert rows[-2] == "| none | 0.500 ± 0.408 | – | – | – | – |"
