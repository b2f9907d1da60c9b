"""Initial-state buffer: V's ring and filters, k-means, selection, CL mining and loss, wiring into training."""

import math

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

from buffer.contrastive import (
    Projection,
    Segments,
    contrastive_loss,
    draw_segments,
    mine,
    value_improvement,
)
from buffer.kmeans import CHECK_EVERY, KMeansGraphs, cluster_counts, cluster_sums, kmeans, nearest_to_centers
from buffer.visited import RolloutVisits, VisitedStates, VisitFilter, episode_progress


def rollout(T, N, reward=1.0, dones=None, starts=None, nominal=None, offset=0.0):
    """States carry (time, env, offset) so that entries are recognisable."""
    t = torch.arange(T, dtype=torch.float32)[:, None].expand(T, N)
    e = torch.arange(N, dtype=torch.float32)[None, :].expand(T, N)
    states = torch.stack([t, e, torch.full((T, N), offset)], dim=-1)
    z = torch.zeros(T, N, dtype=torch.bool)
    return RolloutVisits(
        states=states,
        obs=states.clone(),
        rewards=torch.full((T, N), reward) if not torch.is_tensor(reward) else reward,
        dones=z.clone() if dones is None else dones,
        starts=z.clone() if starts is None else starts,
        from_nominal=torch.ones(T, N, dtype=torch.bool) if nominal is None else nominal,
    )


def test_episode_progress_hand_computed():
    rewards = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    starts = torch.tensor([[False], [False], [True], [False]])
    steps, acc = episode_progress(rewards, starts, torch.tensor([5]), torch.tensor([10.0]))
    assert steps.squeeze(1).tolist() == [5, 6, 0, 1]
    assert acc.squeeze(1).tolist() == [10.0, 11.0, 0.0, 3.0]


def test_restart_counts_hand_computed():
    """Episodes ended in a rollout and how many restarted from the ISB, read off the next step's start flags
    (and, for the last step, which episodes run from the ISB now)."""
    from buffer.isb import restart_counts

    dones = torch.tensor([[1, 0], [0, 1], [1, 1]], dtype=torch.bool)
    from_nominal = torch.tensor([[1, 1], [0, 1], [1, 0]], dtype=torch.bool)
    # step 0: env 0 ended, step 1 began off-nominal -> 1; step 1: env 1 -> 1; last step: env 0 runs from the ISB
    assert restart_counts(dones, from_nominal, torch.tensor([True, False])).tolist() == [4, 3]
    assert restart_counts(
        dones, torch.ones(3, 2, dtype=torch.bool), torch.zeros(2, dtype=torch.bool)
    ).tolist() == [
        4,
        0,
    ]


def test_group_shares_of_v_and_of_the_picks():
    """V's states and the picked ones (a state picked twice counts twice) per group, as shares; an empty group
    is 0."""
    from buffer.isb import group_shares

    groups = torch.tensor([0, 0, 1, 3, 3, 3])
    shares = group_shares(groups, torch.tensor([5, 5, 0]), 4)
    torch.testing.assert_close(shares, torch.tensor([[2 / 6, 1 / 6, 0.0, 3 / 6], [1 / 3, 0.0, 0.0, 2 / 3]]))


def test_fifo_wraps_around_and_keeps_newest():
    v = VisitedStates(10, 3, 3, 2, "cpu", VisitFilter())
    v.insert(rollout(4, 2, offset=0.0))  # 8 entries
    v.insert(rollout(4, 2, offset=1.0))  # 8 more: the ring holds the newest 10
    assert v.size == 10 and v.ptr == 6
    offsets = v.states[:, 2]
    assert int((offsets == 1.0).sum()) == 8 and int((offsets == 0.0).sum()) == 2
    # the two survivors of the first rollout are its last two entries (t=3, env 0 and 1)
    old = v.states[offsets == 0.0]
    assert old[:, 0].tolist() == [3.0, 3.0] and sorted(old[:, 1].tolist()) == [0.0, 1.0]
    assert v.global_step[offsets == 1.0].min() == 4  # second rollout starts at global step 4


