"""legged_gym-style terrain (Rudin et al. 2021) as one height field of 8 m x 8 m tiles.

Three layouts (``TerrainConfig.layout``): ``columns`` (ours, the default: one column per entry of ``types``, row i
at difficulty d = i / num_rows), ``legged_gym`` (legged_gym's curriculum layout: ``num_cols`` columns whose types
follow ``proportions``, rows = difficulty) and ``random`` (legged_gym's randomized terrain: every tile a type drawn
by ``proportions`` and a difficulty drawn from ``random_difficulties``). Per difficulty d: slope 0.4 d; rough noise
+-5 cm on top of the slope; stair height 0.05 + 0.18 d with 0.31 m treads; discrete obstacles 0.05 + 0.2 d high;
every tile keeps a flat 3 m platform at its centre. A flat border (legged_gym: 25 m) at height 0 surrounds the
tiles, so that no robot walks off the ground within an episode. Heights are metres, quantised to the vertical scale
(0.005 m) on a 0.1 m grid, array [x index, y index]. The world frame has x, y in metres from the height field's
corner and z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from sim.checks import integers, non_negative, positive, require

TERRAIN_TYPES = ("flat", "smooth_slope", "rough_slope", "stairs_up", "stairs_down", "discrete")
"""The columns of the default layout, in order."""
KNOWN_TYPES = (*TERRAIN_TYPES, "smooth_slope_down")
"""Every tile type: ``smooth_slope_down`` is the pyramid the other way up (the platform is its bottom), the first
half of legged_gym's smooth-slope share."""
LAYOUTS = ("columns", "legged_gym", "random")
PROPORTION_TYPES = ("smooth_slope", "rough_slope", "stairs_up", "stairs_down", "discrete")
"""What ``TerrainConfig.proportions`` weigh, in legged_gym's order of ``terrain_proportions``."""
POSITIVE_FIELDS = (
    "tile_size",
    "horizontal_scale",
    "vertical_scale",
    "platform_size",
    "rough_downsample",
    "stair_width",
    "obstacle_min_size",
    "obstacle_max_size",
    "ground_depth",
)
"""The ``TerrainConfig`` lengths [m] that must be > 0, in the order ``validate`` checks them."""
NON_NEGATIVE_FIELDS = (
    "slope_per_difficulty",
    "rough_noise",
    "stair_height_base",
    "stair_height_per_difficulty",
    "obstacle_height_base",
    "obstacle_height_per_difficulty",
)
"""The ``TerrainConfig`` slope and heights that must be >= 0, checked in this order after ``POSITIVE_FIELDS``."""


