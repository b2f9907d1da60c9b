"""Top-down maps of where a quadruped grid's rollouts went and where its ISB restarts from (the paper's Fig. 3a).

From the ISB snapshots of each run (``RUN/isb/iter_XXXXXX.npz``: V's positions, every k-th of them, and the ISB's
picks; ``InitialStateBuffer.save_snapshot``): one panel per method and chosen iteration, the seeds pooled, over
the terrain's tiles coloured by type. A Vanilla run keeps no ISB, so it has no snapshots and no row. Numpy and
matplotlib only: no simulator is imported.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from learn.config import from_dict
from sim.quadruped.terrain import KNOWN_TYPES, TerrainConfig, tile_layout

TYPE_COLOURS = dict(
    zip(
        KNOWN_TYPES,
        ("#f2f2f2", "#c6dbef", "#9ecae1", "#fdd0a2", "#fdae6b", "#c7e9c0", "#dadaeb"),
        strict=True,
    )
)


def snapshot_path(run: Path, iteration: int) -> Path:
    """Where a run's ISB snapshot of ``iteration`` lies (``InitialStateBuffer.save_snapshot``)."""
    return run / "isb" / f"iter_{iteration:06d}.npz"


def terrain_config(run: Path) -> TerrainConfig:
    """The run's terrain settings from its config.json (``learn.config.from_dict``: defaults for what it lacks)."""
    saved = json.loads((run / "config.json").read_text()).get("env", {}).get("terrain", {})
    return from_dict(TerrainConfig, saved)


def draw_tiles(ax, cfg: TerrainConfig, kinds: np.ndarray) -> tuple[float, float]:
    """The tiles (``kinds``: (rows, cols) type names, ``tile_layout``) as rectangles coloured by type on ``ax`` (x
    along the rows, as the world has it, drawn upwards; y along the columns, drawn to the right); returns the tiled
    area's (x, y) middle [m], the paper's spawn."""
    from matplotlib.patches import Rectangle

    rows, cols = kinds.shape
    b, s = cfg.border_size, cfg.tile_size
    for r in range(rows):
        for c in range(cols):
            ax.add_patch(
                Rectangle(
                    (b + c * s, b + r * s),
                    s,
                    s,
                    facecolor=TYPE_COLOURS[kinds[r, c]],
                    edgecolor="white",
                    linewidth=0.3,
                )
            )
    ax.set_xlim(b - 2, b + cols * s + 2)
    ax.set_ylim(b - 2, b + rows * s + 2)
    ax.set_aspect("equal")
    return b + rows * s / 2, b + cols * s / 2


def draw_maps(runs: dict[str, list[Path]], iterations: list[int], path: Path) -> bool:
    """``runs``: method -> its run directories (one terrain for all). One row per method that has a snapshot at
    one of ``iterations``, one column per iteration: V's positions (grey) and the picks (red) over the tiles, the
    nominal start (a cross). Returns False (and writes nothing) when no run has a snapshot there."""
    rows = {
        m: ds for m, ds in runs.items() if any(snapshot_path(d, i).exists() for d in ds for i in iterations)
    }
    if not rows:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = terrain_config(next(iter(rows.values()))[0])
    kinds, _ = tile_layout(cfg)
    wide = kinds.shape[1] / kinds.shape[0]
    fig, axes = plt.subplots(
        len(rows),
        len(iterations),
        squeeze=False,
        figsize=(2.2 * wide * len(iterations) + 1, 2.7 * len(rows) + 0.6),
    )
    for (method, dirs), line in zip(rows.items(), axes, strict=True):
        for it, ax in zip(iterations, line, strict=True):
            mx, my = draw_tiles(ax, cfg, kinds)
            for d in dirs:
                if snapshot_path(d, it).exists():
                    snap = np.load(snapshot_path(d, it))
                    v, picks = snap["visited_positions"], snap["positions"]
                    ax.scatter(v[:, 1], v[:, 0], s=0.3, c="0.35", alpha=0.25, linewidths=0)
                    ax.scatter(picks[:, 1], picks[:, 0], s=2.0, c="tab:red", alpha=0.6, linewidths=0)
            ax.plot(my, mx, "k+", markersize=6)
            ax.set_title(f"{method}, iteration {it}", fontsize=7)
            ax.tick_params(labelsize=6)
    handles = [plt.Rectangle((0, 0), 1, 1, color=TYPE_COLOURS[k]) for k in KNOWN_TYPES]
    fig.legend(
        handles,
        [k.replace("_", " ") for k in KNOWN_TYPES],
        loc="lower center",
        ncol=len(KNOWN_TYPES),
        fontsize=7,
        frameon=False,
    )
    fig.suptitle(
        "V's states (grey) and the ISB's picks (red), seeds pooled; y [m] right, x [m] up", fontsize=9
    )
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True
