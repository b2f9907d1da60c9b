"""Terrain tiles at known points and the Warp height scan against a numpy reference (CPU)."""

import math

import numpy as np
import pytest
import warp as wp

from sim.quadruped.heightscan import HeightScanner, scan_offsets
from sim.quadruped.terrain import TERRAIN_TYPES, TerrainConfig, generate_terrain, tile_layout


@pytest.fixture(scope="module")
def terrain():
    return generate_terrain(TerrainConfig(num_rows=5))


def tile(terrain, row, kind):
    p, b = terrain.tile_pixels, terrain.border_pixels
    col = terrain.cfg.types.index(kind)
    return terrain.heights[b + row * p : b + (row + 1) * p, b + col * p : b + (col + 1) * p]


def test_layout_difficulty_and_border(terrain):
    """5 rows x 6 types of 8 m tiles inside legged_gym's 25 m flat border (250 samples of 0.1 m a side)."""
    assert terrain.heights.shape == (5 * 80 + 500, len(TERRAIN_TYPES) * 80 + 500)
    np.testing.assert_allclose(
        terrain.tile_difficulty, np.repeat([[0.0], [0.2], [0.4], [0.6], [0.8]], 6, axis=1)
    )
    assert terrain.type_names == TERRAIN_TYPES and terrain.tile_types.tolist() == [list(range(6))] * 5
    np.testing.assert_array_equal(tile(terrain, 4, "flat"), 0.0)
    c = terrain.tile_center(2, 3)
    np.testing.assert_allclose(c[:2], [25 + 2 * 8 + 4, 25 + 3 * 8 + 4])
    np.testing.assert_allclose(terrain.tile_centers()[2, 3], c)
    np.testing.assert_allclose(terrain.tiles_middle(), [25 + 5 * 8 / 2, 25 + 6 * 8 / 2])
    h = terrain.heights
    for border in (h[:250], h[-250:], h[:, :250], h[:, -250:]):
        np.testing.assert_array_equal(border, 0.0)
    assert np.abs(h[250:-250, 250:-250]).max() > 0.1  # the tiles are not flat


@pytest.mark.parametrize("kind", TERRAIN_TYPES)
def test_every_tile_has_a_flat_centre_platform(terrain, kind):
    t = tile(terrain, 4, kind)
    plat = t[40 - 15 : 40 + 15, 40 - 15 : 40 + 15]
    assert plat.max() == plat.min()


def test_stairs_have_the_parametrised_step_height(terrain):
    d = 0.8
    step = 0.05 + 0.18 * d  # 0.194 m, quantised to 0.005 m -> 0.195
    up = tile(terrain, 4, "stairs_up")[:, 40]  # a line through the centre along x
    down = tile(terrain, 4, "stairs_down")[:, 40]
    rise = np.diff(up[:40])
    steps = rise[np.abs(rise) > 1e-6]
    np.testing.assert_allclose(
        steps, -round(step / 0.005) * 0.005, atol=1e-6
    )  # stairs up: the centre is lowest
    assert down[40] > down[0] and np.allclose(
        np.diff(down[:40])[np.abs(np.diff(down[:40])) > 1e-6], round(step / 0.005) * 0.005, atol=1e-6
    )
    treads = np.diff(np.flatnonzero(np.abs(rise) > 1e-6))
    assert set(treads.tolist()) == {3}  # 0.31 m treads on the 0.1 m grid


def test_slope_and_roughness(terrain):
    d = 0.8
    smooth = tile(terrain, 4, "smooth_slope")[:, 40]
    grad = np.diff(smooth[:20]) / 0.1
    np.testing.assert_allclose(grad.mean(), 0.4 * d, atol=0.02)  # slope 0.32 m/m up to the platform
    rough = tile(terrain, 4, "rough_slope")
    noise = rough - tile(terrain, 4, "smooth_slope")
    outside = np.ones_like(noise, dtype=bool)
    outside[25:55, 25:55] = False
    assert 0.03 < np.abs(noise[outside]).max() <= 0.05 + 1e-6