@dataclass(kw_only=True)
class TerrainConfig:
    """Terrain layout and parameters (legged_gym's defaults)."""

    tile_size: float = 8.0
    """Side of a square tile [m]."""
    horizontal_scale: float = 0.1
    """Grid spacing [m]."""
    vertical_scale: float = 0.005
    """Height quantum [m]."""
    num_rows: int = 10
    """Difficulty levels (rows)."""
    layout: str = "columns"
    """columns: one column per entry of ``types`` (6 columns of 8 m: every type's edge within 16 m of the middle);
    legged_gym: legged_gym's curriculum layout of ``num_cols`` columns, column j of the type whose share of
    ``proportions`` holds j / num_cols (20 columns over 160 m: slopes and obstacles 48-64 m from the middle);
    random: legged_gym's randomized terrain (no curriculum), each tile's type drawn by ``proportions`` and its
    difficulty from ``random_difficulties``."""
    types: tuple[str, ...] = TERRAIN_TYPES
    """Terrain type of each column (layout columns)."""
    num_cols: int = 20
    """Columns of the legged_gym and random layouts (legged_gym's num_cols)."""
    proportions: tuple[float, float, float, float, float] = (0.1, 0.1, 0.35, 0.25, 0.2)
    """Shares of smooth slope (its first half downwards), rough slope, stairs up, stairs down and discrete
    obstacles in the legged_gym and random layouts (legged_gym's terrain_proportions); they sum to 1."""
    random_difficulties: tuple[float, ...] = (0.5, 0.75, 0.9)
    """Difficulties a tile of the random layout draws from (legged_gym's randomized_terrain)."""
    platform_size: float = 3.0
    """Flat platform at each tile centre [m]."""
    slope_per_difficulty: float = 0.4
    rough_noise: float = 0.05
    """Half-range of the rough-slope noise [m]."""
    rough_downsample: float = 0.2
    """Grid of the rough noise before bilinear upsampling [m]."""
    stair_width: float = 0.31
    stair_height_base: float = 0.05
    stair_height_per_difficulty: float = 0.18
    obstacle_height_base: float = 0.05
    obstacle_height_per_difficulty: float = 0.2
    obstacle_min_size: float = 1.0
    obstacle_max_size: float = 2.0
    num_obstacles: int = 20
    ground_depth: float = 1.0
    """Solid ground below the field's lowest point [m]. MuJoCo collides with a height field as prisms that reach
    this far below the lowest sample (its hfield "base"); with Newton's default (0.1 mm) a flat field is a skin on
    which the thighs and shanks of robots standing at normal height register contacts on most steps."""
    border_size: float = 25.0
    """Flat ground around the tiles [m] (legged_gym's border): at 1 m/s per axis a robot covers 28 m in a 20 s
    episode, and every tile centre lies half a tile inside the border."""
    seed: int = 0

    def validate(self) -> None:
        p = "env.terrain."
        positive(self, *POSITIVE_FIELDS, prefix=p)
        non_negative(self, *NON_NEGATIVE_FIELDS, prefix=p)
        pixels = self.tile_size / self.horizontal_scale
        require(
            p + "tile_size",
            self.tile_size,
            pixels >= 8 and abs(pixels - round(pixels)) < 1e-6,
            f"a whole multiple (>= 8) of horizontal_scale {self.horizontal_scale}",
        )
        require(
            p + "platform_size",
            self.platform_size,
            self.platform_size <= self.tile_size,
            f"<= tile_size {self.tile_size}",
        )
        require(
            p + "obstacle_max_size",
            self.obstacle_max_size,
            self.obstacle_min_size < self.obstacle_max_size <= self.tile_size,
            "in (obstacle_min_size, tile_size]",
        )
        integers(self, "num_rows", prefix=p)
        integers(self, "num_obstacles", minimum=0, prefix=p)
        unknown = [t for t in self.types if t not in KNOWN_TYPES]
        if unknown:
            raise ValueError(f"unknown terrain type(s) {unknown}; known: {', '.join(KNOWN_TYPES)}")
        if not self.types:
            raise ValueError("terrain needs at least one type")
        non_negative(self, "border_size", prefix=p)
        if self.layout not in LAYOUTS:
            raise ValueError(f"env.terrain.layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        integers(self, "num_cols", prefix=p)
        shares = np.asarray(self.proportions, dtype=float)
        valid_shares = len(shares) == len(PROPORTION_TYPES) and bool(np.all(shares >= 0))
        require(
            p + "proportions",
            self.proportions,
            valid_shares and abs(shares.sum() - 1) < 1e-6,
            f"{len(PROPORTION_TYPES)} shares >= 0 summing to 1",
        )
        difficulties = self.random_difficulties
        require(
            p + "random_difficulties",
            difficulties,
            len(difficulties) > 0 and all(0 <= d <= 1 for d in difficulties),
            "one or more values in [0, 1]",
        )


@dataclass
class Terrain:
    """The generated height field and where its tiles are."""

    cfg: TerrainConfig
    heights: np.ndarray
    """(nx, ny) float32 heights [m]; sample (i, j) sits at x = i * horizontal_scale, y = j * horizontal_scale."""
    tile_difficulty: np.ndarray
    """(num_rows, num_cols) float32 difficulty of each tile."""
    tile_types: np.ndarray
    """(num_rows, num_cols) int64: each tile's type, an index into ``type_names``."""
    type_names: tuple[str, ...]
    """The types the layout places, each once (repeated columns of a type share one name)."""
    _type_tables: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_rows(self) -> int:
        return self.tile_types.shape[0]

    @property
    def num_cols(self) -> int:
        return self.tile_types.shape[1]

    @property
    def num_tiles(self) -> int:
        return self.tile_types.size

    @property
    def tile_pixels(self) -> int:
        return int(round(self.cfg.tile_size / self.cfg.horizontal_scale))

    @property
    def border_pixels(self) -> int:
        return int(round(self.cfg.border_size / self.cfg.horizontal_scale))

    def tile_center(self, row: int, col: int) -> np.ndarray:
        """World (x, y, z) [m] of the centre of tile (row, col), on its platform."""
        p, b = self.tile_pixels, self.border_pixels
        i, j = b + row * p + p // 2, b + col * p + p // 2
        hs = self.cfg.horizontal_scale
        return np.array([i * hs, j * hs, self.heights[i, j]], dtype=np.float32)

    def tile_centers(self) -> np.ndarray:
        """(num_rows, num_cols, 3) float32 centres of every tile (``tile_center``)."""
        rows, cols = self.num_rows, self.num_cols
        return np.array(
            [[self.tile_center(r, c) for c in range(cols)] for r in range(rows)], dtype=np.float32
        )

    def tiles_middle(self) -> np.ndarray:
        """World (x, y) [m] of the middle of the tiled area (the border excluded, as it is symmetric)."""
        b, p, hs = self.border_pixels, self.tile_pixels, self.cfg.horizontal_scale
        rows, cols = self.num_rows, self.num_cols
        return np.array([(b + rows * p / 2) * hs, (b + cols * p / 2) * hs], dtype=np.float32)

    def tile_under(self, xy):
        """(M, 2) world x, y [m] (a torch tensor) -> (M,) int64: the flat index row * num_cols + col of the tile
        under each point, ``num_tiles`` off the tiles (the border, or a non-finite position)."""
        import torch

        p, b, hs = self.tile_pixels, self.border_pixels, self.cfg.horizontal_scale
        tile = torch.floor((xy / hs - b) / p)
        tile = torch.nan_to_num(tile, nan=-1.0, posinf=-1.0, neginf=-1.0).clamp(-1.0, 1e6).long()
        rows, cols = self.num_rows, self.num_cols
        inside = (tile[:, 0] >= 0) & (tile[:, 0] < rows) & (tile[:, 1] >= 0) & (tile[:, 1] < cols)
        flat = tile[:, 0] * cols + tile[:, 1]
        return torch.where(inside, flat, torch.full_like(flat, self.num_tiles))

    def type_under(self, xy):
        """(M, 2) world x, y [m] (a torch tensor) -> (M,) int64: the type (an index into ``type_names``) of the
        tile under each point, ``len(type_names)`` off the tiles (``tile_under``)."""
        import torch

        key = str(xy.device)
        if key not in self._type_tables:  # once per device: no host-to-device copy per call
            table = np.append(self.tile_types.ravel(), len(self.type_names))
            self._type_tables[key] = torch.as_tensor(table, device=xy.device)
        return self._type_tables[key][self.tile_under(xy)]

    def add_to_builder(self, builder) -> None:
        """Add the field to a ``newton.ModelBuilder`` (with SolverMuJoCo's custom attributes registered) as one
        heightfield shape shared by all worlds, ``ground_depth`` deep, placed so that sample (i, j) sits at world
        (i * spacing, j * spacing).

        Newton's ``Heightfield`` takes data (nrow, ncol) with rows along y and columns along x, spanning
        [-hx, hx] x [-hy, hy] around the shape's origin, so the [x, y] array goes in transposed."""
        import newton
        import warp as wp

        nx, ny = self.heights.shape
        hs = self.cfg.horizontal_scale
        hx, hy = (nx - 1) * hs / 2, (ny - 1) * hs / 2
        lo, hi = float(self.heights.min()), float(self.heights.max())
        field = newton.Heightfield(
            data=np.ascontiguousarray(self.heights.T),
            nrow=ny,
            ncol=nx,
            hx=hx,
            hy=hy,
            min_z=lo,
            max_z=max(hi, lo + 1e-3),
        )
        builder.add_shape_heightfield(
            xform=wp.transform(wp.vec3(hx, hy, 0.0), wp.quat_identity()),
            heightfield=field,
            custom_attributes={"mujoco:hfield_base": self.cfg.ground_depth},
        )

    def mesh(self, stride: int = 2) -> dict[str, np.ndarray]:
        """Triangle mesh of the field for visualisation, every ``stride``-th sample: ``vertices`` (V, 3) [m],
        ``triangles`` (T, 3) int32, ``colors`` (V, 3) uint8 (height, blue low -> yellow high)."""
        h = self.heights[::stride, ::stride]
        nx, ny = h.shape
        hs = self.cfg.horizontal_scale * stride
        xx, yy = np.meshgrid(np.arange(nx) * hs, np.arange(ny) * hs, indexing="ij")
        vertices = np.stack([xx.ravel(), yy.ravel(), h.ravel()], axis=1).astype(np.float32)
        idx = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
        triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)
        t = (h.ravel() - h.min()) / max(float(np.ptp(h)), 1e-6)
        colors = np.stack([255 * t, 80 + 175 * t, 255 * (1 - t)], axis=1).astype(np.uint8)
        return {"vertices": vertices, "triangles": triangles, "colors": colors}

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height [m] at world points (the reference the Warp sampler is tested against)."""
        hs = self.cfg.horizontal_scale
        nx, ny = self.heights.shape
        interp = RegularGridInterpolator((np.arange(nx) * hs, np.arange(ny) * hs), self.heights)
        pts = np.stack([np.clip(x, 0, (nx - 1) * hs), np.clip(y, 0, (ny - 1) * hs)], axis=-1)
        return interp(pts)


def generate_terrain(cfg: TerrainConfig) -> Terrain:
    """All tiles of the layout; deterministic in ``cfg.seed``."""
    cfg.validate()
    kinds, difficulty = tile_layout(cfg)
    rows, cols = kinds.shape
    rng = np.random.default_rng(cfg.seed)
    p = int(round(cfg.tile_size / cfg.horizontal_scale))
    b = int(round(cfg.border_size / cfg.horizontal_scale))
    heights = np.zeros((rows * p + 2 * b, cols * p + 2 * b), dtype=np.float32)
    for row in range(rows):
        for col in range(cols):
            i, j = b + row * p, b + col * p
            heights[i : i + p, j : j + p] = make_tile(kinds[row, col], float(difficulty[row, col]), cfg, rng)
    names = (
        tuple(dict.fromkeys(kinds.ravel().tolist())) if cfg.layout == "columns" else _proportion_names(cfg)
    )
    types = np.vectorize(names.index, otypes=[np.int64])(kinds)
    return Terrain(
        cfg=cfg,
        heights=heights,
        tile_difficulty=difficulty.astype(np.float32),
        tile_types=types,
        type_names=names,
    )


def tile_layout(cfg: TerrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) type names and (rows, cols) difficulties of the layout ``cfg.layout``. The random layout's
    draws come from a generator of their own (seeded from ``cfg.seed``), so that the tiles' own draws (rough
    noise, obstacles) take the same stream in every layout."""
    rows = cfg.num_rows
    if cfg.layout == "columns":
        kinds = np.array([list(cfg.types)] * rows, dtype=object)
        return kinds, np.repeat((np.arange(rows) / rows)[:, None], len(cfg.types), axis=1)
    cols = cfg.num_cols
    if cfg.layout == "legged_gym":  # legged_gym's curiculum(): choice = j / num_cols + 0.001 per column
        choice = np.repeat((np.arange(cols) / cols + 0.001)[None, :], rows, axis=0)
        return _type_of_choice(choice, cfg.proportions), np.repeat(
            (np.arange(rows) / rows)[:, None], cols, axis=1
        )
    rng = np.random.default_rng([cfg.seed, 1])  # legged_gym's randomized_terrain(): per tile, row-major
    draws = [(rng.uniform(), rng.choice(cfg.random_difficulties)) for _ in range(rows * cols)]
    choice, difficulty = (np.array(v, dtype=float).reshape(rows, cols) for v in zip(*draws, strict=True))
    return _type_of_choice(choice, cfg.proportions), difficulty


