"""Paper-style results from run directories: ``python -m apps.report runs/grid --out docs/results``.

Finds every run (a folder with config.json and metrics.jsonl, or its packed .xz or .gz copy) under the given roots,
groups them by task and method (the ``--buffer`` of the run, with ablation tags), and writes to ``--out``:
- ``summary.md``: per task a table of the final validation figures, mean ± std over seeds (quadruped:
  Overall / Easy / Hard validation reward, like the paper's Table I; drone: success rate and lap time);
- ``<task>_<metric>.png``: validation curves over iterations, one line per method with a ±std band, and the
  task's training curves (the quadruped's terrain level and episode length) where the runs log them;
- ``summary.json``: the same numbers, machine-readable; ``paper_order.json``: per task, whether the paper's order
  of the methods holds, with Welch's p per pair (see ``ordering``); ``progress.json``: the headline figure over
  training, mean ± std over seeds at up to 8 evaluated iterations (``progress``; also a table in ``summary.md``);
  ``areas.json``: each method against Vanilla, the area under the validation curve and the last value, with
  Welch's 95 % interval and p of the differences (``areas``; also a table);
  ``diagnostics.json``: the task's training figures (``Task.diagnostics``: training return, the ISB's share of
  starts, ...) over the iteration windows of ``--windows``, per method the mean over seeds and its range
  (``diagnostics``; also tables).
"""

from __future__ import annotations

import itertools
import json
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

from buffer.methods import method_of
from buffer.strategies import STRATEGIES
from learn.config import cli
from learn.io import metrics_file, read_metrics, write_json, write_text
from learn.provenance import read_starts
from tasks import INFOS, info_of_run

METHOD_ORDER = STRATEGIES
PAPER_CLAIM = ("none", "random", "obs", "cl")
"""The paper's finding, worst to best: CL-Buffer > Obs-Buffer > Random-Buffer > Vanilla."""


@dataclass(kw_only=True)
class ReportConfig:
    """A report over grids: the folders searched for runs, where the tables and figures go, and which windows,
    maps and metrics to add."""

    roots: tyro.conf.Positional[list[Path]]
    """Folders searched (recursively) for run directories."""
    out: Path = Path("runs/report")
    """Where the tables, curves and JSON go (default under the ignored runs/; docs/results holds the kept reports)."""
    windows: list[int] = field(default_factory=lambda: [100, 400, 1500, 2000])
    """Iteration windows of the training figures, as first last pairs (default: 100-400 and 1500-2000)."""
    over_training: list[str] = field(default_factory=list)
    """More metrics over training, each as a table like the headline figure's (e.g. ``eval/return_stairs_up``),
    in summary.md and ``progress_more.json``."""
    maps: list[int] = field(default_factory=list)
    """Iterations whose ISB snapshots (``RUN/isb/``; the GPU grid brings them with GRID_ISB_OUT=1) are drawn as
    top-down maps of V's states and the ISB's picks per method, ``quadruped_maps.png`` (``viz.maps``)."""


def check_windows(windows: list[int]) -> list[tuple[int, int]]:
    """``--windows`` as (first, last) pairs; a one-line ValueError unless pairs of 0 <= first <= last."""
    pairs = list(zip(windows[::2], windows[1::2], strict=False))
    if len(windows) % 2 or any(not 0 <= a <= b for a, b in pairs):
        raise ValueError(f"--windows takes pairs of iterations first <= last, got {windows}")
    return pairs


@dataclass
class Run:
    """One run directory as the report reads it: its task, method, seed and the curves of the metrics it
    logged."""

    path: Path
    task: str
    method: str
    seed: int
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """metric -> (iterations, values) of the iterations that logged it (validation: the evaluated ones)."""
    paper: bool = True
    """Whether the run follows the paper's protocol (``Task.paper_protocol``): only then do its figures sit beside
    the paper's."""
    starts: list[dict] = field(default_factory=list)
    """Its provenance records, one per start (``learn.provenance``; none for runs from before them)."""