def test_discrete_obstacles_heights(terrain):
    t = tile(terrain, 4, "discrete")
    h = 0.05 + 0.2 * 0.8
    levels = set(np.round(np.unique(t) / 0.005).astype(int).tolist())
    allowed = {0} | {round(v / 0.005) for v in (-h, -h / 2, h / 2, h)}
    assert levels <= allowed and len(levels) > 2


def test_the_type_under_a_point_is_its_tiles_column_and_the_border_around_them(terrain):
    """World x runs along the rows (difficulty), y along the columns (types); off the tiles, or at a non-finite
    position, the point is on the border (index len(types))."""
    import torch

    cols = len(terrain.cfg.types)
    centres = torch.as_tensor(terrain.tile_centers()[..., :2].reshape(-1, 2))
    assert terrain.type_under(centres).tolist() == list(range(cols)) * terrain.cfg.num_rows
    b, side = terrain.cfg.border_size, terrain.cfg.tile_size
    rows = terrain.cfg.num_rows
    corners = torch.tensor([[b + 0.01, b + 0.01], [b + rows * side - 0.01, b + cols * side - 0.01]])
    assert terrain.type_under(corners).tolist() == [0, cols - 1]
    outside = [
        [b - 0.01, b + 1.0],
        [b + 1.0, b - 0.01],
        [b + rows * side + 0.01, b + 1.0],
        [b + 1.0, b + cols * side + 0.01],
        [float("nan"), b + 1.0],
        [float("inf"), 0.0],
        [1e30, 1e30],
    ]
    off = torch.tensor(outside)
    assert terrain.type_under(off).tolist() == [cols] * 7


LEGGED_GYM_COLUMNS = (
    ["smooth_slope_down", "smooth_slope"]
    + ["rough_slope"] * 2
    + ["stairs_up"] * 7
    + ["stairs_down"] * 5
    + ["discrete"] * 4
)
"""legged_gym's 20 columns: choice j / 20 + 0.001 against the cumulative shares 0.1, 0.2, 0.55, 0.8, 1."""


def test_legged_gym_layout_has_its_twenty_columns_by_proportion():
    kinds, difficulty = tile_layout(TerrainConfig(layout="legged_gym", num_rows=3))
    assert kinds.tolist() == [LEGGED_GYM_COLUMNS] * 3
    np.testing.assert_allclose(difficulty, np.repeat([[0.0], [1 / 3], [2 / 3]], 20, axis=1))
    kinds, _ = tile_layout(
        TerrainConfig(layout="legged_gym", num_rows=1, num_cols=4, proportions=(0, 0, 0.5, 0, 0.5))
    )
    assert kinds.tolist() == [["stairs_up", "stairs_up", "discrete", "discrete"]]


def test_random_layout_draws_types_by_proportion_and_the_three_difficulties():
    cfg = TerrainConfig(layout="random", num_rows=40, num_cols=50, seed=3)
    kinds, difficulty = tile_layout(cfg)
    assert set(np.unique(difficulty).tolist()) == {0.5, 0.75, 0.9}
    share = {k: float(np.mean(kinds == k)) for k in np.unique(kinds)}
    expected = {
        "smooth_slope_down": 0.05,
        "smooth_slope": 0.05,
        "rough_slope": 0.1,
        "stairs_up": 0.35,
        "stairs_down": 0.25,
        "discrete": 0.2,
    }
    assert share.keys() == expected.keys()
    for k, p in expected.items():  # 2000 tiles: 4 standard errors
        assert abs(share[k] - p) < 4 * np.sqrt(p * (1 - p) / kinds.size), k
    again, _ = tile_layout(cfg)
    other, _ = tile_layout(TerrainConfig(layout="random", num_rows=40, num_cols=50, seed=4))
    assert (again == kinds).all() and (other != kinds).any()


