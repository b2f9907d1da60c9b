"""Race tracks: gates as (centre, yaw, opening width x height), the start pose and the arena bounds; built in
(``TRACKS``) or read from a JSON file (``load_track_file``, format in docs/usage.md).

A gate's local frame has x along its normal (the passing direction, yaw about world z), y lateral and z up. A gate
is passed when the drone's path crosses its plane from local x < 0 to x >= 0 inside the square opening. The frame
around the opening is ``frame_width`` wide on each side; crossing the plane through the frame is a crash.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

GATE_OPENING = 1.5
"""Default side of the square gate opening [m] (agile_flight's 1.5 m racing gates)."""


@dataclass(frozen=True, kw_only=True)
class Track:
    """A closed race track; one lap passes every gate once, in order."""

    name: str
    gate_centers: tuple[tuple[float, float, float], ...]
    """Gate centres in the world frame [m]."""
    gate_yaws_deg: tuple[float, ...]
    """Gate yaw about world z [deg]; the gate normal is (cos yaw, sin yaw, 0)."""
    start: tuple[float, float, float]
    """Nominal start position [m]."""
    opening: float = GATE_OPENING
    """Side of the square opening [m] of every gate without its own ``gate_sizes``."""
    gate_sizes: tuple[tuple[float, float], ...] | None = None
    """Per gate (width, height) of the opening [m]; None: every gate ``opening`` x ``opening``."""
    frame_width: float = 0.3
    """Width of the gate frame around the opening [m]."""
    margin: float = 4.0
    """Arena bounds: the box around gates and start, grown by this margin [m] (z from 0 up)."""
    arena: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Explicit arena bounds (low corner, high corner) [m]; None: from ``margin``."""

    def __post_init__(self) -> None:
        if len(self.gate_centers) != len(self.gate_yaws_deg) or len(self.gate_centers) < 1:
            raise ValueError(f"track {self.name!r}: need >= 1 gate with one yaw each")
        if self.gate_sizes is not None and len(self.gate_sizes) != len(self.gate_centers):
            raise ValueError(f"track {self.name!r}: need one (width, height) per gate")

    @property
    def num_gates(self) -> int:
        return len(self.gate_centers)

    def half_sizes(self) -> np.ndarray:
        """(G, 2) half width and half height of each gate's opening [m]."""
        sizes = (
            self.gate_sizes
            if self.gate_sizes is not None
            else [(self.opening, self.opening)] * self.num_gates
        )
        return 0.5 * np.array(sizes, dtype=np.float32)

    def start_yaw(self) -> float:
        """Yaw [rad] that points the drone from the start towards the first gate."""
        d = np.subtract(self.gate_centers[0], self.start)
        return math.atan2(d[1], d[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.arena is not None:
            return np.array(self.arena[0], dtype=np.float64), np.array(self.arena[1], dtype=np.float64)
        pts = np.array([*self.gate_centers, self.start])
        lo = pts.min(axis=0) - self.margin
        hi = pts.max(axis=0) + self.margin
        lo[2] = 0.0
        return lo, hi

    def corners_local(self, gate: int = 0) -> np.ndarray:
        """The four opening corners of a gate in its frame, shape (4, 3) [m]: (+y+z, -y+z, -y-z, +y-z)."""
        hy, hz = self.half_sizes()[gate]
        return np.array([[0.0, hy, hz], [0.0, -hy, hz], [0.0, -hy, -hz], [0.0, hy, -hz]], dtype=np.float32)

    def validate(self) -> None:
        """One-line errors for a track no drone can fly: non-positive sizes, gates or start outside the arena,
        overlapping gates."""
        name = f"track {self.name!r}"
        vals = [*np.ravel(self.gate_centers), *self.gate_yaws_deg, *self.start, self.frame_width]
        if not all(math.isfinite(v) for v in vals) or self.frame_width < 0:
            raise ValueError(f"{name}: coordinates must be finite and frame_width >= 0")
        half = self.half_sizes()
        if not np.all(np.isfinite(half) & (half > 0)):
            raise ValueError(f"{name}: gate openings must be positive, got {(2 * half).tolist()}")
        lo, hi = self.bounds()
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(
                f"{name}: arena must be (low corner, high corner) with low < high, got {lo}, {hi}"
            )
        box_lo, box_hi = self.frame_boxes()
        outside = np.flatnonzero(np.any(box_lo < lo, axis=1) | np.any(box_hi > hi, axis=1))
        if outside.size:
            g = int(outside[0])
            raise ValueError(
                f"{name}: gate {g} (centre {list(self.gate_centers[g])}, frame "
                f"{box_lo[g].round(2).tolist()}..{box_hi[g].round(2).tolist()}) leaves the arena"
            )
        if np.any(np.array(self.start) < lo) or np.any(np.array(self.start) > hi):
            raise ValueError(f"{name}: start {list(self.start)} lies outside the arena")
        pair = first_overlap(box_lo, box_hi)
        if pair is not None:
            raise ValueError(
                f"{name}: gates {pair[0]} and {pair[1]} overlap (their frames' boxes touch or intersect)"
            )

    def frame_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(G, 3) low and high corners [m] of the axis-aligned box around each gate's frame: the opening plus
        frame_width on every side, in the vertical plane the gate's yaw turns (its thickness neglected)."""
        half = self.half_sizes().astype(np.float64)
        yaw = np.radians(np.array(self.gate_yaws_deg, dtype=np.float64))
        lateral = half[:, 0] + self.frame_width  # along the gate's local y axis (-sin yaw, cos yaw, 0)
        extent = np.stack(
            [np.abs(np.sin(yaw)) * lateral, np.abs(np.cos(yaw)) * lateral, half[:, 1] + self.frame_width],
            axis=1,
        )
        centers = np.array(self.gate_centers, dtype=np.float64)
        return centers - extent, centers + extent

    def to_json(self) -> dict:
        """The track in the file format of ``load_track_file``."""
        lo, hi = self.bounds()
        half = self.half_sizes()
        gates = [
            {"center": list(c), "yaw_deg": y, "width": float(2 * h[0]), "height": float(2 * h[1])}
            for c, y, h in zip(self.gate_centers, self.gate_yaws_deg, half, strict=True)
        ]
        return {
            "name": self.name,
            "gates": gates,
            "start": list(self.start),
            "frame_width": self.frame_width,
            "arena": {"low": lo.tolist(), "high": hi.tolist()},
        }


def first_overlap(lo: np.ndarray, hi: np.ndarray, chunk: int = 512) -> tuple[int, int] | None:
    """The first pair (a, b), a < b, of the boxes ``lo``, ``hi`` (G, 3) that touch or intersect on every axis, or
    None; vectorised in chunks of ``chunk`` rows against all boxes (10 000 gates: 5 10^7 pairs in a few seconds).
    Touching counts: a gate's frame box is flat across its opening (its thickness neglected), so two identical
    gates share a face rather than a volume."""
    n = lo.shape[0]
    for start in range(0, n, chunk):
        a, b = slice(start, min(start + chunk, n)), slice(start, n)  # row i against the boxes from start on
        touch = np.all((lo[a, None, :] <= hi[None, b, :]) & (lo[None, b, :] <= hi[a, None, :]), axis=2)
        rows, cols = np.nonzero(np.triu(touch, k=1))
        if rows.size:
            return int(rows[0] + start), int(cols[0] + start)
    return None


def track_from_json(data: dict, name: str = "custom") -> Track:
    """A validated Track from the JSON format (see ``load_track_file``); one-line errors for missing keys."""
    try:
        gates = data["gates"]
        track = Track(
            name=str(data.get("name", name)),
            gate_centers=tuple(tuple(float(v) for v in g["center"]) for g in gates),
            gate_yaws_deg=tuple(float(g["yaw_deg"]) for g in gates),
            gate_sizes=tuple(
                (float(g.get("width", GATE_OPENING)), float(g.get("height", GATE_OPENING))) for g in gates
            ),
            start=tuple(float(v) for v in data["start"]),
            frame_width=float(data.get("frame_width", 0.3)),
            arena=(
                tuple(float(v) for v in data["arena"]["low"]),
                tuple(float(v) for v in data["arena"]["high"]),
            ),
        )
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, ValueError) and str(e).startswith("track"):
            raise
        raise ValueError(f"track {name!r}: bad or missing field ({type(e).__name__}: {e})") from None
    if any(len(c) != 3 for c in track.gate_centers) or len(track.start) != 3:
        raise ValueError(f"track {name!r}: centres and start need 3 coordinates (x, y, z) [m]")
    if any(len(v) != 3 for v in track.arena):
        raise ValueError(f"track {name!r}: arena low / high need 3 coordinates")
    track.validate()
    return track


def load_track_file(path: str | Path) -> Track:
    """Read a user-defined track: ``{"name": ..., "gates": [{"center": [x, y, z], "yaw_deg": d, "width": w,
    "height": h}, ...], "start": [x, y, z], "arena": {"low": [x, y, z], "high": [x, y, z]}, "frame_width": f}``
    (metres, degrees; width / height default 1.5, frame_width 0.3)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read track file {path}: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"track file {path}: expected a JSON object")
    return track_from_json(data, name=Path(path).stem)


def _yaw_quat(yaw_deg: float) -> tuple[float, float, float, float]:
    half = 0.5 * math.radians(yaw_deg)
    return (0.0, 0.0, math.sin(half), math.cos(half))


SPLIT_S = Track(
    name="split_s",
    gate_centers=(
        (-0.9, -1.27, 3.48),
        (9.09, 6.26, 1.08),
        (9.27, -3.46, 1.17),
        (-4.5, -6.14, 3.4),
        (-4.48, -5.94, 1.05),
        (4.45, -0.8, 1.09),
        (-2.65, 6.51, 1.3),
    ),
    gate_yaws_deg=(90.0, 90.0, -54.0, -90.0, 90.0, 178.0, -73.0),
    start=(-5.0, -4.5, 3.6),
)
"""agile_flight's Split-S track; G4 hangs above G5 (the split-S manoeuvre)."""


def circle_track(num_gates: int = 4, radius: float = 3.0, height: float = 2.0) -> Track:
    """Gates evenly spaced on a horizontal circle, passed counter-clockwise; start just before the first gate."""
    centers, yaws = [], []
    for i in range(num_gates):
        a = 2.0 * math.pi * i / num_gates
        centers.append((radius * math.cos(a), radius * math.sin(a), height))
        yaws.append(math.degrees(a) + 90.0)
    start_angle = -0.5 * 2.0 * math.pi / num_gates
    start = (radius * math.cos(start_angle), radius * math.sin(start_angle), height)
    return Track(
        name="circle", gate_centers=tuple(centers), gate_yaws_deg=tuple(yaws), start=start, margin=3.0
    )


TRACKS: dict[str, Track] = {"split_s": SPLIT_S, "circle": circle_track()}


def get_track(name: str) -> Track:
    """A built-in track by name, or the track file at ``name`` (a path ending in .json); unknown names raise a
    one-line ValueError listing the known ones."""
    if name.endswith(".json"):
        return load_track_file(name)
    if name not in TRACKS:
        raise ValueError(
            f"unknown track {name!r}; known tracks: {', '.join(sorted(TRACKS))} or a PATH.json file"
        )
    return TRACKS[name]


@wp.struct
class TrackData:
    """Device copy of a :class:`Track`."""

    centers: wp.array(dtype=wp.vec3)
    rotations: wp.array(dtype=wp.quat)
    half_sizes: wp.array(dtype=wp.vec2)
    """Per gate: half width (gate y) and half height (gate z) of the opening [m]."""
    num_gates: int
    frame_width: float
    bounds_lo: wp.vec3
    bounds_hi: wp.vec3
    start: wp.vec3
    start_yaw: float


def track_to_warp(track: Track, device: str) -> TrackData:
    """The track's gates and arena as a Warp struct on ``device``, for the step kernel."""
    t = TrackData()
    t.centers = wp.array(np.array(track.gate_centers, dtype=np.float32), dtype=wp.vec3, device=device)
    t.rotations = wp.array(
        np.array([_yaw_quat(y) for y in track.gate_yaws_deg], dtype=np.float32), dtype=wp.quat, device=device
    )
    t.half_sizes = wp.array(track.half_sizes(), dtype=wp.vec2, device=device)
    t.num_gates = track.num_gates
    t.frame_width = track.frame_width
    lo, hi = track.bounds()
    t.bounds_lo = wp.vec3(*lo.tolist())
    t.bounds_hi = wp.vec3(*hi.tolist())
    t.start = wp.vec3(*track.start)
    t.start_yaw = track.start_yaw()
    return t