def method_name(cfg: dict) -> str:
    """The run's buffer, tagged with the ablation settings that differ from the defaults (``buffer.methods``)."""
    return method_of(cfg.get("isb", {}))


def load_run(path: Path, extra: tuple[str, ...] = ()) -> Run | None:
    """A run directory's task, method, seed and evaluated curves; None when it has no evaluation yet."""
    task = info_of_run(path).name
    cfg = json.loads((path / "config.json").read_text())
    paper = INFOS[task].paper_protocol(cfg)
    run = Run(path, task, method_name(cfg), int(cfg.get("seed", 0)), paper=paper, starts=read_starts(path))
    records = read_metrics(path / "metrics.jsonl")
    diagnostics = [k for key, _, per in INFOS[task].diagnostics for k in (key, per) if k is not None]
    tables = INFOS[task].report_metrics + INFOS[task].report_groups + INFOS[task].training_curves
    for key in [k for k, _ in tables] + diagnostics + list(extra):
        pts = [(r["iteration"], r[key]) for r in records if r.get(key) is not None]
        if pts:
            it, v = np.array(pts, dtype=np.float64).T
            run.curves[key] = (it, v)
    evaluated = any(key in run.curves for key, _ in INFOS[task].report_metrics)
    return run if evaluated else None


def find_runs(roots: list[Path], extra: tuple[str, ...] = ()) -> list[Run]:
    """Every evaluated run under ``roots``, with the task's report curves and the metrics ``extra``."""
    runs = []
    for root in roots:
        for cfg in sorted(Path(root).rglob("config.json")):
            if (
                metrics_file(cfg.parent / "metrics.jsonl") is not None
                and (run := load_run(cfg.parent, extra)) is not None
            ):
                runs.append(run)
    return runs


def provenance(runs: list[Run]) -> dict[str, dict]:
    """task -> where its runs were trained: runs per card and per commit (a run resumed elsewhere counts for each
    of its starts'), runs with uncommitted changes, and runs without a provenance record."""
    out: dict[str, dict] = {}
    for task in sorted({r.task for r in runs}):
        group = [r for r in runs if r.task == task]
        cards, commits = Counter(), Counter()
        for r in group:
            cards.update({s.get("card") or "unknown" for s in r.starts})
            commits.update({(s.get("commit") or "unknown")[:7] for s in r.starts})
        out[task] = {
            "cards": dict(cards.most_common()),
            "commits": dict(commits.most_common()),
            "dirty": sum(any(s.get("dirty") for s in r.starts) for r in group),
            "unrecorded": sum(not r.starts for r in group),
        }
    return out


def provenance_lines(found: dict[str, dict]) -> list[str]:
    """``provenance`` as one markdown line per task."""

    def counts(d: dict) -> str:
        return ", ".join(f"{k} ({n})" for k, n in d.items()) or "none recorded"

    lines = []
    for task, p in found.items():
        line = f"- {task}: cards {counts(p['cards'])}; code {counts(p['commits'])}"
        if p["dirty"]:
            line += f"; {p['dirty']} run(s) with uncommitted changes"
        if p["unrecorded"]:
            line += f"; {p['unrecorded']} run(s) from before provenance records"
        lines.append(line)
    return lines


def _order(method: str) -> tuple[int, str]:
    base = method.split("+")[0]
    return (METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER), method)


def _seed_stats(values: np.ndarray) -> dict:
    """{mean, std (ddof 0), n} of the finite values, one per seed."""
    v = values[np.isfinite(values)]
    return {
        "mean": float(v.mean()) if v.size else float("nan"),
        "std": float(v.std()) if v.size else float("nan"),
        "n": int(v.size),
    }


