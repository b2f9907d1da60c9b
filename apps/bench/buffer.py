"""Cost of the initial-state buffer: ``python -m apps.bench.buffer [--device cuda] [--num-envs 1024]``.

1. k-means on the device (torch, k-means++ seeding included) against scikit-learn on the same data
   (24576 x 64, K = 64, 50 Lloyd iterations, no early stop), eagerly and through ``KMeansGraphs`` (CUDA graphs on
   CUDA, ``graph_*``; on the CPU the same steps eagerly); then ``--kmeans-side-by-side R`` clusterings of the
   ISB's settings (``kmeans_max_points`` x ``kmeans_dim`` points in blobs, K = 64, spherical, tol 1e-4, up to 100
   Lloyd iterations) one after another against ``kmeans_many`` (side by side, as a pack's clustering runs run),
   ``many_*``: both times and whether they gave the same numbers.
2. Short drone training runs, one per strategy, side by side in one process: mean iteration time and the
   buffer's share of it (insert + selection + CL training), after ``--warmup`` iterations. On CUDA the buffer's
   own times are host times around asynchronous work: the difference of iteration times to ``none`` is the fair
   measure. ``--rollout-graph`` / ``--ppo.no-cuda-graph`` set the runs' graphs (the update graph is on by
   default on CUDA); ``--num-envs 100 --num-steps-per-env 250`` is the drone grid's batch.
3. With ``--profile DIR``, one more iteration per strategy under ``torch.profiler`` (``apps.bench.profiling``:
   ``DIR/profile_<strategy>.txt``, the runner's and the buffer hooks' phases, then the top ops).
Results print and go to ``--out`` as JSON.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import torch
from sklearn.cluster import KMeans

from apps.bench.kmeans import timed
from apps.bench.profiling import profile_iteration
from apps.common import resolve_run, start_runner
from apps.train_drone import DRONE, DroneTrainConfig, drone_buffer, drone_ppo
from buffer.kmeans import KMeansGraphs, KMeansRequest, kmeans, kmeans_many
from buffer.strategies import STRATEGIES
from learn.config import cli
from learn.io import read_metrics, write_json
from sim.protocol import resolve_device


@dataclass(kw_only=True)
class BenchBufferConfig:
    """What the ISB bench measures: the device, the env and rollout sizes, the k-means problem and the
    strategies."""

    device: str = "auto"
    num_envs: int = 1024
    num_steps_per_env: int = 24
    """Rollout length (rsl_rl's 24 at 1024 envs, the quadruped's batch shape)."""
    iterations: int = 30
    warmup: int = 5
    strategies: list[str] = field(default_factory=lambda: list(STRATEGIES))
    kmeans_points: int = 24576
    kmeans_dim: int = 64
    kmeans_k: int = 64
    kmeans_iters: int = 50
    kmeans_side_by_side: int = 3
    """Clusterings of the ISB's settings timed one after another and side by side (``kmeans_many``); 0: none."""
    kmeans_max_points: int = 16384
    """Points per side-by-side clustering (the ISB's ``kmeans_max_points``)."""
    rollout_graph: bool = False
    """Record each run's rollout as one CUDA graph (``--rollout-graph`` of the train apps)."""
    cuda_graph: bool = True
    """Each run's PPO update as a CUDA graph on CUDA (``--ppo.cuda-graph``, the train apps' default)."""
    profile: Path | None = None
    """Write a profile of one more iteration per strategy into this folder."""
    out: Path | None = None


