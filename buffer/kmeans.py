"""k-means on the training device in torch: k-means++ (or random) seeding, Lloyd iterations, empty clusters re-seeded.

``spherical=True`` clusters directions: points are L2-normalised, assignment maximises cosine similarity and each
centre is the normalised mean of its members (the Obs- and CL-Buffer's clustering). Otherwise Euclidean k-means.

At the ISB's sizes (16 384 points, K = 64) the clustering is launch-bound on a GPU: the seeding is 64 dependent
steps and a Lloyd iteration ~15 small kernels. ``KMeansGraphs`` replays both from CUDA graphs once a problem shape
repeats (the ISB's does once V is full): the seeding as one graph, ``CHECK_EVERY`` Lloyd iterations as another,
the convergence test read between them as the eager loop reads it.

One such clustering leaves most of the GPU idle (small kernels, one after another), so a pack's clustering runs
took turns at ~0.05 s each on an H100/H200 (docs/BENCHMARKS.md). ``kmeans_many`` runs several requests'
(``KMeansRequest``) replayed Lloyd iterations side by side, each on the CUDA stream its graphs were captured on
(``KMeansGraphs.stream``: a graph keeps its capture stream's cuBLAS workspace, so two graphs of one stream must not
replay at the same time), with the same numbers each gets alone.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch


@dataclass
class KMeansResult:
    """One clustering's outcome: centres, every point's label, the inertia and the Lloyd iterations run."""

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


CHECK_EVERY = 5
"""Lloyd iterations between two convergence tests (each test reads the device once)."""

SUMS = ("sorted", "onehot")
"""How a Lloyd step sums each cluster's points, the same bits on every call either way: ``sorted`` (CUDA's
``index_put_(accumulate=True)``, which sorts the labels; the CPU's row-order ``index_add_``) or ``onehot`` (a
(K, M) one-hot matrix times the points: one GEMM, no sort; other rounding than ``sorted``)."""

SEEDINGS = ("kmeans++", "random")
"""k-means++ (scikit-learn's greedy variant, ours by default) or k distinct points drawn uniformly (the authors'
``fast_pytorch_kmeans`` with its random init)."""


def seeding_draws(
    k: int, generator: torch.Generator, device: torch.device | str, m: int = 0, seeding: str = "kmeans++"
) -> torch.Tensor:
    """What the seeding draws, up front, so that the seeding itself runs on the device without host syncs: k-means++
    (k, 2 + log k) uniforms; random the (k,) indices of k distinct points of the ``m``. Drawn where ``generator``
    lives (the ISB's is a CPU generator; a CUDA one draws on its GPU), then moved to ``device``."""
    on = generator.device
    if seeding == "random":
        return torch.randperm(m, generator=generator, device=on)[:k].to(device)
    return torch.rand(k, 2 + int(math.log(k)), generator=generator, device=on).to(device)


def _seed_centers(x: torch.Tensor, x_sq: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The initial centres from ``seeding_draws``' draws: indices (random seeding) or uniforms (k-means++)."""
    return x.index_select(0, u) if u.dtype == torch.int64 else _plusplus(x, x_sq, u)


def kmeans_plusplus(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """Greedy k-means++ (Arthur & Vassilvitskii; scikit-learn's variant): each next centre is the best of
    2 + log(k) candidates drawn with probability proportional to D(x)^2."""
    return _plusplus(x, (x * x).sum(1), seeding_draws(k, generator, x.device))


def _plusplus(x: torch.Tensor, x_sq: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The seeding from its uniforms ``u`` (k, trials): device work only."""
    m, k = x.shape[0], u.shape[0]
    first = (u[0, :1] * m).long().clamp(max=m - 1)
    centers = [x[first]]
    d2 = _sq_dists(x, centers[0], x_sq).squeeze(1)
    for i in range(1, k):
        cdf = d2.cumsum(0)
        cand = torch.searchsorted(cdf, u[i] * cdf[-1]).clamp(max=m - 1)  # (trials,)
        d2_cand = torch.minimum(d2[:, None], _sq_dists(x, x[cand], x_sq))  # (m, trials)
        best = d2_cand.sum(0).argmin().reshape(1)  # index_select, not [best]: no host read under a capture
        centers.append(x.index_select(0, cand.index_select(0, best)))
        d2 = d2_cand.index_select(1, best).squeeze(1)
    return torch.cat(centers, 0)


def kmeans(
    x: torch.Tensor,
    k: int,
    generator: torch.Generator,
    max_iter: int = 100,
    tol: float = 1e-4,
    spherical: bool = False,
    n_init: int = 1,
    graphs: KMeansGraphs | None = None,
    seeding: str = "kmeans++",
    sums: str = "sorted",
    init: torch.Tensor | None = None,
) -> KMeansResult:
    """Cluster the rows of ``x`` (M, D) into ``k`` groups; the best (lowest inertia) of ``n_init`` seedings
    (``SEEDINGS``); the clusters' sums as ``sums`` says (``SUMS``). ``init`` (k, D): start the Lloyd iterations
    from these centres instead of a seeding (a warm start: the previous clustering of slowly changing points
    converges in a few iterations; one run, ``n_init`` 1). The seeding's draws are taken either way, so the
    generator's stream does not depend on it.

    Stops when the centres move less than ``tol`` (relative to the data's mean variance, like scikit-learn) or
    after ``max_iter`` Lloyd iterations. An empty cluster is re-seeded at the point farthest from its centre.
    With ``graphs`` the seeding and the Lloyd iterations run through it (the same steps; CUDA graphs where it
    captures)."""
    x = _checked_points(x, k, seeding, spherical, sums)
    init = _checked_init(init, x, k, n_init, spherical)
    runs = [
        _lloyd(_start(x, k, generator, tol, seeding, sums, init), max_iter, spherical, graphs)
        for _ in range(n_init)
    ]
    return min(runs, key=lambda r: r.inertia)


def _checked_points(
    x: torch.Tensor, k: int, seeding: str, spherical: bool, sums: str = "sorted"
) -> torch.Tensor:
    """The points as float32 (unit norm if spherical); a one-line ValueError for a bad k, seeding, sums or
    point."""
    if sums not in SUMS:
        raise ValueError(f"k-means: sums must be one of {', '.join(SUMS)}, got {sums!r}")
    if not 1 <= k <= x.shape[0]:
        raise ValueError(f"k-means: need 1 <= k <= number of points, got k={k}, points={x.shape[0]}")
    if seeding not in SEEDINGS:
        raise ValueError(f"k-means: seeding must be one of {', '.join(SEEDINGS)}, got {seeding!r}")
    x = x.float()
    if not bool(torch.isfinite(x).all()):  # one host sync per clustering, not per Lloyd iteration
        raise ValueError("k-means: the points contain NaN or infinite values")
    return torch.nn.functional.normalize(x, dim=1) if spherical else x


def _checked_init(
    init: torch.Tensor | None, x: torch.Tensor, k: int, n_init: int, spherical: bool
) -> torch.Tensor | None:
    """A warm start's centres as float32 on the points' device (unit norm if spherical); a one-line ValueError
    for a shape other than (k, D), several runs or a non-finite centre."""
    if init is None:
        return None
    if tuple(init.shape) != (k, x.shape[1]) or n_init != 1:
        raise ValueError(f"k-means: init must be ({k}, {x.shape[1]}) with n_init 1, got {tuple(init.shape)}")
    init = init.to(device=x.device, dtype=torch.float32)
    if not bool(torch.isfinite(init).all()):
        raise ValueError("k-means: the initial centres contain NaN or infinite values")
    return torch.nn.functional.normalize(init, dim=1) if spherical else init


@dataclass
class _Start:
    """What one seeding-and-Lloyd run needs beside its problem: the points, their squared norms, the absolute
    tolerance, ``seeding_draws``' draws and how the Lloyd steps sum the clusters (``SUMS``)."""

    x: torch.Tensor
    x_sq: torch.Tensor
    tol_abs: float
    u: torch.Tensor
    sums: str = "sorted"
    init: torch.Tensor | None = None
    """The warm start's centres (``kmeans``' ``init``), used instead of the seeding; None: seed."""


def _start(
    x: torch.Tensor,
    k: int,
    generator: torch.Generator,
    tol: float,
    seeding: str,
    sums: str = "sorted",
    init: torch.Tensor | None = None,
) -> _Start:
    tol_abs = tol * x.var(0).mean().item() if x.shape[0] > 1 else 0.0
    u = seeding_draws(k, generator, x.device, x.shape[0], seeding)
    return _Start(x, (x * x).sum(1), tol_abs, u, sums, init)


def _result(start: _Start, centers: torch.Tensor, iterations: int) -> KMeansResult:
    d2 = _sq_dists(start.x, centers, start.x_sq)
    labels = d2.argmin(1)
    inertia = d2.gather(1, labels[:, None]).sum().item()
    return KMeansResult(centers=centers, labels=labels, inertia=inertia, iterations=iterations)


def _lloyd(start: _Start, max_iter: int, spherical: bool, graphs: KMeansGraphs | None) -> KMeansResult:
    """Seeding and Lloyd iterations from ``start``, through ``graphs`` where given, one problem alone."""
    if graphs is not None:
        centers, it = graphs.fit(start, max_iter, spherical)
    else:  # the same steps on buffers of this call's own
        problem = _Problem.of(start, spherical)
        centers, it = _fit(problem, start, max_iter)
    return _result(start, centers, it)


@dataclass
class KMeansRequest:
    """One clustering, ``kmeans``' arguments: what a strategy asks for (``buffer.strategies.select_steps``), so that
    a pack of runs can answer its runs' requests together (``run_many``); a run alone answers it at once
    (``run``)."""

    x: torch.Tensor
    k: int
    generator: torch.Generator
    max_iter: int = 100
    tol: float = 1e-4
    spherical: bool = False
    n_init: int = 1
    graphs: KMeansGraphs | None = None
    seeding: str = "kmeans++"
    sums: str = "sorted"
    init: torch.Tensor | None = None

    def run(self) -> KMeansResult:
        """``kmeans`` of this request alone (its fields are ``kmeans``' arguments, by name)."""
        return kmeans(**vars(self))

    @staticmethod
    def run_many(requests: list[KMeansRequest]) -> list[KMeansResult]:
        return kmeans_many(requests)


def kmeans_many(requests: list[KMeansRequest]) -> list[KMeansResult]:
    """Every request's ``kmeans`` result, the numbers it gets alone. The requests whose graphs are ready for their
    problem (``KMeansGraphs.ready``: on CUDA recorded and checked, the ISB's once V is full) seed and iterate side
    by side (``_fit_side_by_side``); the others, and all where two share a ``KMeansGraphs``, run one after
    another."""
    graphs = [r.graphs for r in requests if r.graphs is not None]
    if len({id(g) for g in graphs}) < len(graphs):
        return [r.run() for r in requests]
    out: list[KMeansResult | None] = [None] * len(requests)
    side: list[tuple[int, KMeansRequest, _Start]] = []
    for i, r in enumerate(requests):
        if r.graphs is None or r.n_init != 1:
            out[i] = r.run()
            continue
        x = _checked_points(r.x, r.k, r.seeding, r.spherical, r.sums)
        init = _checked_init(r.init, x, r.k, r.n_init, r.spherical)
        start = _start(x, r.k, r.generator, r.tol, r.seeding, r.sums, init)
        if r.graphs.ready(start, r.spherical):
            side.append((i, r, start))
        else:
            out[i] = _lloyd(start, r.max_iter, r.spherical, r.graphs)
    problems = [r.graphs._problem_for(start, r.spherical) for _, r, start in side]
    streams = [r.graphs.stream(start.x.device) for _, r, start in side]
    fits = _fit_side_by_side(
        problems, [start for *_, start in side], [r.max_iter for _, r, _ in side], streams
    )
    for (i, _, start), (centers, it) in zip(side, fits, strict=True):
        out[i] = _result(start, centers, it)
    return out


def _fit_side_by_side(
    problems: list[_Problem],
    starts: list[_Start],
    max_iters: list[int],
    streams: list[torch.cuda.Stream | None],
) -> list[tuple[torch.Tensor, int]]:
    """Seeding and Lloyd iterations (``_fit``) of several problems at once, the (centres, iterations) each gets
    alone: each problem's seeding and ``CHECK_EVERY``-iteration blocks on its stream of ``streams`` (distinct
    streams, those its graphs were captured on; after the inputs' copy), the shifts of a block read once every
    problem still iterating has queued it (each read waits for its own stream only), the iterations past the last
    test and the centres' copies on the current stream after every stream's work. With streams None (the CPU, or
    ``_fit``'s one problem) the same steps on the current stream, one problem after another, block by block."""
    if not problems:
        return []
    streams = [] if streams[0] is None else streams
    main = torch.cuda.current_stream(starts[0].x.device) if streams else None

    def on(j: int):
        return torch.cuda.stream(streams[j]) if streams else contextlib.nullcontext()

    for problem, start in zip(problems, starts, strict=True):
        problem.x.copy_(start.x)
        problem.u.copy_(start.u)
        if problem.init is not None:
            problem.init.copy_(start.init)
    for j, problem in enumerate(problems):
        if streams:
            streams[j].wait_stream(main)
        with on(j):
            problem.seed()
    its, converged = [0] * len(problems), [False] * len(problems)
    while block := [
        j for j in range(len(problems)) if not converged[j] and its[j] + CHECK_EVERY <= max_iters[j]
    ]:
        for j in block:
            with on(j):
                problems[j].iterate()
            its[j] += CHECK_EVERY
        for j in block:
            with on(j):
                converged[j] = problems[j].shift.item() <= starts[j].tol_abs
    for stream in streams:
        main.wait_stream(stream)
    out = []
    for j, problem in enumerate(problems):
        centers = problem.centers.clone()
        if not converged[j]:  # the rest of max_iter, past the last test (eager, as kmeans runs them)
            for _ in range(max_iters[j] - its[j]):
                centers, _ = lloyd_step(problem.x, problem.x_sq, centers, problem.spherical, problem.sums)
            its[j] = max_iters[j]
        out.append((centers, its[j]))
    return out


def cluster_sums(labels: torch.Tensor, values: torch.Tensor, k: int, sums: str = "sorted") -> torch.Tensor:
    """(k, D) sums of the rows of ``values`` (M, D) per label in [0, k), the same bits on every call.

    CUDA's ``index_add_`` adds with atomics in whatever order its threads arrive, so two runs (or a graph's replay
    and the eager steps) could end with other centres and pick other ISB states; CUDA's
    ``index_put_(accumulate=True)`` sorts the labels and adds each cluster's rows in order. On the CPU
    ``index_add_`` already adds in row order, where ``index_put_`` may not. (No ``bincount``: it sizes its
    output from the data, a host sync on CUDA.) ``sums="onehot"``: a (K, M) one-hot matrix times ``values``, one
    GEMM and no sort (``SUMS``)."""
    if sums == "onehot":
        return _onehot(labels, k).to(values.dtype) @ values
    out = values.new_zeros(k, values.shape[1])
    if values.is_cuda:
        return out.index_put_((labels,), values, accumulate=True)
    return out.index_add_(0, labels, values)


def _onehot(labels: torch.Tensor, k: int) -> torch.Tensor:
    """(k, M) bool: row j marks the points labelled j."""
    return labels[None, :] == torch.arange(k, device=labels.device)[:, None]


def cluster_counts(labels: torch.Tensor, k: int) -> torch.Tensor:
    """(k,) members of every label in [0, k): a compare and a sum, exact and without the sort that
    ``cluster_sums`` needs on CUDA (nor ``bincount``'s host sync)."""
    return (labels[:, None] == torch.arange(k, device=labels.device)).sum(0)


def lloyd_step(
    x: torch.Tensor, x_sq: torch.Tensor, centers: torch.Tensor, spherical: bool, sums: str = "sorted"
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Lloyd iteration: (new centres (K, D), their squared shift summed over the centres), no host sync;
    ``sums`` as ``cluster_sums`` takes it."""
    k = centers.shape[0]
    d2 = _sq_dists(x, centers, x_sq)
    labels = d2.argmin(1)
    if sums == "onehot":  # one one-hot matrix gives the GEMM's sums and, exactly, the counts
        onehot = _onehot(labels, k).to(x.dtype)
        totals, counts = onehot @ x, onehot.sum(1)
    else:
        totals, counts = cluster_sums(labels, x, k), cluster_counts(labels, k).to(x.dtype)
    new = totals / counts.clamp_min(1.0)[:, None]
    # empty clusters take the points farthest from their centres (vectorised: no host sync)
    empty = counts == 0
    far = d2.gather(1, labels[:, None]).squeeze(1).topk(min(k, x.shape[0])).indices
    rank = (empty.long().cumsum(0) - 1).clamp(0, far.numel() - 1)
    new = torch.where(empty[:, None], x[far[rank]], new)
    if spherical:
        new = torch.nn.functional.normalize(new, dim=1)
    return new, ((new - centers) ** 2).sum()


class _Problem:
    """Static buffers and the two steps of one problem shape: the seeding (points and ``seeding_draws``' draws
    ``u`` in, centres out) and ``CHECK_EVERY`` Lloyd iterations (centres in place, the last iteration's shift
    out). ``record`` captures each step as a CUDA graph; until then (and on the CPU) ``seed`` / ``iterate`` run
    them eagerly."""

    def __init__(
        self,
        m: int,
        d: int,
        u: torch.Tensor,
        spherical: bool,
        device: torch.device,
        sums: str = "sorted",
        warm: bool = False,
    ):
        f32 = {"dtype": torch.float32, "device": device}  # kmeans clusters float32 points
        self.x = torch.empty(m, d, **f32)
        self.u = torch.empty(u.shape, dtype=u.dtype, device=device)
        self.x_sq = torch.empty(m, **f32)
        self.centers = torch.empty(u.shape[0], d, **f32)
        self.init = torch.empty(u.shape[0], d, **f32) if warm else None
        """A warm start's centres, copied in by ``_fit_side_by_side``; the seeding step then copies them."""
        self.shift = torch.empty((), **f32)
        self.spherical, self.sums = spherical, sums
        self.graphs: tuple[torch.cuda.CUDAGraph, torch.cuda.CUDAGraph] | None = None
        self.checked = False
        """Whether a replay of ``graphs`` was compared with the eager steps (``KMeansGraphs.fit``)."""

    @staticmethod
    def of(start: _Start, spherical: bool) -> _Problem:
        """Buffers for ``start``'s problem (its points, draws and sums, warm or seeded)."""
        x = start.x
        warm = start.init is not None
        return _Problem(x.shape[0], x.shape[1], start.u, spherical, x.device, start.sums, warm)

    def _seed(self) -> None:
        self.x_sq.copy_((self.x * self.x).sum(1))
        if self.init is not None:
            self.centers.copy_(self.init)
        else:
            self.centers.copy_(_seed_centers(self.x, self.x_sq, self.u))

    def _iterate(self) -> None:
        centers = self.centers
        for _ in range(CHECK_EVERY):
            centers, shift = lloyd_step(self.x, self.x_sq, centers, self.spherical, self.sums)
        self.centers.copy_(centers)
        self.shift.copy_(shift)

    def seed(self) -> None:
        self.graphs[0].replay() if self.graphs is not None else self._seed()

    def iterate(self) -> None:
        self.graphs[1].replay() if self.graphs is not None else self._iterate()

    def record(self, stream: torch.cuda.Stream) -> None:
        """Capture both steps on ``stream``, where ``kmeans_many`` replays them side by side with other problems'
        (a graph keeps the cuBLAS workspace of its capture stream: graphs captured on one stream, such as torch's
        default capture stream, must not replay at the same time), after one eager run of each there (the stream's
        cuBLAS handle and workspace exist before the capture); the buffers' contents after it are not defined,
        ``fit`` fills them anew."""
        self.checked = False
        current = torch.cuda.current_stream(stream.device)
        stream.wait_stream(current)
        try:
            with torch.cuda.stream(stream):
                self._seed()
                self._iterate()
            seed, lloyd = torch.cuda.CUDAGraph(), torch.cuda.CUDAGraph()
            with torch.cuda.graph(seed, stream=stream, capture_error_mode="thread_local"):
                self._seed()
            with torch.cuda.graph(lloyd, pool=seed.pool(), stream=stream, capture_error_mode="thread_local"):
                self._iterate()
        finally:
            current.wait_stream(stream)
        self.graphs = (seed, lloyd)


class KMeansGraphs:
    """``kmeans(..., graphs=...)``'s seeding and Lloyd iterations from CUDA graphs, per problem shape (points,
    dimension, K, spherical). A shape's first clustering runs the steps eagerly, its second records them, later
    ones replay; only the latest shape is kept (the ISB's grows with V until V is full, then stays). With
    ``capture=False`` (the CPU) the same steps always run eagerly, so the tests can check the loop's numbers. A
    capture that fails leaves the clustering eager for good, with a note."""

    def __init__(self, capture: bool):
        self.capture = capture
        self.failed: str | None = None
        self.captures = 0
        self._key: tuple | None = None
        self._problem: _Problem | None = None
        self._seen = 0
        self._stream: torch.cuda.Stream | None = None

    def stream(self, device: torch.device) -> torch.cuda.Stream | None:
        """The CUDA stream of this clustering's graphs (captured and, side by side, replayed there); a stream of
        its own also where the steps run eagerly; None on the CPU."""
        if device.type != "cuda":
            return None
        if self._stream is None:
            self._stream = torch.cuda.Stream(device)
        return self._stream

    @staticmethod
    def _key_of(start: _Start, spherical: bool) -> tuple:
        warm = start.init is not None
        return (*start.x.shape, *start.u.shape, start.u.dtype, spherical, start.sums, warm, start.x.device)

    def ready(self, start: _Start, spherical: bool) -> bool:
        """Whether a fit of this problem would replay checked graphs (with capture off: run the steps of a problem
        seen before), with nothing to record or check first: what ``kmeans_many`` runs side by side."""
        if self.failed is not None or self._problem is None or self._key_of(start, spherical) != self._key:
            return False
        return not self.capture or (self._problem.graphs is not None and self._problem.checked)

    def _problem_for(self, start: _Start, spherical: bool) -> _Problem:
        key = self._key_of(start, spherical)
        if key != self._key:
            self._key, self._seen = key, 0
            self._problem = _Problem.of(start, spherical)
        self._seen += 1
        problem = self._problem
        if self.capture and self.failed is None and problem.graphs is None and self._seen >= 2:
            self._record(problem)
        return problem

    def _record(self, problem: _Problem) -> None:
        from learn.graph_capture import UnrecoverableCapture, restored_on_failure

        try:
            with restored_on_failure(problem.x.device):
                problem.record(self.stream(problem.x.device))
            self.captures += 1
        except UnrecoverableCapture:
            raise
        except RuntimeError as e:
            self.failed = f"{type(e).__name__}: {e}"
            problem.graphs = None
            print(f"note: no CUDA graph of the k-means ({self.failed}); it runs eagerly", flush=True)

    def fit(self, start: _Start, max_iter: int, spherical: bool) -> tuple[torch.Tensor, int]:
        """Seed from ``start.u``, then Lloyd iterations as ``kmeans`` runs them: (centres, iterations run). The
        first fit replayed from new graphs is checked once against the same steps run eagerly; a replay that
        disagrees ends the graphs (with a note) and the eager result is used."""
        problem = self._problem_for(start, spherical)
        centers, it = _fit(problem, start, max_iter)
        if problem.graphs is not None and not problem.checked:
            graphs, problem.graphs = problem.graphs, None
            want, want_it = _fit(problem, start, max_iter)
            problem.graphs, problem.checked = graphs, True
            if want_it != it or not torch.allclose(centers, want, rtol=1e-3, atol=1e-4):
                self.failed, problem.graphs = "its first replay differs from the eager steps", None
                print(f"note: no CUDA graph of the k-means ({self.failed}); it runs eagerly", flush=True)
                return want, want_it
        return centers, it


def _fit(problem: _Problem, start: _Start, max_iter: int) -> tuple[torch.Tensor, int]:
    """Seeding from ``start``, then Lloyd iterations on ``problem``'s buffers (replayed where it holds graphs), on
    the current stream, until the centres' shift, read every ``CHECK_EVERY`` iterations (a host sync each), is at
    most ``start.tol_abs``, or ``max_iter``: (centres, iterations run). ``_fit_side_by_side`` of one problem."""
    return _fit_side_by_side([problem], [start], [max_iter], [None])[0]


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