def summarise(runs: list[Run]) -> dict:
    """task -> method -> metric -> {mean, std, n, iteration}: the last evaluated value of each seed."""
    out: dict = defaultdict(lambda: defaultdict(dict))
    groups: dict = defaultdict(list)
    for r in runs:
        groups[(r.task, r.method)].append(r)
    for (task, method), group in sorted(groups.items(), key=lambda kv: (kv[0][0], _order(kv[0][1]))):
        group_keys = {k for k, _ in INFOS[task].report_groups}
        for key, _ in INFOS[task].report_metrics + INFOS[task].report_groups:
            finals = [r.curves[key] for r in group if key in r.curves]
            if not finals and key in group_keys:  # a group of evaluation envs these runs do not have
                continue
            last = int(min(it[-1] for it, _ in finals)) if finals else 0
            vals = np.array([v[-1] for _, v in finals])
            out[task][method][key] = _seed_stats(vals) | {"iteration": last}
        if INFOS[task].seed_share is not None:
            key = INFOS[task].seed_share[0]
            finals = np.array([r.curves[key][1][-1] for r in group if key in r.curves])
            finals = finals[np.isfinite(finals)]
            out[task][method]["seed_share"] = {"k": int((finals >= 0.5).sum()), "n": int(finals.size)}
    return out


def values_at(curves: list[tuple[np.ndarray, np.ndarray]], iterations: list) -> np.ndarray:
    """(curves, iterations) values of each (iterations, values) curve at ``iterations``; NaN where it has none."""
    return np.array(
        [
            [dict(zip(it.tolist(), v.tolist(), strict=True)).get(i, np.nan) for i in iterations]
            for it, v in curves
        ]
    )


PROGRESS_COLUMNS = 8
"""At most this many evaluated iterations in ``progress``'s table (evenly spread, the last one always)."""


def _task_curves(runs: list[Run], task: str, key: str) -> tuple[list, list]:
    """The (method, curve) of every run of ``task`` that logged ``key``, and the iterations all of them logged
    (sorted; empty when none or no common one)."""
    curves = [(r.method, r.curves[key]) for r in runs if r.task == task and key in r.curves]
    common = sorted(set.intersection(*(set(it.tolist()) for _, (it, _) in curves))) if curves else []
    return curves, common


def progress(runs: list[Run], metric: str | None = None) -> dict:
    """task -> {"metric", "iterations", "methods": method -> [{mean, std, n}, ...]}: the headline metric (the
    task's first report metric; or ``metric``) over training, mean ± std over the seeds at the iterations every
    run of the task logged it, at most ``PROGRESS_COLUMNS`` of them -- how fast each method learns, beside
    ``summarise``'s end."""
    out = {}
    for task in sorted({r.task for r in runs}):
        key = metric or INFOS[task].report_metrics[0][0]
        curves, common = _task_curves(runs, task, key)
        if not common:
            continue
        picks = np.unique(
            np.linspace(0, len(common) - 1, min(PROGRESS_COLUMNS, len(common))).round().astype(int)
        )
        iterations = [int(common[i]) for i in picks]
        methods: dict = {}
        for method in sorted({m for m, _ in curves}, key=_order):
            vals = values_at([c for m, c in curves if m == method], iterations)
            methods[method] = [
                {
                    "mean": float(np.nanmean(col)),
                    "std": float(np.nanstd(col)),
                    "n": int(np.isfinite(col).sum()),
                }
                for col in vals.T
            ]
        out[task] = {"metric": key, "iterations": iterations, "methods": methods}
    return out


