"""The ISB's per-step restarts (buffer.restarts): hand-checked for a pack of three blocks, and a pack's restarts equal
to each run's own, draw for draw (stand-in ISBs and envs: no simulator)."""

from types import SimpleNamespace

import pytest
import torch

from buffer.isb import BufferConfig, RolloutRows
from buffer.restarts import Restarts

N = 3


def member(states: list[float], prob: float, seed: int, buffer: str = "random", steps: int = 4):
    """What Restarts reads of an InitialStateBuffer: its ISB (one-column states), p, generator, rows, flags."""
    return SimpleNamespace(
        isb=torch.tensor(states).reshape(-1, 1),
        cfg=BufferConfig(buffer=buffer, isb_prob=prob),
        restart_prob=lambda: prob,
        device_generator=torch.Generator().manual_seed(seed),
        episode_from_isb=torch.zeros(N, dtype=torch.bool),
        rows=RolloutRows(steps, N, "cpu", terms=False),
    )


class Recorder:
    """A shared restore that keeps what was written (rows, states, mask)."""

    def __init__(self):
        self.writes = []

    def write(self, rows, states, mask):
        self.writes.append((rows, states.clone(), mask.clone()))


class EnvStandIn:
    """A run alone's env: records its restores."""

    num_envs = N

    def __init__(self):
        self.restores = []

    def restore(self, states, mask, new_episode=False):
        assert new_episode
        self.restores.append((states.clone(), mask.clone()))


def test_a_packs_restarts_by_hand():
    """Block 0 has no ISB run (Vanilla), block 1 restarts every ended episode (p = 1) from its 2 states, block 2
    never (p = 0). Only block 1's ended envs are restored, each to a state of its own ISB, the one its generator
    picks after its draw for p; every ISB run's episode flags follow; the rows record the flags before the step."""
    a, b = member([10.0, 11.0], 1.0, seed=1), member([20.0, 21.0, 22.0], 0.0, seed=2)
    b.episode_from_isb[:] = True
    rec = Recorder()
    restarts = Restarts([(1, a), (2, b)], runs=3, n=N, writer=rec)
    assert restarts.sizes == [2, 3] and restarts.offsets.tolist() == [[0] * 3, [0] * 3, [2] * 3]
    assert restarts.states.flatten().tolist() == [10.0, 11.0, 20.0, 21.0, 22.0]
    restarts.begin()
    dones = torch.tensor([True, False, True, True, False, True, True, True, False])
    restarts.step(None, dones, {})
    ((rows, states, mask),) = rec.writes
    assert rows == slice(None) and mask.tolist() == [False] * 3 + [True, False, True] + [False] * 3
    gen = torch.Generator().manual_seed(1)
    torch.rand(N, generator=gen)
    picks = torch.randint(2, (N,), generator=gen)
    assert states[3:6, 0].tolist() == [[10.0, 11.0][i] for i in picks.tolist()]
    assert a.episode_from_isb.tolist() == [True, False, True]  # a view of the pack's flags
    assert b.episode_from_isb.tolist() == [False, False, True]  # ended, restarted at the nominal start
    assert a.rows.from_nominal[0].tolist() == [True] * 3 and b.rows.from_nominal[0].tolist() == [False] * 3
    assert a.rows.t == b.rows.t == restarts.t == 1
    a.isb = torch.tensor([[12.0], [13.0]])  # a's next selection, same size: only its rows are copied
    restarts.sync(a)
    assert restarts.states.flatten().tolist() == [12.0, 13.0, 20.0, 21.0, 22.0]
    b.isb = torch.tensor([[30.0]])  # a new size: every member's rows, offsets anew
    restarts.sync(b)
    assert restarts.states.flatten().tolist() == [12.0, 13.0, 30.0] and restarts.sizes == [2, 1]
    assert restarts.offsets[2].tolist() == [2] * 3


@pytest.mark.parametrize("prob", [0.5, 1.0])
def test_a_packs_restarts_equal_each_runs_own(prob):
    """Two ISB runs (and a Vanilla block between them) restarted together give, step after step, the restores,
    episode flags and rows that each gives restarting alone from the same generator state."""

    def pair():
        return member([1.0, 2.0, 3.0], prob, seed=5), member([7.0, 8.0], prob, seed=6, steps=6)

    alone, packed = pair(), pair()
    for m in (*alone, *packed):
        m.rows = RolloutRows(6, N, "cpu", terms=False)
    envs = [EnvStandIn(), EnvStandIn()]
    own = [Restarts([(0, m)], runs=1, n=N) for m in alone]
    rec = Recorder()
    pack = Restarts([(0, packed[0]), (2, packed[1])], runs=3, n=N, writer=rec)
    draws = torch.Generator().manual_seed(0)
    for step in range(6):
        dones = torch.rand(3 * N, generator=draws) < 0.5
        for r, env, d in zip(own, envs, (dones[:N], dones[2 * N :]), strict=True):
            r.step(env, d, {})
        pack.step(None, dones, {})
        _, states, mask = rec.writes[step]
        for env, block in zip(envs, (slice(0, N), slice(2 * N, 3 * N)), strict=True):
            alone_states, alone_mask = env.restores[step]
            assert torch.equal(mask[block], alone_mask) and not mask[N : 2 * N].any()
            assert torch.equal(states[block][alone_mask], alone_states[alone_mask])
        for a, p in zip(alone, packed, strict=True):
            assert torch.equal(a.episode_from_isb, p.episode_from_isb)
            assert torch.equal(a.rows.from_nominal[: step + 1], p.rows.from_nominal[: step + 1])
    with pytest.raises(ValueError, match="rollout's length"):
        pack.step(None, dones, {})  # a pack's rows are the rollout's, no more


def test_an_empty_isb_after_a_full_one_restarts_nothing_and_gathers_in_range():
    """A member whose ISB is empty (never filled, or emptied by its last selection) behind one with states: its
    envs are never restored and its rows gather within the states (no index past the end)."""
    a, c = member([1.0, 2.0], 1.0, seed=3), member([5.0, 6.0, 7.0], 1.0, seed=4)
    rec = Recorder()
    restarts = Restarts([(0, a), (1, c)], runs=2, n=N, writer=rec)
    restarts.step(None, torch.ones(2 * N, dtype=torch.bool), {})  # c draws picks up to 2 into its rows
    c.isb = torch.zeros(0, 1)  # c's next selection found nothing
    restarts.sync(c)
    assert restarts.sizes == [2, 0] and restarts.states.shape[0] == 2
    restarts.begin()
    restarts.step(None, torch.ones(2 * N, dtype=torch.bool), {})
    _, states, mask = rec.writes[-1]
    assert mask.tolist() == [True] * N + [False] * N and set(states[:N, 0].tolist()) <= {1.0, 2.0}


def test_bad_restarts_are_refused():
    a = member([1.0], 1.0, seed=0)
    with pytest.raises(ValueError, match="distinct members"):
        Restarts([(0, a), (0, a)], runs=2, n=N)
    with pytest.raises(ValueError, match="distinct members"):
        Restarts([(2, a)], runs=2, n=N)
