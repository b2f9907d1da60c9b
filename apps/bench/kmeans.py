"""What one ISB selection's k-means costs, and where: ``python -m apps.bench.kmeans --device cuda``.

The ISB's clustering as it runs it (``kmeans_max_points`` 16 384 unit vectors in blobs, K = 64, spherical, tol
1e-4, up to 100 Lloyd iterations, through ``KMeansGraphs``: CUDA graphs on CUDA), for each way of summing the
clusters (``buffer.kmeans.SUMS``) and each dimension (``--dims``: 64 is the CL embedding, 235 the quadruped's
observation for the Obs-Buffer). Per setting: the median time of a whole clustering after the graphs are
recorded and checked, of its seeding alone (``max_iter`` 0), the Lloyd iterations it ran, and whether the same
clustering twice gave the same bits. Needs torch only (no Warp, no tyro), so a GPU machine runs it without the
bundle. Results print and go to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from buffer.kmeans import SUMS, KMeansGraphs, kmeans
from learn.io import write_json


def blobs(m: int, d: int, k: int, seed: int, device: str, spread: float = 4.0) -> torch.Tensor:
    """(m, d) unit vectors around ``k`` random directions, noise ``spread`` times their norm: overlapping blobs
    whose k-means runs as many Lloyd iterations as the ISB's do (85 at 16 384 x 64, K = 64; the ISB's: 65-80)."""
    return blobs_and_drift(m, d, k, seed, device, spread)[0]


def blobs_and_drift(
    m: int, d: int, k: int, seed: int, device: str, spread: float = 4.0, share: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """``blobs`` and the next selection's points: the same, with the first ``share`` of them replaced by fresh
    draws around the same directions (V after a rollout, in the ISB's terms)."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.nn.functional.normalize(torch.randn(k, d, generator=g), dim=1)
    noise = spread * torch.randn(m, d, generator=g) / d**0.5
    x = torch.nn.functional.normalize(centres[torch.randint(0, k, (m,), generator=g)] + noise, dim=1)
    fresh = int(share * m)
    noise = spread * torch.randn(fresh, d, generator=g) / d**0.5
    new = torch.nn.functional.normalize(centres[torch.randint(0, k, (fresh,), generator=g)] + noise, dim=1)
    return x.to(device), torch.cat([new, x[fresh:]]).to(device)


def timed(fn, device: str) -> tuple[float, object]:
    """(seconds until the device has done ``fn()``'s work, from an idle device; its result). The benches' timer
    (``apps.bench.buffer`` too); torch only."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    sync()
    t0 = time.perf_counter()
    out = fn()
    sync()
    return time.perf_counter() - t0, out


def measure(x: torch.Tensor, k: int, sums: str, repeats: int, max_iter: int) -> dict:
    """One setting's figures (see the module docstring)."""
    device = str(x.device)
    graphs = KMeansGraphs(capture=device.startswith("cuda"))
    seeding_graphs = KMeansGraphs(capture=device.startswith("cuda"))

    def fit(seed: int, iters: int = max_iter, g: KMeansGraphs = graphs):
        return kmeans(x, k, torch.Generator().manual_seed(seed), iters, 1e-4, True, 1, g, "kmeans++", sums)

    for seed in range(3):  # eager, recorded, checked: later fits replay
        fit(seed)
        fit(seed, 0, seeding_graphs)
    times, iterations = [], []
    for seed in range(repeats):
        dt, res = timed(lambda s=seed: fit(s), device)
        times.append(dt)
        iterations.append(res.iterations)
    seeding = [timed(lambda s=seed: fit(s, 0, seeding_graphs), device)[0] for seed in range(repeats)]
    a, b = fit(100), fit(100)
    return a, {
        "sums": sums,
        "dim": x.shape[1],
        "select_ms": 1e3 * statistics.median(times),
        "seeding_ms": 1e3 * statistics.median(seeding),
        "lloyd_iterations": statistics.median(iterations),
        "same_bits": bool(torch.equal(a.centers, b.centers) and torch.equal(a.labels, b.labels)),
        "captures": graphs.captures,
        "graph_failed": graphs.failed,
    }


def measure_warm(
    drifted: torch.Tensor, k: int, sums: str, repeats: int, max_iter: int, centres: torch.Tensor
) -> dict:
    """The next selection's k-means (``drifted``: a tenth of the points new), seeded (cold) against started from
    this selection's ``centres`` (warm, ``BufferConfig.kmeans_warm_start``): median time and Lloyd iterations of
    each, and the warm clustering's inertia over the cold one's."""
    device = str(drifted.device)
    out = {}
    for name, init in (("cold", None), ("warm", centres)):
        graphs = KMeansGraphs(capture=device.startswith("cuda"))

        def fit(seed: int, init=init, graphs=graphs):
            g = torch.Generator().manual_seed(seed)
            return kmeans(drifted, k, g, max_iter, 1e-4, True, 1, graphs, "kmeans++", sums, init)

        for seed in range(3):  # eager, recorded, checked: later fits replay
            fit(seed)
        runs = [timed(lambda s=seed: fit(s), device) for seed in range(repeats)]
        out[f"{name}_select_ms"] = 1e3 * statistics.median(dt for dt, _ in runs)
        out[f"{name}_lloyd_iterations"] = statistics.median(res.iterations for _, res in runs)
        out[f"{name}_inertia"] = statistics.median(res.inertia for _, res in runs)
    out["warm_inertia_over_cold"] = out["warm_inertia"] / out["cold_inertia"]
    return out


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: the configured k-means timed per way of summing clusters, printed and written as JSON
    to --out."""
    ap = argparse.ArgumentParser(prog="python -m apps.bench.kmeans", description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--points", type=int, default=16384, help="states clustered (kmeans_max_points)")
    ap.add_argument("--k", type=int, default=64, help="clusters (num_clusters)")
    ap.add_argument("--dims", type=int, nargs="+", default=[64, 235])
    ap.add_argument("--sums", nargs="+", choices=SUMS, default=list(SUMS))
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument(
        "--warm", action="store_true", help="also the next selection, seeded against warm-started"
    )
    ap.add_argument("--out", type=Path, default=None)
    cfg = ap.parse_args(argv)
    if cfg.repeats < 1 or not 1 <= cfg.k <= cfg.points:
        ap.error(f"need repeats >= 1 and 1 <= k <= points, got {cfg.repeats}, {cfg.k}, {cfg.points}")
    rows = []
    for d in cfg.dims:
        x, drifted = blobs_and_drift(cfg.points, d, cfg.k, 0, cfg.device)
        for sums in cfg.sums:
            first, row = measure(x, cfg.k, sums, cfg.repeats, cfg.max_iter)
            if cfg.warm:
                row |= measure_warm(drifted, cfg.k, sums, cfg.repeats, cfg.max_iter, first.centers)
            rows.append(row)
            print(
                f"dim {d:4d} sums {sums:7s}: selection {row['select_ms']:7.2f} ms (seeding {row['seeding_ms']:6.2f}"
                f" ms), {row['lloyd_iterations']:.0f} Lloyd iterations, same bits twice: {row['same_bits']}",
                flush=True,
            )
            if cfg.warm:
                print(
                    f"    next selection: seeded {row['cold_select_ms']:.2f} ms, {row['cold_lloyd_iterations']:.0f}"
                    f" iterations; warm {row['warm_select_ms']:.2f} ms, {row['warm_lloyd_iterations']:.0f}"
                    f" iterations, inertia x{row['warm_inertia_over_cold']:.4f}",
                    flush=True,
                )
    name = torch.cuda.get_device_name() if cfg.device.startswith("cuda") else "cpu"
    if cfg.out is not None:
        write_json(
            cfg.out, {"device": cfg.device, "name": name, "points": cfg.points, "k": cfg.k, "results": rows}
        )


if __name__ == "__main__":
    main()