def areas(runs: list[Run], metric: str | None = None) -> dict:
    """task -> {"metric", "iterations", "methods", "against_none"}: how fast and how far each method learned, as one
    number per seed -- the mean of the headline metric (or ``metric``) over every evaluation all the task's runs
    logged (the area under the validation curve over its length) -- and the last evaluation's value beside it.
    ``methods``: method -> {"area", "last"} -> {mean, std (ddof 0), n}; ``against_none``: method -> {"area",
    "last"} -> ``welch_difference`` against Vanilla ("none"), where it ran."""
    out = {}
    for task in sorted({r.task for r in runs}):
        key = metric or INFOS[task].report_metrics[0][0]
        curves, common = _task_curves(runs, task, key)
        if not common:
            continue
        methods: dict = {}
        for method in sorted({m for m, _ in curves}, key=_order):
            vals = values_at([c for m, c in curves if m == method], common)
            methods[method] = {
                "area": _seed_stats(np.nanmean(vals, axis=1)),
                "last": _seed_stats(vals[:, -1]),
            }
        against = {}
        if "none" in methods:
            base = methods["none"]
            against = {
                m: {k: welch_difference(base[k], stats[k]) for k in ("area", "last")}
                for m, stats in methods.items()
                if m != "none"
            }
        iterations = {"first": int(common[0]), "last": int(common[-1]), "count": len(common)}
        out[task] = {"metric": key, "iterations": iterations, "methods": methods, "against_none": against}
    return out


CONFIDENCE = 0.95
"""The level of ``welch_difference``'s interval."""


def welch_difference(a: dict, b: dict) -> dict | None:
    """b's mean minus a's, with Welch's two-sided p (``welch_p``) and its ``CONFIDENCE`` interval (Welch's t with
    the Welch-Satterthwaite degrees of freedom), from two summaries {mean, std (ddof 0), n}: {difference,
    ci_low, ci_high, p}; None with fewer than two seeds on either side or no spread on both."""
    from scipy.stats import t

    p = welch_p(a, b)
    if p is None:
        return None
    var = [s["std"] ** 2 * s["n"] / (s["n"] - 1) / s["n"] for s in (a, b)]  # the mean's variance, ddof 1
    se = float(np.sqrt(sum(var)))
    dof = sum(var) ** 2 / sum(v**2 / (s["n"] - 1) for v, s in zip(var, (a, b), strict=True))
    half = float(t.ppf(0.5 + CONFIDENCE / 2, dof)) * se
    diff = b["mean"] - a["mean"]
    return {"difference": diff, "ci_low": diff - half, "ci_high": diff + half, "p": p}


def areas_markdown(table: dict, label: str) -> list[str]:
    """``areas``' table of one task: per method the area (mean ± std over seeds) and, against Vanilla, the
    differences of the area and of the last evaluation with their interval and p."""
    its = table["iterations"]
    level = f"{CONFIDENCE:.0%}"
    lines = [
        f"Against Vanilla: each seed's mean validation {label} over the {its['count']} evaluations at iterations "
        f"{its['first']}-{its['last']} (the area under its curve over its length: how fast and how far it "
        f"learned), and its value at {its['last']}; differences to none with Welch's {level} interval and p:",
        "",
        f"| method | area | area - none [{level}] | p | at {its['last']} - none [{level}] | p |",
        "|---|---|---|---|---|---|",
    ]
    for method, stats in table["methods"].items():
        area = stats["area"]
        cells = [_cell(area["mean"], area["std"] if area["n"] > 1 else None)]
        for k in ("area", "last"):
            d = table["against_none"].get(method, {}).get(k)
            cells += (
                [f"{d['difference']:+.3g} [{d['ci_low']:+.3g}, {d['ci_high']:+.3g}]", f"{d['p']:.2g}"]
                if d
                else ["–", "–"]
            )
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return lines


def window_figure(run: Run, key: str, per: str | None, first: int, last: int) -> float:
    """One run's ``key`` over iterations first..last: its mean, or with ``per`` the sum of ``key`` over the sum of
    ``per`` at the iterations that logged both (non-finite values left out); NaN where the run logged none of it
    there, or did not train to ``last`` (a part of the window is not the window)."""
    if key not in run.curves or (per is not None and per not in run.curves):
        return float("nan")
    it, v = run.curves[key]
    inside = (it >= first) & (it <= last) & np.isfinite(v)
    if it.max() < last or not inside.any():
        return float("nan")
    if per is None:
        return float(v[inside].mean())
    counts = dict(zip(*run.curves[per], strict=True))
    pairs = [
        (x, counts[i])
        for i, x in zip(it[inside], v[inside], strict=True)
        if np.isfinite(counts.get(i, np.nan))
    ]
    total = sum(c for _, c in pairs)
    return float(sum(x for x, _ in pairs) / total) if total > 0 else float("nan")