def bench_kmeans(cfg: BenchBufferConfig, device: str) -> dict[str, float]:
    """Seconds per clustering of the configured problem: ours eager, from CUDA graphs and side by side, and
    scikit-learn's."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(cfg.kmeans_points, cfg.kmeans_dim, generator=g).to(device)
    graphs = KMeansGraphs(capture=device.startswith("cuda"))

    def timed_runs(graphs):
        kmeans(x, cfg.kmeans_k, g, max_iter=cfg.kmeans_iters, tol=0.0, graphs=graphs)  # warm-up (and capture)
        times = []
        for _ in range(5):
            dt, res = timed(
                lambda: kmeans(x, cfg.kmeans_k, g, max_iter=cfg.kmeans_iters, tol=0.0, graphs=graphs), device
            )
            times.append(dt)
        return 1e3 * float(np.median(times)), res

    torch_ms, res = timed_runs(None)
    # the shape's first run through the graphs is eager; timed_runs' warm-up then records them
    kmeans(x, cfg.kmeans_k, g, max_iter=cfg.kmeans_iters, tol=0.0, graphs=graphs)
    graph_ms, res_graph = timed_runs(graphs)
    xn = x.cpu().numpy()
    t0 = time.perf_counter()
    ref = KMeans(cfg.kmeans_k, n_init=1, max_iter=cfg.kmeans_iters, tol=0.0, random_state=0).fit(xn)
    t_sk = time.perf_counter() - t0
    return {
        "torch_ms": torch_ms,
        "graph_ms": graph_ms,
        "sklearn_ms": 1e3 * t_sk,
        "torch_inertia": res.inertia,
        "graph_inertia": res_graph.inertia,
        "sklearn_inertia": float(ref.inertia_),
        "graph_captures": graphs.captures,
        "graph_failed": graphs.failed,
    }


def bench_kmeans_many(cfg: BenchBufferConfig, device: str) -> dict[str, float | bool | list[int]]:
    """``cfg.kmeans_side_by_side`` clusterings as a pack's clustering runs ask for them (each its own points, seed
    and ``KMeansGraphs``), after three warm-up rounds (new problems, the graphs' recording and check): the median
    time of five rounds one after another (``KMeansRequest.run``) and side by side (``kmeans_many``), and whether
    both gave every clustering the same centres and iterations."""
    cuda = device.startswith("cuda")
    g = torch.Generator().manual_seed(1)
    n, d, k = cfg.kmeans_max_points, cfg.kmeans_dim, cfg.kmeans_k
    points = []
    for _ in range(cfg.kmeans_side_by_side):
        centres = torch.randn(2 * k, d, generator=g)
        points.append(
            (centres[torch.randint(2 * k, (n,), generator=g)] + torch.randn(n, d, generator=g)).to(device)
        )
    graphs = [KMeansGraphs(capture=cuda) for _ in points]

    def requests(round_: int) -> list[KMeansRequest]:
        return [
            KMeansRequest(
                x, k, torch.Generator().manual_seed(round_ * 100 + i), 100, 1e-4, spherical=True, graphs=gr
            )
            for i, (x, gr) in enumerate(zip(points, graphs, strict=True))
        ]

    for round_ in range(3):
        kmeans_many(requests(round_))
    serial, side, same = [], [], True
    for round_ in range(3, 8):
        t_serial, want = timed(lambda r=round_: [q.run() for q in requests(r)], device)
        t_side, got = timed(lambda r=round_: kmeans_many(requests(r)), device)
        serial.append(t_serial)
        side.append(t_side)
        same &= all(
            a.iterations == b.iterations and torch.equal(a.centers, b.centers)
            for a, b in zip(got, want, strict=True)
        )
    return {
        "many_runs": cfg.kmeans_side_by_side,
        "many_serial_ms": 1e3 * float(np.median(serial)),
        "many_side_by_side_ms": 1e3 * float(np.median(side)),
        "many_same_numbers": bool(same),
        "many_iterations": [r.iterations for r in got],
        "many_graph_captures": sum(gr.captures for gr in graphs),
        "many_graph_failed": [gr.failed for gr in graphs if gr.failed],
    }


def bench_strategy(cfg: BenchBufferConfig, device: str, strategy: str) -> dict[str, float]:
    """Seconds per iteration of a short drone run with the strategy: the buffer's insert, select and CL-
    training shares of it."""
    ppo = drone_ppo()
    ppo.num_steps_per_env, ppo.cuda_graph = cfg.num_steps_per_env, cfg.cuda_graph
    isb = drone_buffer()
    isb.buffer = strategy
    isb.isb_log_every = 0
    with TemporaryDirectory() as tmp:
        run = DroneTrainConfig(
            device=device,
            num_envs=cfg.num_envs,
            iterations=cfg.iterations,
            track="split_s",
            out=Path(tmp),
            eval_every=0,
            progress=False,
            rollout_graph=cfg.rollout_graph,
            ppo=ppo,
            isb=isb,
        )
        resolve_run(run, DRONE)
        env, _ = DRONE.make_envs([run], device, (run.seed,), False)
        runner = start_runner(run, DRONE, env, None, run.seed)
        runner.learn()
        runner.close_logs()
        recs = read_metrics(Path(tmp) / "metrics.jsonl")[cfg.warmup :]
        cap = runner.captured_rollout
        graphs = {
            "update_graph_failed": runner.ppo.graph_failed,
            "rollout_graph_failed": None if cap is None else cap.failed,
            "rollout_graph_recaptures": None if cap is None else cap.recaptures,
            "kmeans_graph_failed": getattr(getattr(runner.hooks, "kmeans_graphs", None), "failed", None),
            "cl_graph_failed": getattr(runner.hooks, "cl_graph_failed", None),
        }
        profile = {}
        if cfg.profile is not None:
            profile = profile_iteration(runner, device, cfg.profile, strategy)
            runner.close_logs()
    it = [r["time/rollout_s"] + r["time/update_s"] for r in recs]
    buf = [r.get("buffer/time_s", 0.0) for r in recs]
    return {
        "iteration_ms": 1e3 * float(np.mean(it)),
        "buffer_ms": 1e3 * float(np.mean(buf)),
        "buffer_share": float(np.sum(buf) / np.sum(it)),
        **graphs,
        **profile,
    }


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: every measurement, printed and written as JSON to --out."""
    cfg = cli(BenchBufferConfig, argv)
    device = resolve_device(cfg.device)
    out: dict = {
        "device": device,
        "gpu": torch.cuda.get_device_name(0) if device.startswith("cuda") else None,
        "settings": {
            k: getattr(cfg, k) for k in ("num_envs", "num_steps_per_env", "rollout_graph", "cuda_graph")
        },
    }
    out["kmeans"] = bench_kmeans(cfg, device)
    if cfg.kmeans_side_by_side > 0:
        out["kmeans"].update(bench_kmeans_many(cfg, device))
    print("kmeans", json.dumps(out["kmeans"]), flush=True)
    out["strategies"] = {}
    for s in cfg.strategies:
        out["strategies"][s] = bench_strategy(cfg, device, s)
        print(s, json.dumps(out["strategies"][s]), flush=True)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.out, out)


if __name__ == "__main__":
    main()
