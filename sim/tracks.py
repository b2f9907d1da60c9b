"""Race tracks: gates as (centre, yaw, opening), the start pose and the arena bounds.

A gate's local frame has x along its normal (the passing direction, yaw about world z), y lateral and z up. A gate
is passed when the drone's path crosses its plane from local x < 0 to x >= 0 inside the square opening. The frame
around the opening is ``frame_width`` wide on each side; crossing the plane through the frame is a crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    """Side of the square opening [m]."""
    frame_width: float = 0.3
    """Width of the gate frame around the opening [m]."""
    margin: float = 4.0
    """Arena bounds: the box around gates and start, grown by this margin [m] (z from 0 up)."""

    def __post_init__(self) -> None:
        if len(self.gate_centers) != len(self.gate_yaws_deg) or len(self.gate_centers) < 2:
            raise ValueError(f"track {self.name!r}: need >= 2 gates with one yaw each")

    @property
    def num_gates(self) -> int:
        return len(self.gate_centers)

    def start_yaw(self) -> float:
        """Yaw [rad] that points the drone from the start towards the first gate."""
        d = np.subtract(self.gate_centers[0], self.start)
        return math.atan2(d[1], d[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = np.array([*self.gate_centers, self.start])
        lo = pts.min(axis=0) - self.margin
        hi = pts.max(axis=0) + self.margin
        lo[2] = 0.0
        return lo, hi

    def corners_local(self) -> np.ndarray:
        """The four opening corners in the gate frame, shape (4, 3) [m]: (+y+z, -y+z, -y-z, +y-z)."""
        h = 0.5 * self.opening
        return np.array([[0.0, h, h], [0.0, -h, h], [0.0, -h, -h], [0.0, h, -h]], dtype=np.float32)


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
    return Track(name="circle", gate_centers=tuple(centers), gate_yaws_deg=tuple(yaws), start=start, margin=3.0)


TRACKS: dict[str, Track] = {"split_s": SPLIT_S, "circle": circle_track()}


def get_track(name: str) -> Track:
    """Look up a track by name; unknown names raise a one-line ValueError listing the known ones."""
    if name not in TRACKS:
        raise ValueError(f"unknown track {name!r}; known tracks: {', '.join(sorted(TRACKS))}")
    return TRACKS[name]


@wp.struct
class TrackData:
    """Device copy of a :class:`Track`."""

    centers: wp.array(dtype=wp.vec3)
    rotations: wp.array(dtype=wp.quat)
    num_gates: int
    half_opening: float
    frame_width: float
    bounds_lo: wp.vec3
    bounds_hi: wp.vec3
    start: wp.vec3
    start_yaw: float


def track_to_warp(track: Track, device: str) -> TrackData:
    t = TrackData()
    t.centers = wp.array(np.array(track.gate_centers, dtype=np.float32), dtype=wp.vec3, device=device)
    t.rotations = wp.array(
        np.array([_yaw_quat(y) for y in track.gate_yaws_deg], dtype=np.float32), dtype=wp.quat, device=device
    )
    t.num_gates = track.num_gates
    t.half_opening = 0.5 * track.opening
    t.frame_width = track.frame_width
    lo, hi = track.bounds()
    t.bounds_lo = wp.vec3(*lo.tolist())
    t.bounds_hi = wp.vec3(*hi.tolist())
    t.start = wp.vec3(*track.start)
    t.start_yaw = track.start_yaw()
    return t
