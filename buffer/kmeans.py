"""k-means on the training device in torch: k-means++ seeding, Lloyd iterations, empty clusters re-seeded.

``spherical=True`` clusters directions: points are L2-normalised, assignment maximises cosine similarity and each
centre is the normalised mean of its members (the Obs- and CL-Buffer's clustering). Otherwise Euclidean k-means.
"""

from __future__ import annotations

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
    """Arthur & Vassilvitskii's seeding: each next centre drawn with probability proportional to D(x)^2."""
    m = x.shape[0]
    x_sq = (x * x).sum(1)
    first = torch.randint(m, (1,), generator=generator, device="cpu").to(x.device)
    centers = [x[first]]
    d2 = _sq_dists(x, centers[0], x_sq).squeeze(1)
    for _ in range(1, k):
        total = d2.sum()
        probs = d2 / total if total > 0 else torch.full_like(d2, 1.0 / m)
        idx = torch.multinomial(probs.cpu(), 1, generator=generator).to(x.device)
        centers.append(x[idx])
        d2 = torch.minimum(d2, _sq_dists(x, x[idx], x_sq).squeeze(1))
    return torch.cat(centers, 0)


def kmeans(
    x: torch.Tensor,
    k: int,
    generator: torch.Generator,
    max_iter: int = 100,
    tol: float = 1e-4,
    spherical: bool = False,
) -> KMeansResult:
    """Cluster the rows of ``x`` (M, D) into ``k`` groups.

    Stops when the centres move less than ``tol`` (relative to the data's mean variance, like scikit-learn) or
    after ``max_iter`` Lloyd iterations. An empty cluster is re-seeded at the point farthest from its centre."""
    if not 1 <= k <= x.shape[0]:
        raise ValueError(f"k-means: need 1 <= k <= number of points, got k={k}, points={x.shape[0]}")
    x = x.float()
    if spherical:
        x = torch.nn.functional.normalize(x, dim=1)
    x_sq = (x * x).sum(1)
    tol_abs = tol * x.var(0).mean().item() if x.shape[0] > 1 else 0.0
    centers = kmeans_plusplus(x, k, generator)
    labels = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    it = 0
    for it in range(1, max_iter + 1):
        d2 = _sq_dists(x, centers, x_sq)
        labels = d2.argmin(1)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)
        counts = torch.bincount(labels, minlength=k).to(x.dtype)
        new = sums / counts.clamp_min(1.0)[:, None]
        empty = counts == 0
        if bool(empty.any()):
            far = d2.gather(1, labels[:, None]).squeeze(1).topk(int(empty.sum())).indices
            new[empty] = x[far]
        if spherical:
            new = torch.nn.functional.normalize(new, dim=1)
        shift = ((new - centers) ** 2).sum().item()
        centers = new
        if shift <= tol_abs:
            break
    d2 = _sq_dists(x, centers, x_sq)
    labels = d2.argmin(1)
    inertia = d2.gather(1, labels[:, None]).sum().item()
    return KMeansResult(centers=centers, labels=labels, inertia=inertia, iterations=it)


def nearest_to_centers(x: torch.Tensor, centers: torch.Tensor, per_center: int, spherical: bool) -> torch.Tensor:
    """Indices (K * per_center,) of the ``per_center`` points nearest to each centre, over all points (a point may
    serve several centres, as in the authors' code); ordered centre by centre. Cosine similarity if spherical."""
    if spherical:
        score = torch.nn.functional.normalize(x.float(), dim=1) @ centers.T  # (M, K), larger = nearer
    else:
        score = -_sq_dists(x.float(), centers, (x.float() ** 2).sum(1))
    per_center = min(per_center, x.shape[0])
    return score.topk(per_center, dim=0).indices.T.reshape(-1)