def test_a_wide_layout_reports_each_type_once_over_all_its_tiles():
    """The legged_gym layout's 7 stair-up columns are one group; the type under a point is the type of its tile,
    and a slope-down tile is the slope upside down."""
    import torch

    ter = generate_terrain(TerrainConfig(layout="legged_gym", num_rows=2, num_obstacles=2))
    assert ter.type_names == (
        "smooth_slope_down",
        "smooth_slope",
        "rough_slope",
        "stairs_up",
        "stairs_down",
        "discrete",
    )
    assert (ter.num_rows, ter.num_cols, ter.num_tiles) == (2, 20, 40)
    centres = torch.as_tensor(ter.tile_centers()[..., :2].reshape(-1, 2))
    names = [ter.type_names[i] for i in ter.type_under(centres).tolist()]
    assert names == LEGGED_GYM_COLUMNS * 2
    p, b = ter.tile_pixels, ter.border_pixels
    down, up = (ter.heights[b + p : b + 2 * p, b + c * p : b + (c + 1) * p] for c in (0, 1))
    np.testing.assert_allclose(down, -up, atol=1e-6)
    assert up[40, 40] > up[0, 40] > 0 - 1e-9


def test_bad_layouts_are_one_line_errors():
    with pytest.raises(ValueError, match="layout must be one of"):
        TerrainConfig(layout="spiral").validate()
    with pytest.raises(ValueError, match="proportions"):
        TerrainConfig(proportions=(0.5, 0.5, 0.5, 0.0, 0.0)).validate()
    with pytest.raises(ValueError, match="random_difficulties"):
        TerrainConfig(random_difficulties=(1.5,)).validate()


def test_unknown_terrain_type_is_rejected():
    with pytest.raises(ValueError, match="unknown terrain type"):
        generate_terrain(TerrainConfig(types=("flat", "lava")))


def test_height_scan_matches_numpy_reference(terrain):
    rng = np.random.default_rng(0)
    n = 16
    pos = np.stack([rng.uniform(1, 39, n), rng.uniform(1, 47, n), rng.uniform(0, 1, n)], axis=1).astype(
        np.float32
    )
    yaw = rng.uniform(-math.pi, math.pi, n)
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1).astype(np.float32)
    scanner = HeightScanner(terrain, "cpu")
    out = wp.zeros((n, 187), dtype=wp.float32)
    scanner.scan(wp.array(pos, dtype=wp.vec3), wp.array(quat, dtype=wp.quat), out)
    off = scan_offsets()
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = pos[:, :1] + c * off[None, :, 0] - s * off[None, :, 1]
    wy = pos[:, 1:2] + s * off[None, :, 0] + c * off[None, :, 1]
    np.testing.assert_allclose(out.numpy(), terrain.height_at(wx, wy), atol=1e-5)


def test_newton_heightfield_has_the_terrain_orientation():
    """Spheres dropped on a field raised 0.4 m for x >= 8 m come to rest at the terrain's height below them
    (Newton's rows run along y: the x-major array must go in transposed)."""
    import newton

    from sim.quadruped.terrain import Terrain

    h = np.zeros((160, 80), dtype=np.float32)
    h[80:, :] = 0.4
    terr = Terrain(
        cfg=TerrainConfig(num_rows=2, types=("flat",)),
        heights=h,
        tile_difficulty=np.zeros((2, 1)),
        tile_types=np.zeros((2, 1), np.int64),
        type_names=("flat",),
    )
    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    terr.add_to_builder(b)
    for x, z in [(4.0, 0.5), (12.0, 0.9)]:
        body = b.add_body(xform=wp.transform(wp.vec3(x, 4.0, z), wp.quat_identity()))
        b.add_shape_sphere(body, radius=0.1)
    model = b.finalize(device="cpu")
    s0, s1, ctrl = model.state(), model.state(), model.control()
    solver = newton.solvers.SolverMuJoCo(model, use_mujoco_contacts=True)
    for _ in range(200):  # 1 s
        s0.clear_forces()
        solver.step(s0, s1, ctrl, None, 0.005)
        s0, s1 = s1, s0
    z = s0.body_q.numpy()[:, 2]
    np.testing.assert_allclose(z, [0.1, 0.5], atol=0.01)