def test_filters_on_steps_reward_and_nominal_start():
    T, N = 6, 2
    starts = torch.zeros(T, N, dtype=torch.bool)
    starts[0] = True
    rewards = torch.ones(T, N)
    rewards[:, 1] = -1.0  # env 1 accumulates negative reward
    nominal = torch.ones(T, N, dtype=torch.bool)
    v = VisitedStates(100, 3, 3, N, "cpu", VisitFilter(min_steps_since_start=2, min_accumulated_reward=0.0))
    v.insert(rollout(T, N, reward=rewards, starts=starts, nominal=nominal))
    assert v.size == 4  # env 0, t = 2..5 (env 1's accumulated reward is negative from t = 1)
    assert v.env_id[: v.size].tolist() == [0, 0, 0, 0]
    assert v.steps_since_start[: v.size].tolist() == [2, 3, 4, 5]
    assert v.accumulated_reward[: v.size].tolist() == [2.0, 3.0, 4.0, 5.0]

    nominal[:, 0] = False
    w = VisitedStates(100, 3, 3, N, "cpu", VisitFilter(only_nominal_starts=True))
    w.insert(rollout(T, N, starts=starts, nominal=nominal))
    assert w.size == T and set(w.env_id[: w.size].tolist()) == {1}


def test_episode_ends_resolve_across_rollouts():
    v = VisitedStates(100, 3, 3, 1, "cpu", VisitFilter())
    v.insert(rollout(3, 1))  # episode still running
    assert (v.end_step[:3] == -1).all()
    dones = torch.tensor([[False], [True], [False]])
    v.insert(rollout(3, 1, dones=dones))  # it ends at global step 4
    assert v.end_step[:5].tolist() == [4, 4, 4, 4, 4] and v.end_step[5] == -1
    assert v.steps_to_end()[:5].tolist() == [4, 3, 2, 1, 0]


def test_kmeans_matches_scikit_learn_inertia():
    g = torch.Generator().manual_seed(0)
    centers = torch.randn(8, 5, generator=g) * 4
    x = (centers[torch.randint(8, (3000,), generator=g)] + torch.randn(3000, 5, generator=g)).float()
    ours = kmeans(x, 8, g, max_iter=100, tol=1e-4, n_init=3)
    ref = KMeans(8, n_init=3, random_state=0).fit(x.numpy())
    assert abs(ours.inertia - ref.inertia_) / ref.inertia_ < 0.02
    assert ours.labels.shape == (3000,) and int(ours.labels.max()) < 8


