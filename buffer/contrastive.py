"""CL-Buffer: a projection network trained so that states whose value improves alike under a policy-gradient step
lie close together (Messikommer et al. 2024, Sec. III).

Per PPO gradient step: for a fixed set of sub-trajectories (segments) of the current rollout, the value improvement
D(s) = sum_t gamma^t A_GAE(s_t) is evaluated with the critic before and after the step; the segments whose
improvement g = D_after - D_before is largest form the positive set P, the smallest the negative set Nn, and one Adam
step on the projection f lowers the paper's soft-nearest-neighbour loss (Eq. 7) for one anchor a in P (the state of
largest improvement)

    L = -log( sum_{j in P, j != a} exp(s_aj / tau) / sum_{k in P u Nn, k != a} exp(s_ak / tau) ),

with s_ij the cosine similarity of f(x_i) and f(x_j) (positive exponent: similar states attract; the paper's Eq. 7
writes exp(-g/tau) with g a similarity, a sign slip). ``anchors="all"`` is our SupCon-style variant (an ablation):
the mean of L over every i in P as anchor. Only the first state of each segment is embedded.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from buffer.visited import next_done_index


class Projection(nn.Module):
    """f: obs -> 64 -> 64 -> 64 with Tanh, output L2-normalised (the authors' 3-layer MLP)."""

    def __init__(self, obs_dim: int, width: int = 64):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(), nn.Linear(width, width)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.net(x), dim=-1)


ANCHORS = ("single", "all")


def contrastive_loss(
    z: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, tau: float, anchors: str = "single"
) -> torch.Tensor:
    """The loss above for embeddings z (M, E) (unit rows) and index sets pos, neg into z; the single anchor is
    pos[0] (``mine`` lists positives by decreasing improvement)."""
    if anchors not in ANCHORS:
        raise ValueError(f"anchors must be one of {ANCHORS}, got {anchors!r}")
    zp, zn = z[pos], z[neg]
    sim_pp = zp @ zp.T / tau  # (P, P)
    sim_pn = zp @ zn.T / tau  # (P, Nn)
    eye = torch.eye(len(pos), dtype=torch.bool, device=z.device)
    sim_pp = sim_pp.masked_fill(eye, float("-inf"))
    log_num = torch.logsumexp(sim_pp, dim=1)
    log_den = torch.logsumexp(torch.cat([sim_pp, sim_pn], dim=1), dim=1)
    per_anchor = log_den - log_num
    return per_anchor[0] if anchors == "single" else per_anchor.mean()


def mine(
    g: torch.Tensor, k: int, authors_argpartition: bool = False, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the k largest (positives, by decreasing g) and k smallest (negatives) improvements.

    ``authors_argpartition`` is the ablation of the public code's ``np.argpartition(g, k)[-k:]``: argpartition only
    guarantees that what lies past index k is above the k-th smallest element, and on a plain introselect (numpy
    without its SIMD sort, which happens to fully sort <= 256 floats) the last k are arbitrary ones of those. So the
    positives are k drawn at random from outside the bottom k, and -- the same slip mirrored for the negatives -- the
    negatives k drawn at random from outside the top k (and not positives)."""
    if not authors_argpartition:
        return g.topk(k).indices, (-g).topk(k).indices
    n = g.numel()
    order = g.argsort(descending=True)  # order[:k] top k, order[-k:] bottom k
    above_bottom = order[: n - k]
    pos = above_bottom[torch.randperm(above_bottom.numel(), generator=generator)[:k].to(g.device)]
    below_top = order[k:]
    below_top = below_top[~torch.isin(below_top, pos)]
    neg = below_top[torch.randperm(below_top.numel(), generator=generator)[:k].to(g.device)]
    return pos, neg


@dataclass
class Segments:
    """M sub-trajectories of a rollout, padded to the longest: obs (L+1, M, O), rewards/dones (L, M), lengths."""

    obs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    lengths: torch.Tensor
    first_obs: torch.Tensor  # (M, O)


def draw_segments(
    obs: torch.Tensor,
    rewards: torch.Tensor,
    dones: torch.Tensor,
    eligible: torch.Tensor,
    num: int,
    min_len: int,
    max_len: int | None,
    generator: torch.Generator,
    pad_to: int | None = None,
) -> Segments | None:
    """Draw ``num`` segments from a rollout (obs (T, N, O), rewards/dones (T, N)) starting at eligible (T, N)
    states: each runs to its episode's end or is truncated (at ``max_len`` when given, or one step before the
    rollout's end, so that V(s_L) exists for the bootstrap). Segments shorter than ``min_len`` are not drawn.
    None if none qualify.
    The tensors are padded to the longest drawn segment, or to ``pad_to`` steps (a shape that stays)."""
    T, N = rewards.shape
    t = torch.arange(T, device=rewards.device)[:, None].expand(T, N)
    idx = next_done_index(dones)
    to_end = torch.where(idx < T, idx - t + 1, T - 1 - t)  # ends at a done, or truncated before T-1
    length = to_end.clamp(max=max_len) if max_len is not None else to_end
    ok = (eligible & (length >= min_len)).flatten().nonzero().squeeze(1)
    if ok.numel() == 0:
        return None
    pick = ok[torch.randint(ok.numel(), (num,), generator=generator, device="cpu").to(ok.device)]
    t0, env = pick // N, pick % N
    lengths = length.flatten()[pick]
    L = int(lengths.max()) if pad_to is None else pad_to
    steps = (t0[None, :] + torch.arange(L + 1, device=t0.device)[:, None]).clamp(max=T - 1)  # (L+1, M)
    seg_obs = obs[steps, env[None, :]]
    seg_rew = rewards[steps[:-1], env[None, :]]
    seg_done = dones[steps[:-1], env[None, :]]
    return Segments(seg_obs, seg_rew, seg_done, lengths, obs[t0, env])


@torch.no_grad()
def value_improvement(critic, seg: Segments, gamma: float, lam: float) -> torch.Tensor:
    """D(s) = sum_{l < L} gamma^l A_GAE(s_l) per segment (M,), with the critic ``critic(obs) -> (..., )``.

    A segment has no done before its last step, so A_l = sum_{j >= l} (gamma lam)^(j-l) delta_j and the double sum
    collapses to D = sum_j w_j delta_j with w_j = gamma^j (1 - lam^(j+1)) / (1 - lam): one weighted sum, no loop
    over time. delta_j = r_j + gamma V(s_{j+1}) - V(s_j), with V(s_L) dropped where the segment ended at a done."""
    Lp1, M, O = seg.obs.shape
    values = critic(seg.obs.reshape(-1, O)).reshape(Lp1, M)
    L = Lp1 - 1
    j = torch.arange(L, device=values.device)[:, None]
    valid = j < seg.lengths[None, :]
    last = j == (seg.lengths[None, :] - 1)
    not_terminal = ~(seg.dones & last)
    delta = seg.rewards + gamma * values[1:] * not_terminal - values[:-1]
    jf = j.to(values.dtype)
    if lam < 1.0:
        w = gamma**jf * (1.0 - lam ** (jf + 1.0)) / (1.0 - lam)
    else:
        w = gamma**jf * (jf + 1.0)
    return (w * delta * valid).sum(0)
