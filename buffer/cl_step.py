"""The CL-Buffer's projection step after every PPO step on static buffers, replayed from one CUDA graph.

Eagerly (``InitialStateBuffer.after_grad_step``) each PPO step of an iteration is followed by ~200 small
launches: the value improvement of every segment under the critic, the mining, the projection's loss,
backward and Adam. Here the iteration's segments are drawn padded to the longest a rollout allows
(``padded_length``), so every tensor keeps its shape from one iteration to the next; the step reads the segments,
the critic and the projection from fixed tensors, writes D(s) for the next step into a fixed tensor, and is
recorded once (``learn.graph_capture.record_step``) and replayed. The padded rows are masked out of D(s); only
the sums' order differs from the eager step. Not for the authors' argpartition mining (it draws on the host) or
torchrun (the gradients are all-reduced between ranks).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from buffer.contrastive import Segments, value_improvement
from learn.graph_capture import adam_state_tensors, record_step

if TYPE_CHECKING:
    from buffer.isb import InitialStateBuffer


def padded_length(num_steps: int, max_len: int | None) -> int:
    """The longest segment a rollout of ``num_steps`` steps gives (one from its first step to a done at its last),
    capped at ``max_len``: the static L of padded segments."""
    return num_steps if max_len is None else min(max_len, num_steps)


class CLStep:
    """The projection step of ``isb`` on static copies of its segments; ``capture``: record it on CUDA at the
    first ``step`` and replay it after (otherwise, and on the CPU, the same step eagerly)."""

    def __init__(self, isb: InitialStateBuffer, segments: Segments, capture: bool):
        self.isb = isb
        self.seg = Segments(*(torch.empty_like(t) for t in _fields(segments)))
        m = segments.lengths.numel()
        self.k = min(isb.cfg.cl_num_pos, m // 2)
        self.d_before = torch.zeros(m, device=segments.obs.device)
        self.loss_sum = torch.zeros((), device=segments.obs.device)
        self.steps = 0
        """Projection steps taken since ``begin`` (host count: a replay adds one too)."""
        self.device = segments.obs.device
        self.capture = capture
        opt = isb.proj_optimizer
        self.tracked = [*isb.projection.parameters(), *adam_state_tensors(opt, self.device, capture)]
        self.tracked += [self.d_before, self.loss_sum]
        self.graph: torch.cuda.CUDAGraph | None = None

    def begin(self, segments: Segments) -> None:
        """A new iteration's segments (the same padded shape) and their value improvement before the first step."""
        for dst, src in zip(_fields(self.seg), _fields(segments), strict=True):
            dst.copy_(src)
        isb = self.isb
        with torch.no_grad():
            self.d_before.copy_(value_improvement(isb.policy.evaluate, self.seg, isb.gamma, isb.lam))
        self.loss_sum.zero_()
        self.steps = 0

    def _step(self) -> None:
        isb = self.isb
        isb.proj_optimizer.zero_grad()
        loss, d_after = isb.projection_loss(self.seg, self.d_before, self.k)
        with torch.no_grad():
            self.d_before.copy_(d_after)
        loss.backward()
        isb.proj_optimizer.step()
        with torch.no_grad():
            self.loss_sum += loss.detach()

    def step(self) -> None:
        """One projection step after a PPO step (the first one on CUDA records the graph; ``CaptureFailed`` when
        that fails, before anything was stepped)."""
        if self.k < 2:  # too few segments to mine positives and negatives: no step, as the eager one
            return
        if self.capture and self.graph is None:
            self.graph = record_step(self._step, self.tracked, self.device, self.isb.proj_optimizer)
        if self.graph is not None:
            self.graph.replay()
        else:
            self._step()
        self.steps += 1


def _fields(seg: Segments) -> tuple[torch.Tensor, ...]:
    return seg.obs, seg.rewards, seg.dones, seg.lengths, seg.first_obs