def diagnostics(runs: list[Run], windows: list[tuple[int, int]]) -> dict:
    """task -> "first-last" -> method -> metric -> {mean, min, max, n}: ``window_figure`` of every seed of the
    method, for the task's ``Task.diagnostics``. Why a method learns faster or slower shows here before the
    validation does (the ISB's share of starts, the rewarded steps its restarts give)."""
    out: dict = {}
    for task in sorted({r.task for r in runs}):
        specs = INFOS[task].diagnostics
        if not specs:
            continue
        methods = sorted({r.method for r in runs if r.task == task}, key=_order)
        out[task] = {}
        for first, last in windows:
            table = {}
            for method in methods:
                group = [r for r in runs if r.task == task and r.method == method]
                cells = {}
                for key, _, per in specs:
                    vals = np.array([window_figure(r, key, per, first, last) for r in group])
                    vals = vals[np.isfinite(vals)]
                    if vals.size:
                        cells[key] = {
                            "mean": float(vals.mean()),
                            "min": float(vals.min()),
                            "max": float(vals.max()),
                            "n": int(vals.size),
                        }
                table[method] = cells
            out[task][f"{first}-{last}"] = table
    return out


def diagnostics_markdown(task: str, windows: dict) -> list[str]:
    """``diagnostics``' tables of one task: mean over seeds [min, max], a figure per ended episode in %."""
    specs = INFOS[task].diagnostics
    lines = []
    for window, table in windows.items():
        if not any(table.values()):  # no run reached the window (a short grid): no table of dashes
            lines += [f"Training figures over iterations {window}: no run logged any.", ""]
            continue
        header = "| method | " + " | ".join(label for _, label, _ in specs) + " |"
        title = (
            f"Training figures over iterations {window} (each run's mean over the window, or its sum per "
            "ended episode; mean over seeds [min, max]):"
        )
        lines += [title, "", header, "|---" * (len(specs) + 1) + "|"]
        for method, cells in table.items():
            row = [_range_cell(cells.get(key), per is not None) for key, _, per in specs]
            lines.append(f"| {method} | " + " | ".join(row) + " |")
        lines.append("")
    return lines


def _range_cell(stats: dict | None, share: bool) -> str:
    """``mean [min, max]`` over seeds (the mean alone for one seed or no spread; a share in %), a dash for none."""
    if stats is None:
        return "–"
    scale, unit = (100.0, " %") if share else (1.0, "")
    mean, lo, hi = (scale * stats[k] for k in ("mean", "min", "max"))
    return f"{mean:.3g}{unit}" if stats["n"] == 1 or lo == hi else f"{mean:.3g}{unit} [{lo:.3g}, {hi:.3g}]"


def progress_markdown(table: dict, label: str) -> list[str]:
    """``progress``'s table of one task, with each method's last mean against Vanilla's ("none") where it ran, and
    Welch's two-sided p of that difference at every column (``welch_p``; – with fewer than two seeds)."""
    its, methods = table["iterations"], table["methods"]
    base_cells = methods.get("none")
    base = base_cells[-1] if base_cells else None
    header = " | ".join(str(i) for i in its)
    lines = [
        f"Validation {label} over training (mean ± std over seeds; Welch p against none below each cell):",
        "",
        f"| method | {header} | / none at {its[-1]} |",
        "|---" * (len(its) + 2) + "|",
    ]
    for method, cells in methods.items():
        ratio = (
            f"{cells[-1]['mean'] / base['mean']:.3f}"
            if base and np.isfinite(base["mean"]) and base["mean"]
            else "–"
        )
        row = [_cell(c["mean"], c["std"] if c["n"] > 1 else None) for c in cells]
        if base_cells and method != "none":
            p_values = [welch_p(c, b) for c, b in zip(cells, base_cells, strict=True)]
            row = [f"{r}<br>p {p:.2g}" if p is not None else r for r, p in zip(row, p_values, strict=True)]
        lines.append(f"| {method} | " + " | ".join(row) + f" | {ratio} |")
    return lines


