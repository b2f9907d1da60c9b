"""Quaternion helpers on torch tensors (xyzw, as Warp and Newton store them), for what the envs hand to recordings."""

from __future__ import annotations

import torch


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``v`` (..., 3) rotated by the unit quaternions ``q`` (..., 4) xyzw: v + 2 w (u x v) + 2 u x (u x v)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_yaw(q: torch.Tensor) -> torch.Tensor:
    """The heading [rad] of the unit quaternions ``q`` (..., 4) xyzw: the angle of the rotated x axis about z."""
    x, y, z, w = q.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
