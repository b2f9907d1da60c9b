"""Which of the CL-Buffer's torch pieces repeat bit for bit on a device: ``python -m apps.probe.determinism
--device cuda``.

On one H200 (docs/BENCHMARKS.md, 2026-12-24) the drone grid's Vanilla and Random runs trained twice gave the same
numbers bit for bit, its CL runs parted after 32-175 iterations. This runs the CL-Buffer's own pieces on
synthetic data, each twice from the same seeds, and prints the first step at which the two disagree:
- the projection step as ``InitialStateBuffer.projection_loss`` takes it (D(s) of padded segments under a critic
  nudged a little every step as a PPO step would, the mining, the contrastive loss, backward and Adam), eagerly
  (the ISB replays it from a CUDA graph, ``buffer.cl_step``: not probed here);
- the k-means of the ISB's selection (Euclidean and spherical; eagerly and, as the ISB runs it, from CUDA graphs)
  and the picks nearest to its centres.
Then the probes once more under ``torch.use_deterministic_algorithms(True, warn_only=True)``, to list the ops
PyTorch itself calls nondeterministic on this device. Needs torch only (no Warp): it runs on a GPU machine without
the bundle.
"""

from __future__ import annotations

import argparse
import hashlib
import warnings
from collections.abc import Callable

import torch

from buffer.contrastive import Projection, Segments, contrastive_loss, mine, value_improvement
from buffer.kmeans import KMeansGraphs, kmeans, nearest_to_centers


def digest(*tensors: torch.Tensor) -> str:
    """A short hash of the tensors' bytes: equal digests, equal bits."""
    h = hashlib.sha1()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def projection_steps(
    device: str,
    steps: int = 150,
    obs_dim: int = 48,
    length: int = 50,
    segments: int = 256,
    k: int = 32,
    perturb_at: int | None = None,
) -> list[str]:
    """Digests of (D(s), mined indices, projection parameters) after every projection step. ``perturb_at``: nudge
    one parameter at that step (what a test checks the probe by)."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(length + 1, segments, obs_dim, generator=g).to(device)
    seg = Segments(
        obs,
        torch.randn(length, segments, generator=g).to(device),
        (torch.rand(length, segments, generator=g) < 0.02).to(device),
        torch.randint(10, length + 1, (segments,), generator=g).to(device),
        obs[0],
    )
    with torch.random.fork_rng(devices=[]):  # the nets' weights from seed 1; the caller's RNG untouched
        torch.manual_seed(1)
        critic = torch.nn.Sequential(torch.nn.Linear(obs_dim, 128), torch.nn.ELU(), torch.nn.Linear(128, 1))
        projection = Projection(obs_dim)
    critic.to(device)
    projection.to(device)
    optimizer = torch.optim.Adam(projection.parameters(), lr=1e-3)

    def values(x: torch.Tensor) -> torch.Tensor:
        return critic(x).squeeze(-1)

    d_before = value_improvement(values, seg, 0.99, 0.95)
    out = []
    for step in range(steps):
        with torch.no_grad():  # a PPO step moves the critic a little
            for p in critic.parameters():
                p.add_(1e-3 * torch.randn(p.shape, generator=g).to(device))
        d_after = value_improvement(values, seg, 0.99, 0.95)
        pos, neg = mine(d_after - d_before, k)
        optimizer.zero_grad()
        contrastive_loss(projection(seg.first_obs), pos, neg, 0.1).backward()
        optimizer.step()
        if step == perturb_at:
            with torch.no_grad():
                next(projection.parameters()).view(-1)[0] += 1e-6
        d_before = d_after
        out.append(digest(d_after) + digest(pos, neg) + digest(*projection.parameters()))
    return out


def clustering(
    device: str, spherical: bool, points: int = 50_000, dim: int = 64, k: int = 64, graphs: bool = False
) -> list[str]:
    """Digests of the k-means centres and of the picks nearest to them (4 per centre). ``graphs``: three
    clusterings through one ``KMeansGraphs``, as the ISB's (eager, recorded, replayed; eager on the CPU)."""
    x = torch.randn(points, dim, generator=torch.Generator().manual_seed(0)).to(device)
    # a CPU generator, as the ISB's (InitialStateBuffer.generator)
    generator = torch.Generator().manual_seed(3)
    shared = KMeansGraphs(capture=device.startswith("cuda")) if graphs else None
    out = []
    for _ in range(3 if graphs else 1):
        result = kmeans(x, k, generator, spherical=spherical, graphs=shared)
        out += [digest(result.centers), digest(nearest_to_centers(x, result.centers, 4, spherical))]
    return out


def first_difference(a: list[str], b: list[str]) -> int | None:
    """The first index at which two runs' digests differ (None: the same throughout)."""
    return next((i for i, (x, y) in enumerate(zip(a, b, strict=True)) if x != y), None)


def probes(device: str, steps: int = 150, points: int = 50_000) -> dict[str, Callable[[], list[str]]]:
    """The probes by name: ``steps`` projection steps; k-means of ``points`` points."""
    return {
        "projection step": lambda: projection_steps(device, steps),
        "k-means, Euclidean": lambda: clustering(device, spherical=False, points=points),
        "k-means, spherical": lambda: clustering(device, spherical=True, points=points),
        "k-means, CUDA graphs": lambda: clustering(device, spherical=False, points=points, graphs=True),
    }


def run_twice(chosen: dict[str, Callable[[], list[str]]]) -> dict[str, int | None]:
    """Probe name -> first step at which two runs from the same seeds differ (None: bit for bit the same)."""
    return {name: first_difference(probe(), probe()) for name, probe in chosen.items()}


def nondeterministic_ops(chosen: dict[str, Callable[[], list[str]]]) -> list[str]:
    """The warnings PyTorch's deterministic mode gives for the ops of the ``chosen`` probes (``probes``: on their
    device), one line each."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        previous = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            for probe in chosen.values():
                probe()
        finally:
            torch.use_deterministic_algorithms(previous)
    return sorted({str(w.message).splitlines()[0][:200] for w in caught if "deterministic" in str(w.message)})


def main(argv: list[str] | None = None) -> int:
    """The probe's CLI: 0 when every CL piece repeats bit for bit on the device, 1 (with the piece named)
    otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--steps", type=int, default=150, help="projection steps per run")
    parser.add_argument("--points", type=int, default=50_000, help="points of the k-means (the paper's V)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: torch sees no CUDA device here")
    if args.steps < 1 or args.points < 64:
        parser.error(
            f"--steps must be >= 1 and --points >= 64 (the k-means' K), got {args.steps} and {args.points}"
        )
    chosen = probes(args.device, args.steps, args.points)
    for name, step in run_twice(chosen).items():
        print(f"{name}: {'the same bit for bit' if step is None else f'differs from step {step}'}")
    ops = nondeterministic_ops(chosen)
    print(f"ops PyTorch calls nondeterministic here: {len(ops)}")
    for op in ops:
        print(f"  {op}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