def _type_of_choice(choice: np.ndarray, proportions) -> np.ndarray:
    """legged_gym's make_terrain: the type whose cumulative share of ``proportions`` (``PROPORTION_TYPES``) first
    exceeds each ``choice`` in [0, 1); the smooth slope's lower half slopes down (its platform the bottom)."""
    edges = np.cumsum(proportions)
    index = np.minimum(np.searchsorted(edges, choice, side="right"), len(PROPORTION_TYPES) - 1)
    kinds = np.array(PROPORTION_TYPES, dtype=object)[index]
    kinds[(index == 0) & (choice < edges[0] / 2)] = "smooth_slope_down"
    return kinds


def _proportion_names(cfg: TerrainConfig) -> tuple[str, ...]:
    """The types the legged_gym and random layouts can place (a share > 0), in a fixed order, so that every seed of
    a random layout reports the same groups."""
    names = ["smooth_slope_down"] if cfg.proportions[0] > 0 else []
    return (*names, *(k for k, share in zip(PROPORTION_TYPES, cfg.proportions, strict=True) if share > 0))


def make_tile(kind: str, d: float, cfg: TerrainConfig, rng: np.random.Generator) -> np.ndarray:
    """One tile's (p, p) heights [m], quantised to the vertical scale, centre platform flat."""
    p = int(round(cfg.tile_size / cfg.horizontal_scale))
    if kind == "flat":
        h = np.zeros((p, p))
    elif kind == "smooth_slope":
        h = pyramid_slope(p, cfg.slope_per_difficulty * d, cfg)
    elif kind == "smooth_slope_down":
        h = pyramid_slope(p, -cfg.slope_per_difficulty * d, cfg)
    elif kind == "rough_slope":
        h = pyramid_slope(p, cfg.slope_per_difficulty * d, cfg) + rough_noise(p, cfg, rng)
    elif kind == "stairs_up":  # the platform is the pit's floor: walking out climbs
        h = pyramid_stairs(p, -(cfg.stair_height_base + cfg.stair_height_per_difficulty * d), cfg)
    elif kind == "stairs_down":  # the platform is the top: walking out descends
        h = pyramid_stairs(p, cfg.stair_height_base + cfg.stair_height_per_difficulty * d, cfg)
    elif kind == "discrete":
        h = discrete_obstacles(p, cfg.obstacle_height_base + cfg.obstacle_height_per_difficulty * d, cfg, rng)
    else:
        raise ValueError(f"unknown terrain type {kind!r}")
    h = np.round(h / cfg.vertical_scale) * cfg.vertical_scale
    return _flatten_platform(h, p, cfg).astype(np.float32)


