"""Gather / scatter of per-env flat state rows: the kernels behind every task's capture/restore."""

from __future__ import annotations

import torch
import warp as wp


@wp.kernel
def gather_rows_kernel(
    src: wp.array2d(dtype=wp.float32), env_ids: wp.array(dtype=wp.int32), dst: wp.array2d(dtype=wp.float32)
):
    """dst[i, :] = src[env_ids[i], :]; one thread per (row, column)."""
    i, j = wp.tid()
    dst[i, j] = src[env_ids[i], j]


@wp.kernel
def scatter_rows_masked_kernel(
    src: wp.array2d(dtype=wp.float32), mask: wp.array(dtype=wp.bool), dst: wp.array2d(dtype=wp.float32)
):
    """dst[i, :] = src[i, :] where mask[i]; other rows untouched."""
    i, j = wp.tid()
    if mask[i]:
        dst[i, j] = src[i, j]


def gather_rows(src: wp.array2d, env_ids: wp.array, dst: wp.array2d) -> None:
    """Copy rows ``env_ids`` of ``src`` (num_envs, D) into ``dst`` (len(env_ids), D)."""
    if dst.shape != (env_ids.shape[0], src.shape[1]):
        raise ValueError(f"gather_rows: dst shape {dst.shape} != {(env_ids.shape[0], src.shape[1])}")
    wp.launch(gather_rows_kernel, dim=dst.shape, inputs=[src, env_ids, dst], device=src.device)


def scatter_rows_masked(src: wp.array2d, mask: wp.array, dst: wp.array2d) -> None:
    """Copy rows of ``src`` into ``dst`` (both (num_envs, D)) where ``mask`` (num_envs,) is true."""
    if src.shape != dst.shape or mask.shape[0] != dst.shape[0]:
        raise ValueError(f"scatter_rows_masked: shapes src {src.shape} mask {mask.shape} dst {dst.shape}")
    wp.launch(scatter_rows_masked_kernel, dim=dst.shape, inputs=[src, mask, dst], device=dst.device)


def restore_inputs(states: torch.Tensor, mask: torch.Tensor, env) -> tuple[wp.array, wp.array]:
    """Checked, contiguous Warp views of ``restore``'s states (num_envs, state_dim) and mask (num_envs,)."""
    if states.shape != (env.num_envs, env.state_dim) or mask.shape != (env.num_envs,):
        raise ValueError(f"restore: states {tuple(states.shape)} / mask {tuple(mask.shape)} do not match env")
    src = wp.from_torch(states.to(device=env.device, dtype=torch.float32).contiguous())
    return src, wp.from_torch(mask.to(device=env.device, dtype=torch.bool).contiguous())
