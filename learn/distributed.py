"""Multi-process training the rsl_rl way: one process per GPU (or CPU process with gloo), launched by torchrun.

Rank 0's parameters are broadcast at start, gradients are averaged over ranks after every backward pass, the KL
of the adaptive learning rate and the statistics of advantage and observation normalisation are global, and only
rank 0 logs and checkpoints. Every helper is a no-op in a single process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    """This process's place under torchrun: rank, local rank (its GPU) and world size; one process by default."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def active() -> bool:
    """Whether this process is one of several under torch.distributed (torchrun with more than one rank)."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def info() -> DistInfo:
    """This process's ``DistInfo`` (rank 0 of 1 outside torchrun)."""
    if not active():
        return DistInfo()
    return DistInfo(
        dist.get_rank(), int(os.environ.get("LOCAL_RANK", dist.get_rank())), dist.get_world_size()
    )


def rank_device(device: str) -> str:
    """This process's device: under torchrun (WORLD_SIZE > 1) on CUDA, cuda:LOCAL_RANK; else ``device``. Nothing
    touches the GPU (usable before its context exists)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or not device.startswith("cuda"):
        return device
    return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"


def init_from_env(device: str) -> tuple[DistInfo, str]:
    """Join the process group torchrun describes (WORLD_SIZE > 1): NCCL on CUDA, gloo on CPU. Returns the info and
    this process's device (``rank_device``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(), device
    device = rank_device(device)
    if device.startswith("cuda"):
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return info(), device


def shutdown() -> None:
    """Leave the process group of ``init_from_env`` after a run that ended normally; nothing without one.

    Left to the interpreter's exit, gloo's worker threads can abort the process ("terminate called without an
    active exception", now and then, as one of the CI's torchrun runs did). Not after an error: another rank may
    still wait in a collective, and leaving would hang it."""
    if dist.is_available() and dist.is_initialized():
        # rank 0 evaluates and checkpoints last: every rank leaves after it, not while it works
        nccl = dist.get_backend() == "nccl"
        dist.barrier(device_ids=[torch.cuda.current_device()] if nccl else None)
        dist.destroy_process_group()


def broadcast_module(module: nn.Module) -> None:
    """Copy rank 0's parameters and buffers into every rank."""
    if not active():
        return
    for t in module.state_dict().values():
        dist.broadcast(t, src=0)


def average_gradients(params) -> None:
    """Average the .grad of ``params`` over ranks (one flat all-reduce); missing grads count as zeros."""
    if not active():
        return
    params = [p for p in params if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    offset = 0
    for p in params:
        n = p.numel()
        p.grad.copy_(flat[offset : offset + n].view_as(p))
        offset += n


def all_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum of ``t`` over ranks (a new tensor; ``t`` itself in a single process)."""
    if not active():
        return t
    out = t.clone()
    dist.all_reduce(out)
    return out


def all_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ranks, as float64 on ``x``'s device (NCCL reduces device tensors; no host copy)."""
    t = x.detach().to(torch.float64)
    return all_sum(t) / (dist.get_world_size() if active() else 1)