def test_random_seeding_starts_from_distinct_points_drawn_uniformly():
    """``seeding="random"`` (the authors' init): the first centres are the points of k distinct indices of the
    generator's permutation -- with no Lloyd iteration the result is those points -- and the graph steps give the
    eager numbers for it too; k-means++ and random seeding start elsewhere from the same generator state."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(300, 4, generator=g)
    chosen = torch.randperm(300, generator=torch.Generator().manual_seed(7))[:5]
    res = kmeans(x, 5, torch.Generator().manual_seed(7), max_iter=0, seeding="random")
    assert torch.equal(res.centers, x[chosen]) and chosen.unique().numel() == 5
    plusplus = kmeans(x, 5, torch.Generator().manual_seed(7), max_iter=0)
    assert not torch.equal(plusplus.centers, res.centers)
    graphs = KMeansGraphs(capture=False)
    for _ in range(2):  # the random problem next to a k-means++ one of the same points: two problem shapes
        want = kmeans(x, 5, torch.Generator().manual_seed(1), 40, 1e-4, True, seeding="random")
        got = kmeans(x, 5, torch.Generator().manual_seed(1), 40, 1e-4, True, graphs=graphs, seeding="random")
        assert torch.equal(got.centers, want.centers) and got.iterations == want.iterations
        kmeans(x, 5, torch.Generator().manual_seed(1), 40, 1e-4, True, graphs=graphs)
        assert graphs._seen == 1  # the k-means++ call made a new problem: the seedings never share one
    with pytest.raises(ValueError, match=r"seeding must be one of kmeans\+\+, random"):
        kmeans(x, 5, g, seeding="forgy")


@pytest.mark.parametrize("spherical", [False, True])
def test_kmeans_through_its_graph_steps_gives_the_eager_numbers(spherical, device):
    """KMeansGraphs' static-buffer steps (run eagerly on the CPU; on CUDA recorded at the shape's second call and
    replayed after) give the eager clustering's centres, labels and iteration count: with an early stop at a
    convergence test, with max_iter past the last test (the rest eager) and with max_iter below CHECK_EVERY; a new
    problem shape starts a new problem. Bit for bit on the CPU; on CUDA the replay runs the eager kernels, and its
    first replay is checked against them (``KMeansGraphs.fit``)."""
    g = torch.Generator().manual_seed(3)
    centers = torch.randn(6, 4, generator=g) * 3
    x = (centers[torch.randint(6, (700,), generator=g)] + torch.randn(700, 4, generator=g)).float().to(device)
    graphs = KMeansGraphs(capture=device == "cuda")
    iterations = []
    for max_iter, tol in ((100, 1e-4), (2 * CHECK_EVERY + 3, -1.0), (CHECK_EVERY - 2, -1.0)):  # -1: no stop
        want = kmeans(x, 6, torch.Generator().manual_seed(5), max_iter, tol, spherical)
        got = kmeans(x, 6, torch.Generator().manual_seed(5), max_iter, tol, spherical, graphs=graphs)
        assert got.iterations == want.iterations
        if device == "cpu":
            assert torch.equal(got.centers, want.centers) and torch.equal(got.labels, want.labels)
            assert got.inertia == want.inertia
        else:
            torch.testing.assert_close(got.centers, want.centers, rtol=1e-5, atol=1e-6)
            assert (got.labels == want.labels).float().mean() > 0.999
        iterations.append(got.iterations)
    # stopped at a test; ran to max_iter past the last test; ran no test at all
    assert iterations[0] < 100 and iterations[0] % CHECK_EVERY == 0
    assert iterations[1:] == [2 * CHECK_EVERY + 3, CHECK_EVERY - 2]
    assert graphs.failed is None and graphs.captures == (1 if device == "cuda" else 0)
    first = graphs._problem
    kmeans(x[:500], 6, g, 10, 0.0, spherical, graphs=graphs)
    assert graphs._problem is not first and graphs._seen == 1
    with pytest.raises(ValueError, match="NaN"):  # bad points are refused before any graph work
        kmeans(torch.full((20, 2), float("nan"), device=device), 2, g, graphs=graphs)


def test_kmeans_many_gives_every_request_its_numbers_alone_side_by_side_or_not(side_by_side_calls):
    """kmeans_many over requests of other shapes, settings and stops (an early stop at a test, max_iter past the
    last test, max_iter below CHECK_EVERY, no graphs at all) gives each request the centres, labels, inertia and
    iteration count of kmeans alone, bit for bit: on the first call (new problems, one after another) and on the
    second (the problems seen before run side by side, block by block); two requests on one KMeansGraphs run one
    after another."""
    from buffer.kmeans import KMeansRequest, kmeans_many

    side_by_side = side_by_side_calls
    g = torch.Generator().manual_seed(11)
    centres = [torch.randn(5, d, generator=g) * 3 for d in (3, 6)]
    blobs = [
        c[torch.randint(5, (400,), generator=g)] + torch.randn(400, c.shape[1], generator=g) for c in centres
    ]
    settings = [
        (blobs[0], 5, 100, 1e-4, True),
        (blobs[1], 5, 2 * CHECK_EVERY + 3, -1.0, False),
        (blobs[0], 4, CHECK_EVERY - 2, -1.0, True),
        (blobs[1], 6, 100, 1e-3, True),
    ]
    graphs = [KMeansGraphs(capture=False) for _ in settings[:3]] + [None]

    def requests(seed):
        return [
            KMeansRequest(x, k, torch.Generator().manual_seed(seed + i), it, tol, spherical, graphs=gr)
            for i, ((x, k, it, tol, spherical), gr) in enumerate(zip(settings, graphs, strict=True))
        ]

    for call in range(2):
        side_by_side.clear()
        want = [kmeans(r.x, r.k, r.generator, r.max_iter, r.tol, r.spherical) for r in requests(call)]
        got = kmeans_many(requests(call))
        for a, b in zip(got, want, strict=True):
            assert a.iterations == b.iterations and a.inertia == b.inertia
            assert torch.equal(a.centers, b.centers) and torch.equal(a.labels, b.labels)
        assert side_by_side == ([] if call == 0 else [3])  # the three problems seen before, together
    assert [res.iterations for res in got][1:3] == [2 * CHECK_EVERY + 3, CHECK_EVERY - 2]
    assert got[0].iterations % CHECK_EVERY == 0 and got[0].iterations < 100
    assert all(gr._seen == 2 for gr in graphs[:3])  # each problem's second fit was a side-by-side one
    shared = requests(5)
    shared[1].graphs = shared[0].graphs
    want = [r.run() for r in requests(5)]
    for a, b in zip(kmeans_many(shared), want, strict=True):
        assert torch.equal(a.centers, b.centers)


class _StandInGraph:
    """A recorded step as a CUDA graph would replay it: the same eager function; ``corrupt`` spoils the centres."""

    def __init__(self, step, problem=None):
        self.step, self.problem = step, problem

    def replay(self):
        self.step()
        if self.problem is not None:
            self.problem.centers.add_(0.1)


@pytest.mark.parametrize("corrupt", [False, True])
def test_kmeans_graphs_record_on_the_second_call_and_check_the_first_replay(monkeypatch, corrupt):
    """With capture on, a shape's first clustering is eager, the second records and its result is checked once
    against the eager steps: a faithful replay is kept (the third call replays, unchecked), one that disagrees
    ends the graphs with a note and the eager numbers are returned. Stand-in graphs replay the eager steps."""
    import contextlib

    import buffer.kmeans as km
    import learn.graph_capture as gc

    def record(problem, stream):
        assert stream is None  # no stream on the CPU
        problem.checked = False
        spoil = problem if corrupt else None
        problem.graphs = (_StandInGraph(problem._seed), _StandInGraph(problem._iterate, spoil))

    monkeypatch.setattr(km._Problem, "record", record)
    monkeypatch.setattr(gc, "restored_on_failure", lambda device: contextlib.nullcontext())
    g = torch.Generator().manual_seed(4)
    x = torch.randn(300, 3, generator=g)
    graphs = KMeansGraphs(capture=True)
    results = []
    for call in range(3):
        want = kmeans(x, 5, torch.Generator().manual_seed(call), 30, -1.0, True)
        got = kmeans(x, 5, torch.Generator().manual_seed(call), 30, -1.0, True, graphs=graphs)
        results.append(torch.equal(got.centers, want.centers))
        assert graphs.captures == (0 if call == 0 else 1)
    problem = graphs._problem
    if corrupt:
        assert results == [True, True, True]  # the check caught the spoilt replay; eager from then on
        assert graphs.failed == "its first replay differs from the eager steps" and problem.graphs is None
    else:
        assert results == [True, True, True] and graphs.failed is None
        assert problem.graphs is not None and problem.checked


def test_cluster_sums_add_each_clusters_rows():
    """Per-label sums of rows (what a Lloyd step averages): on the CPU in row order, bit for bit a loop's; labels
    with no rows sum to zero."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2000, 7, generator=g)
    labels = torch.randint(5, (2000,), generator=g)  # labels 5 and 6 of k = 7 stay empty
    got = cluster_sums(labels, x, 7)
    want = torch.zeros(7, 7)
    for row, label in zip(x, labels.tolist(), strict=True):
        want[label] += row
    assert torch.equal(got, want) and not got[5:].any()