def ordering(methods: dict, key: str) -> dict:
    """Whether the paper's order (``PAPER_CLAIM``) holds for ``key`` among the methods present: each method's
    mean - std above the mean + std of the one before it (non-overlapping +-1 std). Decided (``holds`` true or
    false) only for two or more methods, each with at least two seeds, all at the same iteration; else None.
    Each pair also carries Welch's two-sided p (``welch_p``), for a reader who wants more than the std bands."""
    present = [m for m in PAPER_CLAIM if m in methods and methods[m][key]["n"] > 0]
    pairs = []
    for lower, upper in itertools.pairwise(present):
        lo, hi = methods[lower][key], methods[upper][key]
        pairs.append(
            {
                "lower": lower,
                "upper": upper,
                "higher": hi["mean"] > lo["mean"],
                "separated": hi["mean"] - hi["std"] > lo["mean"] + lo["std"],
                "welch_p": welch_p(lo, hi),
            }
        )
    stats = [methods[m][key] for m in present]
    why_undecided = None
    if len(present) < 2:
        why_undecided = "needs at least two of these methods"
    elif min(st["n"] for st in stats) < 2:
        why_undecided = "needs at least two seeds per method"
    elif len({st["iteration"] for st in stats}) > 1:
        why_undecided = "the methods' last evaluations are at different iterations"
    holds = None if why_undecided else all(p["separated"] for p in pairs)
    return {"metric": key, "methods": present, "pairs": pairs, "holds": holds, "undecided": why_undecided}


def welch_p(a: dict, b: dict) -> float | None:
    """Two-sided p of Welch's t-test that two methods' seeds share one mean, from their summaries (mean, std over
    the seeds as ``summarise`` takes it, with ddof 0, and n); None with fewer than two seeds on either side or no
    spread on both."""
    from scipy.stats import ttest_ind_from_stats

    if min(a["n"], b["n"]) < 2 or not (a["std"] > 0 or b["std"] > 0):
        return None
    sample_std = [s["std"] * np.sqrt(s["n"] / (s["n"] - 1)) for s in (a, b)]  # ddof 1, as the test takes it
    res = ttest_ind_from_stats(
        a["mean"], sample_std[0], a["n"], b["mean"], sample_std[1], b["n"], equal_var=False
    )
    return float(res.pvalue)


def ordering_line(result: dict) -> str:
    """One sentence on whether the paper's order of the methods holds in ``result`` (``paper_order``), holds
    not, or is undecided."""
    chain = " > ".join(reversed(result["methods"])) or "CL > Obs > Random > Vanilla"
    if result["holds"] is None:
        return f"The paper's order ({chain}): undecided, {result['undecided']}."
    if result["holds"]:
        return f"The paper's order holds for {chain} with non-overlapping ±1 std." + _p_values(result)
    failed = [
        f"{p['upper']} vs {p['lower']} ({'overlapping ±1 std' if p['higher'] else 'lower'})"
        for p in result["pairs"]
        if not p["separated"]
    ]
    return (
        f"The paper's order {chain} does not hold with non-overlapping ±1 std: {', '.join(failed)}."
        + _p_values(result)
    )


def _p_values(result: dict) -> str:
    """The pairs' Welch p-values as a sentence ("" where none is defined)."""
    ps = [
        f"{p['upper']} vs {p['lower']} p = {p['welch_p']:.2g}"
        for p in result["pairs"]
        if p["welch_p"] is not None
    ]
    return f" Welch's t-test (two-sided) per pair: {', '.join(ps)}." if ps else ""


