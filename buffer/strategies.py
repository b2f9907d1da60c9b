"""ISB selection strategies: which N states of the visited-states buffer V to restart from."""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Literal, get_args

import torch

from buffer.kmeans import KMeansGraphs, KMeansRequest, KMeansResult, nearest_to_centers
from learn.hooks import run_alone

Strategy = Literal["none", "random", "obs", "cl", "terminal", "value"]
"""The buffers: none (Vanilla PPO), the paper's Random-, Obs- and CL-Buffer, and its Terminal and Value
baselines."""
STRATEGIES: tuple[str, ...] = get_args(Strategy)
CLUSTERING: tuple[str, ...] = ("obs", "cl")
"""The strategies that cluster V with k-means (their K, k-means settings and seeding apply to them only)."""


@dataclass
class SelectionContext:
    """What a strategy may look at; expensive quantities are computed lazily."""

    obs: torch.Tensor
    """(M, O) observations of V."""
    terminal_candidates: Callable[[], torch.Tensor]
    """() -> indices of the states in the Terminal buffer's window before a failure (a few per episode)."""
    values: Callable[[], torch.Tensor]
    """() -> (M,) critic values of the states."""
    embed: Callable[[], torch.Tensor] | None
    """() -> (M, E) CL embeddings (None without a projection net)."""
    num_clusters: int
    kmeans_iters: int
    kmeans_tol: float
    kmeans_max_points: int
    generator: torch.Generator
    kmeans_seeding: str = "kmeans++"
    """``buffer.kmeans.SEEDINGS``: how the clustering strategies' k-means seeds."""
    kmeans_sums: str = "sorted"
    """``buffer.kmeans.SUMS``: how their Lloyd steps sum the clusters."""
    kmeans_graphs: KMeansGraphs | None = None
    """The k-means' CUDA graphs (None: eager)."""
    centers: torch.Tensor | None = None
    """Set by the clustering strategies: the (K, E) unit-norm centres in the space they clustered."""
    warm_centers: torch.Tensor | None = None
    """The previous selection's (K, E) centres to start the k-means from (``BufferConfig.kmeans_warm_start``;
    None, or centres of another shape: a seeding)."""
    kmeans_iterations: int | None = None
    """Set by the clustering strategies: the Lloyd iterations their k-means ran (``kmeans_iters`` when it did not
    converge first), which bounds what a selection costs."""


Selection = tuple[torch.Tensor, torch.Tensor]
"""Indices into V of the selected states and a cluster label per state."""


def _cluster_select(
    x: torch.Tensor, n: int, ctx: SelectionContext
) -> Generator[KMeansRequest, KMeansResult, Selection]:
    """Spherical k-means with K centres (yielded as a request), then the N/K states nearest to each centre;
    labels = their centre."""
    k = ctx.num_clusters
    fit_on = x
    if x.shape[0] > ctx.kmeans_max_points:
        sub = torch.randperm(x.shape[0], generator=ctx.generator)[: ctx.kmeans_max_points].to(x.device)
        fit_on = x[sub]
    warm = ctx.warm_centers
    init = warm if warm is not None and tuple(warm.shape) == (k, fit_on.shape[1]) else None
    res = yield KMeansRequest(
        fit_on,
        k,
        ctx.generator,
        ctx.kmeans_iters,
        ctx.kmeans_tol,
        spherical=True,
        graphs=ctx.kmeans_graphs,
        seeding=ctx.kmeans_seeding,
        sums=ctx.kmeans_sums,
        init=init,
    )
    ctx.centers, ctx.kmeans_iterations = res.centers, res.iterations
    per = max(1, n // k)
    idx = nearest_to_centers(x, res.centers, per, spherical=True)
    labels = torch.arange(k, device=x.device).repeat_interleave(min(per, x.shape[0]))
    return idx, labels


def select(strategy: str, ctx: SelectionContext, n: int) -> Selection:
    """Indices into V of the selected states and a cluster label per state (0 for unclustered strategies)."""
    return run_alone(select_steps(strategy, ctx, n))


def select_steps(
    strategy: str, ctx: SelectionContext, n: int
) -> Generator[KMeansRequest, KMeansResult, Selection]:
    """``select`` as a generator: the clustering strategies yield their k-means (a ``KMeansRequest``) and take back
    its result, so that a pack runs its runs' clusterings side by side (``buffer.kmeans.kmeans_many``)."""
    m = ctx.obs.shape[0]
    zeros = torch.zeros(min(n, m), dtype=torch.long, device=ctx.obs.device)
    if strategy == "random":
        idx = torch.randint(m, (n,), generator=ctx.generator, device="cpu").to(ctx.obs.device)
        return idx, torch.zeros(n, dtype=torch.long, device=ctx.obs.device)
    if strategy == "obs":
        return (yield from _cluster_select(ctx.obs, n, ctx))
    if strategy == "cl":
        if ctx.embed is None:
            raise ValueError("the cl strategy needs a projection network")
        return (yield from _cluster_select(ctx.embed(), n, ctx))
    # terminal: states close to failures, drawn from a window before the end, not its last step
    if strategy == "terminal":
        cand = ctx.terminal_candidates()
        k = cand.numel()
        if k == 0:
            return cand, cand
        if k >= n:
            draw = torch.randperm(k, generator=ctx.generator)[:n]
        else:
            draw = torch.randint(k, (n,), generator=ctx.generator)
        return cand[draw.to(cand.device)], torch.zeros(n, dtype=torch.long, device=cand.device)
    if strategy == "value":
        return ctx.values().topk(min(n, m)).indices, zeros
    raise ValueError(f"unknown buffer strategy {strategy!r}")