def test_onehot_sums_are_the_sorted_sums_to_rounding_and_cluster_alike():
    """``sums="onehot"`` (one GEMM instead of a sort) adds the same rows per label, in another order; a
    clustering with it finds the same groups on well-separated data; an unknown way is a one-line error."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2000, 7, generator=g)
    labels = torch.randint(5, (2000,), generator=g)
    onehot = cluster_sums(labels, x, 7, "onehot")
    torch.testing.assert_close(onehot, cluster_sums(labels, x, 7), rtol=1e-5, atol=1e-4)
    assert not onehot[5:].any()
    centres = torch.tensor([[5.0, 0.0], [0.0, 5.0], [-5.0, -5.0]])
    points = centres[torch.arange(300) % 3] + 0.3 * torch.randn(300, 2, generator=g)
    runs = [kmeans(points, 3, torch.Generator().manual_seed(0), sums=sums) for sums in ("sorted", "onehot")]
    assert torch.equal(runs[0].labels, runs[1].labels)
    torch.testing.assert_close(runs[0].centers, runs[1].centers)
    with pytest.raises(ValueError, match="sums must be one of sorted, onehot"):
        kmeans(points, 3, torch.Generator(), sums="atomic")


def test_cluster_counts_count_each_labels_members():
    """What a Lloyd step divides the sums by: members per label, zero for a label nobody has."""
    labels = torch.tensor([2, 0, 2, 2, 4, 0])
    assert cluster_counts(labels, 6).tolist() == [2, 0, 3, 0, 1, 0]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA's atomics are what the sorted sums avoid")
def test_cluster_sums_on_cuda_give_the_same_bits_every_call():
    """index_add_'s atomics on CUDA add 200k rows into 64 clusters in a different order from call to call (so the
    centres, and the ISB states nearest them, could differ between a run alone and in a pack); cluster_sums
    must not."""
    g = torch.Generator().manual_seed(4)
    x = torch.randn(200_000, 32, generator=g).cuda()
    labels = torch.randint(64, (200_000,), generator=g).cuda()
    first = cluster_sums(labels, x, 64)
    assert all(torch.equal(cluster_sums(labels, x, 64), first) for _ in range(20))
    assert torch.allclose(first.cpu(), cluster_sums(labels.cpu(), x.cpu(), 64), rtol=1e-4, atol=1e-3)


def test_kmeans_reseeds_empty_clusters():
    g = torch.Generator().manual_seed(1)
    x = torch.cat([torch.zeros(50, 2), torch.ones(50, 2) * 10, torch.tensor([[5.0, -5.0]])])
    res = kmeans(x, 3, g, max_iter=50)
    counts = torch.bincount(res.labels, minlength=3)
    assert (counts > 0).all()


def test_nearest_to_centers_on_hand_made_clusters():
    a = torch.tensor([[1.0, 0.0], [0.99, 0.14], [0.95, -0.3], [0.8, 0.6]])
    b = torch.tensor([[0.0, 1.0], [0.1, 0.99], [-0.2, 0.98]])
    x = torch.cat([a, b])
    centers = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    idx = nearest_to_centers(x, centers, 2, spherical=True)
    assert idx[:2].tolist() == [0, 1] and idx[2:].tolist() == [4, 5]
    eu = nearest_to_centers(x * 3, centers * 3, 1, spherical=False)
    assert eu.tolist() == [0, 4]


def test_true_top_k_mining_and_the_authors_ablation():
    g = torch.tensor([5.0, 0.0, 9.0, 1.0, 7.0, 3.0, 8.0, 2.0, 6.0, 4.0, -1.0, 10.0])
    pos, neg = mine(g, 3)
    assert pos.tolist() == [11, 2, 6] and sorted(neg.tolist()) == [1, 3, 10]  # positives by decreasing g


def test_authors_argpartition_ablation_differs_from_top_k_at_256():
    """At the default 256 segments numpy's SIMD argpartition returns the true top 10 (the slip would vanish); the
    ablation draws the positives from outside the bottom 10 and the negatives from outside the top 10."""
    gen = torch.Generator().manual_seed(0)
    g = torch.randperm(256, generator=torch.Generator().manual_seed(1)).float()
    top, bottom = set(range(246, 256)), set(range(10))
    differ = 0
    for _ in range(20):
        pos, neg = mine(g, 10, authors_argpartition=True, generator=gen)
        p, n = set(g[pos].int().tolist()), set(g[neg].int().tolist())
        assert len(p) == len(n) == 10 and not p & n
        assert not p & bottom and not n & top
        differ += p != top or n != bottom
    assert differ == 20


def test_contrastive_loss_single_anchor_and_all_anchors():
    """The paper's loss: anchor pos[0] against the other positives and the negatives, by hand; the 'all' variant
    averages that over every positive as anchor."""
    g = torch.Generator().manual_seed(0)
    z = torch.nn.functional.normalize(torch.randn(9, 4, generator=g), dim=1)
    pos, neg, tau = torch.tensor([3, 0, 5, 7]), torch.tensor([1, 2, 8]), 0.5

    def anchored(i):
        num = sum(math.exp(float(z[i] @ z[j]) / tau) for j in pos.tolist() if j != i)
        den = sum(math.exp(float(z[i] @ z[k]) / tau) for k in pos.tolist() + neg.tolist() if k != i)
        return -math.log(num / den)

    assert contrastive_loss(z, pos, neg, tau).item() == pytest.approx(anchored(3), rel=1e-5)
    mean_all = sum(anchored(i) for i in pos.tolist()) / len(pos)
    assert contrastive_loss(z, pos, neg, tau, anchors="all").item() == pytest.approx(mean_all, rel=1e-5)
    assert abs(anchored(3) - mean_all) > 1e-3  # the two forms differ on this input


def test_value_improvement_hand_computed():
    gamma, lam = 0.9, 0.5
    obs = torch.tensor([[[0.0]], [[1.0]], [[2.0]]])  # (L+1, M=1, O=1); V(o) = o
    seg = Segments(
        obs, torch.tensor([[1.0], [1.0]]), torch.tensor([[False], [False]]), torch.tensor([2]), obs[0]
    )
    d = value_improvement(lambda o: o.squeeze(-1), seg, gamma, lam)
    delta1 = 1.0 + 0.9 * 2.0 - 1.0  # truncated: bootstraps V(s_2) = 2
    delta0 = 1.0 + 0.9 * 1.0 - 0.0
    a1, a0 = delta1, delta0 + 0.9 * 0.5 * delta1
    assert d.item() == pytest.approx(a0 + 0.9 * a1)


def test_draw_segments_stop_at_episode_end():
    T, N = 10, 1
    obs = torch.arange(T, dtype=torch.float32).reshape(T, 1, 1)
    dones = torch.zeros(T, N, dtype=torch.bool)
    dones[5] = True
    eligible = torch.zeros(T, N, dtype=torch.bool)
    eligible[2] = True
    seg = draw_segments(obs, torch.ones(T, N), dones, eligible, 4, 2, 20, torch.Generator().manual_seed(0))
    assert seg.lengths.tolist() == [4, 4, 4, 4]  # t = 2..5 inclusive
    assert seg.first_obs.squeeze(-1).tolist() == [2.0] * 4
    assert draw_segments(obs, torch.ones(T, N), dones, eligible, 4, 5, 20, torch.Generator()) is None
    # no cap: a segment from t = 6 (after the done) runs to one step before the rollout's end; a cap of 2 cuts it
    eligible[:] = False
    eligible[6] = True
    assert draw_segments(
        obs, torch.ones(T, N), dones, eligible, 1, 1, None, torch.Generator()
    ).lengths.tolist() == [3]
    assert draw_segments(
        obs, torch.ones(T, N), dones, eligible, 1, 1, 2, torch.Generator()
    ).lengths.tolist() == [2]


def test_cl_separates_two_skills_with_opposite_improvement():
    """States of skill A always improve, skill B always worsen: after training, k-means (K=2) in the embedding
    splits them exactly."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    m = 40
    skill = torch.arange(m) % 2
    obs = torch.randn(m, 6, generator=g) * 0.5
    obs[:, 0] += torch.where(skill == 0, 1.0, -1.0)
    f = Projection(6)
    opt = torch.optim.Adam(f.parameters(), lr=3e-3)
    for _ in range(300):
        g_improve = torch.where(skill == 0, 1.0, -1.0) + 0.1 * torch.randn(m, generator=g)
        pos, neg = mine(g_improve, 10)
        loss = contrastive_loss(f(obs), pos, neg, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = f(obs)
    res = kmeans(z, 2, torch.Generator().manual_seed(0), spherical=True)
    labels = res.labels
    purity = max((labels == skill).float().mean().item(), (labels != skill).float().mean().item())
    assert purity == 1.0


class _TermsEnv:
    """The least an env needs for the ISB's hooks: sizes and per-step reward terms (no capture/restore calls
    happen while the ISB is empty)."""

    num_envs, state_dim, num_obs, device = 2, 3, 3, "cpu"
    reward_term_names = ("gain", "cost", "penalty", "unused")  # sim.protocol.RewardTerms

    def __init__(self):
        self.reward_terms = torch.zeros(2, 4)


def test_reward_filter_sums_the_unclipped_terms():
    """Only-positive rewards clip every step at 0, so their sum never goes negative; the filter must see the terms:
    env 0 earns +0.1 per step (kept), env 1 nets -0.05 per step (dropped from its second step on). The run logs
    the mean reward the filter summed and the share of states it kept."""
    from types import SimpleNamespace

    from buffer.isb import BufferConfig, InitialStateBuffer

    env = _TermsEnv()
    isb = InitialStateBuffer(
        BufferConfig(buffer="random", min_accumulated_reward=0.0), env, gamma=0.99, lam=0.95
    )
    T = 5
    for _ in range(T):
        env.reward_terms = torch.tensor([[0.2, -0.1, 0.0, 0.0], [0.1, -0.1, -0.05, 0.0]])
        isb.after_env_step(env, torch.zeros(2, dtype=torch.bool), {})
    clipped = torch.tensor([[0.1, 0.0]]).expand(T, 2)  # what PPO got: max(sum, 0)
    r = rollout(T, 2)
    storage = SimpleNamespace(
        states=r.states, observations=r.obs, rewards=clipped, dones=r.dones, time_outs=r.dones, num_steps=T
    )
    starts = torch.zeros(T, 2, dtype=torch.bool)
    starts[0] = True
    isb.after_rollout(storage, starts)
    v = isb.visited
    assert v.env_id[: v.size].tolist().count(1) == 1  # env 1's first state (nothing accumulated yet) only
    assert v.env_id[: v.size].tolist().count(0) == T
    np.testing.assert_allclose(
        v.accumulated_reward[: v.size][v.env_id[: v.size] == 0].numpy(), [0, 0.1, 0.2, 0.3, 0.4], atol=1e-6
    )
    m = isb.metrics()  # what the filter saw (the terms' mean, not the clipped 0.05) and the share it kept
    assert m["buffer/filter_reward"] == pytest.approx(0.025) and m["buffer/filter_kept"] == pytest.approx(0.6)


def test_terminal_buffer_draws_from_a_window_before_failures():
    """8 envs x 100 steps: envs 0-5 crash at t = 80, envs 6-7 time out at t = 80. The Terminal buffer's states lie
    10..50 steps before a crash (never at a time-out, never the last step), spread over the window, <= 4 per episode."""
    from buffer.strategies import SelectionContext, select

    T, N = 100, 8
    dones = torch.zeros(T, N, dtype=torch.bool)
    dones[80] = True
    time_outs = torch.zeros(T, N, dtype=torch.bool)
    time_outs[80, 6:] = True
    r = rollout(T, N, dones=dones)
    r.time_outs = time_outs
    v = VisitedStates(10_000, 3, 3, N, "cpu", VisitFilter())
    v.insert(r)
    g = torch.Generator().manual_seed(0)
    ctx = SelectionContext(
        obs=v.obs[: v.size],
        terminal_candidates=lambda: v.terminal_candidates(10, 50, 4, g),
        values=lambda: None,
        embed=None,
        num_clusters=1,
        kmeans_iters=1,
        kmeans_tol=0.0,
        kmeans_max_points=1,
        generator=g,
    )
    cand = ctx.terminal_candidates()
    assert cand.numel() == 6 * 4  # 4 of the 41 window states of each crashed episode
    assert set(v.env_id[cand].tolist()) == set(range(6))
    idx, _ = select("terminal", ctx, 16)
    before_end = 80 - v.states[idx, 0]  # the states carry their time step
    assert before_end.min() >= 10 and before_end.max() <= 50
    assert len(set(before_end.tolist())) >= 8  # spread over the window, not piled at the last step
    assert set(v.env_id[idx].tolist()) <= set(range(6))


def test_a_clustering_selection_reports_the_lloyd_iterations_its_kmeans_ran():
    """``buffer/kmeans_iterations`` comes from here: the Obs-Buffer's k-means on the same points and draws stops
    where this one did -- early on well-separated clusters, at ``kmeans_iters`` when the budget ends first."""
    from buffer.strategies import SelectionContext, select

    g = torch.Generator().manual_seed(5)
    blobs = torch.randn(4, 6, generator=g) * 5
    obs = (blobs.repeat_interleave(50, 0) + 0.1 * torch.randn(200, 6, generator=g))[
        torch.randperm(200, generator=g)
    ]
    for iters in (100, 3):
        ctx = SelectionContext(
            obs=obs,
            terminal_candidates=lambda: None,
            values=lambda: None,
            embed=None,
            num_clusters=4,
            kmeans_iters=iters,
            kmeans_tol=1e-4,
            kmeans_max_points=1000,
            generator=torch.Generator().manual_seed(1),
        )
        select("obs", ctx, 16)
        alone = kmeans(obs, 4, torch.Generator().manual_seed(1), iters, 1e-4, spherical=True)
        assert ctx.kmeans_iterations == alone.iterations
    assert (
        alone.iterations == 3
        and 3 < kmeans(obs, 4, torch.Generator().manual_seed(1), 100, 1e-4, True).iterations < 100
    )


def test_non_finite_states_never_enter_v_and_kmeans_rejects_them():
    states = rollout(4, 2)
    states.states[1, 0, 2] = float("nan")
    states.obs[2, 1, 0] = float("inf")
    v = VisitedStates(100, 3, 3, 2, "cpu", VisitFilter())
    assert v.insert(states) == 6 and bool(torch.isfinite(v.states[: v.size]).all())
    x = torch.randn(20, 3)
    x[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        kmeans(x, 2, torch.Generator().manual_seed(0))


def test_the_buffers_kmeans_sums_setting_reaches_the_clustering(monkeypatch):
    """``--kmeans-sums onehot`` is what the Obs-Buffer's k-means is asked for (``selection_context`` into the
    request), and an unknown value is refused with the other settings."""
    import buffer.kmeans as km
    from buffer.isb import BufferConfig, selection_context, validate_buffer
    from buffer.strategies import select

    asked = []
    real = km.kmeans

    def spy(*args, **kwargs):
        asked.append(args[9] if len(args) > 9 else kwargs.get("sums"))
        return real(*args, **kwargs)

    monkeypatch.setattr(km, "kmeans", spy)
    cfg = BufferConfig(buffer="obs", num_clusters=4, isb_size=8, kmeans_sums="onehot")
    obs = torch.randn(64, 5, generator=torch.Generator().manual_seed(0))
    select("obs", selection_context(cfg, obs, torch.Generator().manual_seed(1)), 8)
    assert asked == ["onehot"]
    with pytest.raises(ValueError, match="kmeans_sums must be one of sorted, onehot"):
        validate_buffer(BufferConfig(buffer="obs", kmeans_sums="atomic"))