def _platform_slice(p: int, cfg: TerrainConfig) -> slice:
    half = int(cfg.platform_size / cfg.horizontal_scale / 2)
    return slice(p // 2 - half, p // 2 + half)


def _flatten_platform(h: np.ndarray, p: int, cfg: TerrainConfig) -> np.ndarray:
    s = _platform_slice(p, cfg)
    h[s, s] = h[p // 2, p // 2] if h[s, s].std() > 0 else h[s, s]
    return h


def pyramid_slope(p: int, slope: float, cfg: TerrainConfig) -> np.ndarray:
    """A pyramid rising with ``slope`` [m/m] from the tile edge to the centre platform (the platform is its top)."""
    c = p / 2
    idx = np.arange(p) + 0.5
    dist_to_edge = np.minimum(c - np.abs(idx - c), c)  # [pixels] from the nearest edge, per axis
    edge = np.minimum(dist_to_edge[:, None], dist_to_edge[None, :]) * cfg.horizontal_scale
    top = (cfg.tile_size - cfg.platform_size) / 2
    return slope * np.minimum(edge, top)


def rough_noise(p: int, cfg: TerrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Uniform noise in +-rough_noise on a coarse grid, bilinearly upsampled to the tile grid."""
    step = max(1, int(round(cfg.rough_downsample / cfg.horizontal_scale)))
    coarse_n = p // step + 1
    levels = np.arange(-cfg.rough_noise, cfg.rough_noise + 1e-9, cfg.vertical_scale)
    coarse = rng.choice(levels, size=(coarse_n, coarse_n))
    grid = np.arange(coarse_n) * step
    interp = RegularGridInterpolator((grid, grid), coarse)
    ii, jj = np.meshgrid(np.arange(p), np.arange(p), indexing="ij")
    return interp(np.stack([ii, jj], axis=-1))


def pyramid_stairs(p: int, step_height: float, cfg: TerrainConfig) -> np.ndarray:
    """Concentric square steps of ``stair_width`` treads, each ``step_height`` [m] higher towards the centre
    (negative: lower), until the centre platform."""
    w = int(round(cfg.stair_width / cfg.horizontal_scale))
    step_height = round(step_height / cfg.vertical_scale) * cfg.vertical_scale  # every step the same quantum
    plat = int(cfg.platform_size / cfg.horizontal_scale)
    h = np.zeros((p, p))
    lo, hi, level = 0, p, 0.0
    while hi - lo - 2 * w >= plat:  # the innermost square (the platform) stays >= platform_size
        lo, hi = lo + w, hi - w
        level += step_height
        h[lo:hi, lo:hi] = level
    return h


def discrete_obstacles(p: int, height: float, cfg: TerrainConfig, rng: np.random.Generator) -> np.ndarray:
    """``num_obstacles`` axis-aligned rectangles of 1..2 m sides at +-height or +-height/2 (legged_gym)."""
    h = np.zeros((p, p))
    lo = int(cfg.obstacle_min_size / cfg.horizontal_scale)
    hi = int(cfg.obstacle_max_size / cfg.horizontal_scale)
    levels = np.array([-height, -height / 2, height / 2, height])
    for _ in range(cfg.num_obstacles):
        w, length = rng.integers(lo, hi, size=2)
        i0 = rng.integers(0, max(1, p - w))
        j0 = rng.integers(0, max(1, p - length))
        h[i0 : i0 + w, j0 : j0 + length] = rng.choice(levels)
    s = _platform_slice(p, cfg)
    h[s, s] = 0.0
    return h
