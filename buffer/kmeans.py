"""k-means on the training device in torch: k-means++ seeding, Lloyd iterations, empty clusters re-seeded.

``spherical=True`` clusters directions: points are L2-normalised, assignment maximises cosine similarity and each
centre is the normalised mean of its members (the Obs- and CL-Buffer's clustering). Otherwise Euclidean k-means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class KMeansResult:
    centers: torch.Tensor
    """(K, D) cluster centres (unit norm when spherical)."""
    labels: torch.Tensor
    """(M,) int64 cluster of every point."""
    inertia: float
    """Sum of squared Euclidean distances of points to their centres (on the normalised points if spherical)."""
    iterations: int


def _sq_dists(x: torch.Tensor, c: torch.Tensor, x_sq: torch.Tensor) -> torch.Tensor:
    """(M, K) squared Euclidean distances, via |x|^2 - 2 x.c + |c|^2 (clamped at 0)."""
    return (x_sq[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None, :]).clamp_min_(0.0)


def kmeans_plusplus(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """Greedy k-means++ (Arthur & Vassilvitskii; scikit-learn's variant): each next centre is the best of
    2 + log(k) candidates drawn with probability proportional to D(x)^2.

    The uniforms are drawn up front (CPU generator) so that the loop runs on the device without host syncs."""
    m = x.shape[0]
    trials = 2 + int(math.log(k))
    x_sq = (x * x).sum(1)
    u = torch.rand(k, trials, generator=generator).to(x.device)
    first = (u[0, :1] * m).long().clamp(max=m - 1)
    centers = [x[first]]
    d2 = _sq_dists(x, centers[0], x_sq).squeeze(1)
    for i in range(1, k):
        cdf = d2.cumsum(0)
        cand = torch.searchsorted(cdf, u[i] * cdf[-1]).clamp(max=m - 1)  # (trials,)
        d2_cand = torch.minimum(d2[:, None], _sq_dists(x, x[cand], x_sq))  # (m, trials)
        best = d2_cand.sum(0).argmin()
        centers.append(x[cand[best]][None])
        d2 = d2_cand[:, best]
    return torch.cat(centers, 0)


def kmeans(
    x: torch.Tensor,
    k: int,
    generator: torch.Generator,
    max_iter: int = 100,
    tol: float = 1e-4,
    spherical: bool = False,
    n_init: int = 1,
) -> KMeansResult:
    """Cluster the rows of ``x`` (M, D) into ``k`` groups; the best (lowest inertia) of ``n_init`` seedings.

    Stops when the centres move less than ``tol`` (relative to the data's mean variance, like scikit-learn) or
    after ``max_iter`` Lloyd iterations. An empty cluster is re-seeded at the point farthest from its centre."""
    if not 1 <= k <= x.shape[0]:
        raise ValueError(f"k-means: need 1 <= k <= number of points, got k={k}, points={x.shape[0]}")
    x = x.float()
    if not bool(torch.isfinite(x).all()):  # one host sync per clustering, not per Lloyd iteration
        raise ValueError("k-means: the points contain NaN or infinite values")
    if spherical:
        x = torch.nn.functional.normalize(x, dim=1)
    runs = [_lloyd(x, k, generator, max_iter, tol, spherical) for _ in range(n_init)]
    return min(runs, key=lambda r: r.inertia)


def _lloyd(
    x: torch.Tensor,
    k: int,
    generator: torch.Generator,
    max_iter: int,
    tol: float,
    spherical: bool,
    check_every: int = 5,
) -> KMeansResult:
    x_sq = (x * x).sum(1)
    tol_abs = tol * x.var(0).mean().item() if x.shape[0] > 1 else 0.0
    centers = kmeans_plusplus(x, k, generator)
    labels = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    it = 0
    for it in range(1, max_iter + 1):
        d2 = _sq_dists(x, centers, x_sq)
        labels = d2.argmin(1)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)
        # index_add_ instead of bincount: bincount sizes its output from the data (a host sync on CUDA)
        counts = torch.zeros(k, dtype=x.dtype, device=x.device).index_add_(0, labels, torch.ones_like(x_sq))
        new = sums / counts.clamp_min(1.0)[:, None]
        # empty clusters take the points farthest from their centres (vectorised: no host sync)
        empty = counts == 0
        far = d2.gather(1, labels[:, None]).squeeze(1).topk(min(k, x.shape[0])).indices
        rank = (empty.long().cumsum(0) - 1).clamp(0, far.numel() - 1)
        new = torch.where(empty[:, None], x[far[rank]], new)
        if spherical:
            new = torch.nn.functional.normalize(new, dim=1)
        shift = ((new - centers) ** 2).sum()
        centers = new
        # shift.item() is a host sync: only every check_every iterations
        if it % check_every == 0 and shift.item() <= tol_abs:
            break
    d2 = _sq_dists(x, centers, x_sq)
    labels = d2.argmin(1)
    inertia = d2.gather(1, labels[:, None]).sum().item()
    return KMeansResult(centers=centers, labels=labels, inertia=inertia, iterations=it)


def nearest_to_centers(
    x: torch.Tensor, centers: torch.Tensor, per_center: int, spherical: bool
) -> torch.Tensor:
    """Indices (K * per_center,) of the ``per_center`` points nearest to each centre, over all points (a point may
    serve several centres, as in the authors' code); ordered centre by centre. Cosine similarity if spherical."""
    if spherical:
        score = torch.nn.functional.normalize(x.float(), dim=1) @ centers.T  # (M, K), larger = nearer
    else:
        score = -_sq_dists(x.float(), centers, (x.float() ** 2).sum(1))
    per_center = min(per_center, x.shape[0])
    return score.topk(per_center, dim=0).indices.T.reshape(-1)
