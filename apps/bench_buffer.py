"""Cost of the initial-state buffer: ``python -m apps.bench_buffer [--device cuda] [--num-envs 1024]``.

1. k-means on the device (torch, k-means++ seeding included) against scikit-learn on the same data
   (24576 x 64, K = 64, 50 Lloyd iterations, no early stop).
2. Short drone training runs, one per strategy, side by side in one process: mean iteration time and the
   buffer's share of it (insert + selection + CL training), after ``--warmup`` iterations.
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

from apps.train_drone import DroneTrainConfig, drone_buffer, drone_ppo, run_drone
from buffer.kmeans import kmeans
from buffer.strategies import STRATEGIES
from learn.config import cli
from learn.io import read_metrics, write_json
from sim.protocol import resolve_device


@dataclass(kw_only=True)
class BenchBufferConfig:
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
    out: Path | None = None


def bench_kmeans(cfg: BenchBufferConfig, device: str) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(cfg.kmeans_points, cfg.kmeans_dim, generator=g).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    kmeans(x, cfg.kmeans_k, g, max_iter=cfg.kmeans_iters, tol=0.0)  # warm-up
    times = []
    for _ in range(5):
        sync()
        t0 = time.perf_counter()
        res = kmeans(x, cfg.kmeans_k, g, max_iter=cfg.kmeans_iters, tol=0.0)
        sync()
        times.append(time.perf_counter() - t0)
    xn = x.cpu().numpy()
    t0 = time.perf_counter()
    ref = KMeans(cfg.kmeans_k, n_init=1, max_iter=cfg.kmeans_iters, tol=0.0, random_state=0).fit(xn)
    t_sk = time.perf_counter() - t0
    return {
        "torch_ms": 1e3 * float(np.median(times)),
        "sklearn_ms": 1e3 * t_sk,
        "torch_inertia": res.inertia,
        "sklearn_inertia": float(ref.inertia_),
    }


def bench_strategy(cfg: BenchBufferConfig, device: str, strategy: str) -> dict[str, float]:
    ppo = drone_ppo()
    ppo.num_steps_per_env = cfg.num_steps_per_env
    isb = drone_buffer()
    isb.buffer = strategy
    isb.isb_log_every = 0
    with TemporaryDirectory() as tmp:
        run = DroneTrainConfig(
            device=device, num_envs=cfg.num_envs, iterations=cfg.iterations, track="split_s", out=Path(tmp),
            eval_every=0, progress=False, ppo=ppo, isb=isb,
        )  # fmt: skip
        run_drone(run)
        recs = read_metrics(Path(tmp) / "metrics.jsonl")[cfg.warmup :]
    it = [r["time/rollout_s"] + r["time/update_s"] for r in recs]
    buf = [r.get("buffer/time_s", 0.0) for r in recs]
    return {
        "iteration_ms": 1e3 * float(np.mean(it)),
        "buffer_ms": 1e3 * float(np.mean(buf)),
        "buffer_share": float(np.sum(buf) / np.sum(it)),
    }


def main(argv: list[str] | None = None) -> None:
    cfg = cli(BenchBufferConfig, argv)
    device = resolve_device(cfg.device)
    out: dict = {
        "device": device,
        "gpu": torch.cuda.get_device_name(0) if device.startswith("cuda") else None,
    }
    out["kmeans"] = bench_kmeans(cfg, device)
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