def plot_curves(
    runs: list[Run], task: str, key: str, label: str, path: Path, kind: str = "validation"
) -> None:
    """Mean +- std over the seeds that logged ``key`` at each iteration, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    methods = sorted({r.method for r in runs if r.task == task}, key=_order)
    for method in methods:
        curves = [r.curves[key] for r in runs if r.task == task and r.method == method and key in r.curves]
        if not curves:
            continue
        common = sorted(set().union(*(it.tolist() for it, _ in curves)))
        vals = values_at(curves, common)
        mean, std = np.nanmean(vals, axis=0), np.nanstd(vals, axis=0)
        marker = "o" if len(common) <= 50 else None  # evaluations get points, per-iteration curves a line
        ax.plot(common, mean, marker=marker, markersize=3, label=f"{method} (n={len(curves)})")
        ax.fill_between(common, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel(label)
    ax.set_title(f"{task}: {label}" if label.startswith(kind) else f"{task}: {kind} {label}")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _cell(mean: float, std: float | None) -> str:
    """``mean ± std`` (the mean alone without a std); a dash where no seed has the figure (a lap time when no
    evaluation completed a lap)."""
    if not np.isfinite(mean):
        return "–"
    return f"{mean:.3f}" if std is None else f"{mean:.3f} ± {std:.3f}"


def _seed_cell(stat: dict) -> str:
    """``summarise``'s figure of a method as ``_cell``: one seed has no spread, its figure alone, not "± 0.000"."""
    return _cell(stat["mean"], stat["std"] if stat["n"] > 1 else None)


def paper_orders(summary: dict) -> dict:
    """task -> ``ordering`` of its methods on the task's first report metric (the paper's headline figure)."""
    return {task: ordering(methods, INFOS[task].report_metrics[0][0]) for task, methods in summary.items()}


