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


def capture_ids(env_ids: torch.Tensor, env) -> torch.Tensor:
    """``capture``'s env ids as a contiguous int32 tensor on the env's device, after checking on the host that they
    are a 1-D integer tensor within [0, num_envs) -- a gather kernel would read past its arrays otherwise.

    The check reads the ids' min and max (one host sync on CUDA); the training loop never pays it: the runner and
    the ISB capture all envs (``env_ids=None``) and restore through a per-env mask, which cannot address a
    missing env."""
    if not isinstance(env_ids, torch.Tensor) or env_ids.dim() != 1:
        raise ValueError("capture: env_ids must be a 1-D tensor of env indices")
    if env_ids.dtype == torch.bool or env_ids.dtype.is_floating_point or env_ids.dtype.is_complex:
        raise ValueError(f"capture: env_ids must be an integer tensor, got {env_ids.dtype}")
    if env_ids.numel():
        lo, hi = (int(v) for v in torch.aminmax(env_ids))
        if lo < 0 or hi >= env.num_envs:
            raise ValueError(f"capture: env ids must lie in [0, {env.num_envs}), got {lo}..{hi}")
    return env_ids.to(device=env.device, dtype=torch.int32).contiguous()


def restore_inputs(states: torch.Tensor, mask: torch.Tensor, env) -> tuple[wp.array, wp.array]:
    """Checked, contiguous Warp views of ``restore``'s states (num_envs, state_dim) and bool mask (num_envs,)."""
    if states.shape != (env.num_envs, env.state_dim) or mask.shape != (env.num_envs,):
        raise ValueError(f"restore: states {tuple(states.shape)} / mask {tuple(mask.shape)} do not match env")
    if mask.dtype != torch.bool:
        raise ValueError(f"restore: mask must be a bool tensor (one entry per env), got {mask.dtype}")
    if not states.dtype.is_floating_point:
        raise ValueError(f"restore: states must be a floating-point tensor, got {states.dtype}")
    src = wp.from_torch(states.to(device=env.device, dtype=torch.float32).contiguous())
    return src, wp.from_torch(mask.to(device=env.device, dtype=torch.bool).contiguous())
