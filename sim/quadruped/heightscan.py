"""Height scan of the terrain around every robot: 17 x 11 points (x -0.8..0.8 m, y -0.5..0.5 m, 0.1 m apart)
in the base's heading frame (yaw only, legged_gym's quat_apply_yaw), sampled bilinearly, one launch for all envs."""

from __future__ import annotations

import numpy as np
import warp as wp

from sim.quadruped.terrain import Terrain

SCAN_X = np.round(np.arange(-0.8, 0.8001, 0.1), 6)
SCAN_Y = np.round(np.arange(-0.5, 0.5001, 0.1), 6)


@wp.struct
class HeightField:
    """A height field on a regular grid for the kernels' bilinear height queries."""

    heights: wp.array2d(dtype=wp.float32)
    """(nx, ny) heights [m]; sample (i, j) at x = i * spacing, y = j * spacing."""
    spacing: float
    nx: int
    ny: int


@wp.func
def field_cell(hf: HeightField, x: float, y: float):
    """The cell (i, j) under world (x, y) [m] and the point's place in it (fu, fv), each in [0, 1]: the grid
    points (i, j) to (i + 1, j + 1) surround it; points off the field take the nearest edge cell's edge."""
    u = wp.clamp(x / hf.spacing, 0.0, float(hf.nx - 1))
    v = wp.clamp(y / hf.spacing, 0.0, float(hf.ny - 1))
    i0 = wp.min(int(wp.floor(u)), hf.nx - 2)
    j0 = wp.min(int(wp.floor(v)), hf.ny - 2)
    return i0, j0, u - float(i0), v - float(j0)


@wp.func
def sample_height(hf: HeightField, x: float, y: float) -> float:
    """Bilinear height [m] at world (x, y); points off the field take the nearest edge value."""
    i0, j0, fu, fv = field_cell(hf, x, y)
    h00 = hf.heights[i0, j0]
    h10 = hf.heights[i0 + 1, j0]
    h01 = hf.heights[i0, j0 + 1]
    h11 = hf.heights[i0 + 1, j0 + 1]
    return (1.0 - fu) * ((1.0 - fv) * h00 + fv * h01) + fu * ((1.0 - fv) * h10 + fv * h11)


@wp.func
def on_field(hf: HeightField, x: float, y: float) -> bool:
    """Whether world (x, y) lies over the height field (beyond it there is no ground)."""
    far = hf.spacing * float(hf.nx - 1)
    wide = hf.spacing * float(hf.ny - 1)
    return x >= 0.0 and x <= far and y >= 0.0 and y <= wide


@wp.func
def heading_rotate(q: wp.quat, v: wp.vec2) -> wp.vec2:
    """Rotate a horizontal offset by the yaw of attitude q (x, y, z, w)."""
    f = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    yaw = wp.atan2(f[1], f[0])
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    return wp.vec2(c * v[0] - s * v[1], s * v[0] + c * v[1])


@wp.func
def scan_height(hf: HeightField, p: wp.vec3, q: wp.quat, offset: wp.vec2) -> float:
    """Terrain height [m] under the scan point ``offset`` (heading frame) of a base at p with attitude q: the one
    function the observation and ``HeightScanner`` both use."""
    d = heading_rotate(q, offset)
    return sample_height(hf, p[0] + d[0], p[1] + d[1])


@wp.kernel
def height_scan_kernel(
    hf: HeightField,
    base_pos: wp.array(dtype=wp.vec3),
    base_quat: wp.array(dtype=wp.quat),
    offsets: wp.array(dtype=wp.vec2),
    out: wp.array2d(dtype=wp.float32),
):
    """out[env, k] = terrain height [m] under scan point k of env (one thread per (env, point))."""
    i, k = wp.tid()
    out[i, k] = scan_height(hf, base_pos[i], base_quat[i], offsets[k])


def scan_offsets() -> np.ndarray:
    """(187, 2) scan points in the heading frame [m], x-major like legged_gym."""
    xx, yy = np.meshgrid(SCAN_X, SCAN_Y, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float32)


class HeightScanner:
    """Owns the device copy of a terrain and launches the scan for all envs."""

    def __init__(self, terrain: Terrain, device: str):
        self.device = device
        self.field = HeightField()
        self.field.heights = wp.array(terrain.heights, dtype=wp.float32, device=device)
        self.field.spacing = terrain.cfg.horizontal_scale
        self.field.nx, self.field.ny = terrain.heights.shape
        self.offsets = wp.array(scan_offsets(), dtype=wp.vec2, device=device)
        self.num_points = self.offsets.shape[0]

    def scan(self, base_pos: wp.array, base_quat: wp.array, out: wp.array2d) -> None:
        """Fill ``out`` (num_envs, 187) with terrain heights under each env's scan points."""
        n = base_pos.shape[0]
        if out.shape != (n, self.num_points):
            raise ValueError(f"height scan output must be {(n, self.num_points)}, got {out.shape}")
        wp.launch(
            height_scan_kernel,
            dim=(n, self.num_points),
            inputs=[self.field, base_pos, base_quat, self.offsets, out],
            device=self.device,
        )