def markdown(
    summary: dict,
    images: dict[str, list[str]],
    orders: dict,
    over_training: dict | None = None,
    training_figures: dict | None = None,
    more_over_training: dict | None = None,
    paper_tasks: set[str] | None = None,
    learned: dict | None = None,
) -> str:
    """Per task: our final figures (mean ± std over seeds), the paper's beside them where it gives them, whether
    the paper's order of the methods holds (``orders``: ``paper_orders(summary)``), from ``over_training``
    (``progress(runs)``) the headline figure over training and from ``training_figures`` (``diagnostics``) the
    training figures over iteration windows; ``more_over_training``: metric -> ``progress(runs, metric)``;
    ``learned``: ``areas(runs)``, each method against Vanilla."""
    lines = []
    learned = learned or {}
    over_training, training_figures = over_training or {}, training_figures or {}
    more_over_training = more_over_training or {}
    for task, methods in summary.items():
        cols, paper, share = INFOS[task].report_metrics, INFOS[task].paper_results, INFOS[task].seed_share
        if paper_tasks is not None and task not in paper_tasks:  # e.g. a drone grid on the circle track
            paper = {}
        paper_cols = [(k, lbl) for k, lbl in cols if any(k in v for v in paper.values())]
        header = [lbl for _, lbl in cols] + ([share[1]] if share else []) + ["seeds", "iteration"]
        header += [f"paper {lbl}" for _, lbl in paper_cols]
        lines += [
            f"## {task}",
            "",
            "| method | " + " | ".join(header) + " |",
            "|---" * (len(header) + 1) + "|",
        ]
        for method, stats in methods.items():
            cells = [_seed_cell(stats[k]) for k, _ in cols]
            if share:
                cells.append(f"{stats['seed_share']['k']} / {stats['seed_share']['n']}")
            first = stats[cols[0][0]]
            cells += [str(first["n"]), str(first["iteration"])]
            cells += [_cell(*paper[method][k]) if k in paper.get(method, {}) else "–" for k, _ in paper_cols]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines += ["", ordering_line(orders[task])]
        groups = [(k, lbl) for k, lbl in INFOS[task].report_groups if any(k in s for s in methods.values())]
        if groups:
            header = "| method | " + " | ".join(lbl for _, lbl in groups) + " |"
            title = "Validation per group of evaluation envs at the last evaluation (mean ± std over seeds):"
            lines += ["", title, "", header, "|---" * (len(groups) + 1) + "|"]
            for method, stats in methods.items():
                cells = [_seed_cell(stats[k]) if k in stats else "–" for k, _ in groups]
                lines.append(f"| {method} | " + " | ".join(cells) + " |")
        if task in over_training:
            lines += ["", *progress_markdown(over_training[task], cols[0][1])]
        if learned.get(task, {}).get("against_none"):
            lines += ["", *areas_markdown(learned[task], cols[0][1])]
        labels = dict(INFOS[task].report_metrics + INFOS[task].report_groups)
        for metric, tables in more_over_training.items():
            if task in tables:
                lines += ["", *progress_markdown(tables[task], labels.get(metric, metric))]
        if task in training_figures:
            lines += ["", *diagnostics_markdown(task, training_figures[task])]
        if INFOS[task].paper_note and paper:
            lines += ["", INFOS[task].paper_note]
        lines += [""] + [f"![{task}]({name})" for name in images.get(task, [])] + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """The report CLI: summary.md, the figures and the JSON tables written to --out, or a one-line error."""
    cfg = cli(ReportConfig, argv)
    try:
        windows = check_windows(cfg.windows)
    except ValueError as e:
        sys.exit(f"error: {e}")
    runs = find_runs(cfg.roots, tuple(cfg.over_training))
    if not runs:
        sys.exit(
            f"error: no evaluated runs (config.json + metrics.jsonl[.xz|.gz]) under {', '.join(map(str, cfg.roots))}"
        )
    summary = summarise(runs)
    images: dict[str, list[str]] = defaultdict(list)
    for task in summary:
        for key, label in INFOS[task].report_metrics:
            name = f"{task}_{key.split('/')[-1]}.png"
            plot_curves(runs, task, key, label, cfg.out / name)
            images[task].append(name)
        for key, label in INFOS[task].training_curves:
            if any(key in r.curves for r in runs if r.task == task):
                name = f"{task}_train_{key.split('/')[-1]}.png"
                plot_curves(runs, task, key, label, cfg.out / name, kind="training")
                images[task].append(name)
    if cfg.maps and "quadruped" in summary:
        from viz.maps import draw_maps

        by_method = defaultdict(list)
        for r in (r for r in runs if r.task == "quadruped"):
            by_method[r.method].append(r.path)
        if draw_maps(
            dict(sorted(by_method.items(), key=lambda kv: _order(kv[0]))),
            cfg.maps,
            cfg.out / "quadruped_maps.png",
        ):
            images["quadruped"].append("quadruped_maps.png")
        else:
            print(f"note: no ISB snapshot at iterations {cfg.maps}: no maps", flush=True)
    orders = paper_orders(summary)
    over_training = progress(runs)
    training_figures = diagnostics(runs, windows)
    more = {metric: progress(runs, metric) for metric in cfg.over_training}
    paper_tasks = {t for t in summary if all(r.paper for r in runs if r.task == t)}
    learned = areas(runs)
    text = markdown(summary, images, orders, over_training, training_figures, more, paper_tasks, learned)
    trained = provenance(runs)
    text += "\n## Where the runs were trained\n\n" + "\n".join(provenance_lines(trained)) + "\n"
    write_json(cfg.out / "summary.json", summary)
    write_json(cfg.out / "progress.json", over_training)
    write_json(cfg.out / "areas.json", learned)
    write_json(cfg.out / "paper_order.json", orders)
    write_json(cfg.out / "diagnostics.json", training_figures)
    write_json(cfg.out / "provenance.json", trained)
    if more:
        write_json(cfg.out / "progress_more.json", more)
    write_text(cfg.out / "summary.md", text)
    print(text)


if __name__ == "__main__":
    main()
