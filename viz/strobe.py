"""A still image of a played episode: the bodies drawn at a few instants along one trajectory, over the scene.

A chronophotograph for places a Rerun viewer cannot open (a README, a headless machine, a review): the body shapes
of one env (``sim.protocol.Bodies.body_geometry``) at ``frames`` evenly spaced policy steps, later instants
drawn more opaque, the base path as a line, and the scene around it (the quadruped's terrain mesh cropped to the
path, the drone's gates as box edges). Numpy, torch and matplotlib only (``apps.play --still``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from sim.quat import quat_rotate

CYLINDER_SIDES = 12
SPHERE_RINGS = 6


def shape_mesh(kind: str, size: np.ndarray) -> tuple[np.ndarray, list[list[int]]]:
    """A shape of ``sim.protocol.Bodies`` as polygons in its own frame: (vertices (V, 3) [m], faces as vertex
    index lists). Box: half extents; sphere: radius in size[0]; cylinder: radius, half length along z."""
    if kind == "box":
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)
        faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
        return corners * np.asarray(size, np.float32)[:3], faces
    if kind == "cylinder":
        a = np.linspace(0.0, 2 * np.pi, CYLINDER_SIDES, endpoint=False)
        r, h = float(size[0]), float(size[1])
        ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        vertices = np.concatenate([np.c_[ring, np.full(len(a), -h)], np.c_[ring, np.full(len(a), h)]])
        n = CYLINDER_SIDES
        sides = [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
        return vertices.astype(np.float32), [list(range(n)), list(range(n, 2 * n)), *sides]
    if kind == "sphere":
        r = float(size[0])
        polar = np.linspace(0.0, np.pi, SPHERE_RINGS + 1)
        azimuth = np.linspace(0.0, 2 * np.pi, CYLINDER_SIDES, endpoint=False)
        p, q = np.meshgrid(polar, azimuth, indexing="ij")
        vertices = r * np.stack([np.sin(p) * np.cos(q), np.sin(p) * np.sin(q), np.cos(p)], -1).reshape(-1, 3)
        n = CYLINDER_SIDES
        faces = []
        for i in range(SPHERE_RINGS):
            for j in range(n):
                right = (j + 1) % n
                faces.append([i * n + j, i * n + right, (i + 1) * n + right, (i + 1) * n + j])
        return vertices.astype(np.float32), faces
    raise ValueError(f"unknown shape kind {kind!r}")


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` (V, 3) rotated by the xyzw quaternion ``q`` (4,) (``sim.quat.quat_rotate``)."""
    qt = torch.as_tensor(np.asarray(q, np.float32)).expand(len(v), 4)
    return quat_rotate(qt, torch.as_tensor(np.asarray(v, np.float32))).numpy()


def body_polygons(geometry: dict, poses: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Every shape's faces in the world at one instant: (polygon (n, 3) [m], body index) pairs, for ``poses``
    (B, 7) the bodies' world poses (position, xyzw quaternion)."""
    out = []
    for kind, s in geometry["shapes"].items():
        for body, size, pos, quat in zip(s["body"], s["size"], s["position"], s["quaternion"], strict=True):
            vertices, faces = shape_mesh(kind, size)
            in_body = _rotate(quat, vertices) + np.asarray(pos, np.float32)
            world = _rotate(poses[body, 3:], in_body) + poses[body, :3]
            out.extend((world[f], int(body)) for f in faces)
    return out


def _terrain(ax, mesh: dict, lo: np.ndarray, hi: np.ndarray) -> None:
    """The mesh's triangles whose vertices all lie in the box [lo, hi] in x and y, in their own colours."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v, tri = mesh["vertices"], mesh["triangles"]
    inside = np.all((v[:, :2] >= lo) & (v[:, :2] <= hi), axis=1)
    tri = tri[inside[tri].all(axis=1)]
    if len(tri):
        colours = mesh["colors"][tri[:, 0]] / 255.0
        ax.add_collection3d(Poly3DCollection(v[tri], facecolors=colours, edgecolors="none", alpha=0.55))


def _gates(ax, boxes: dict) -> None:
    """The scene's boxes as edges (the drone's gates)."""
    for c, h, q in zip(boxes["centers"], boxes["half_sizes"], boxes["quaternions"], strict=True):
        corners, faces = shape_mesh("box", h)
        world = _rotate(q, corners) + c
        for f in faces:
            loop = world[f + f[:1]]
            ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color="#444444", lw=0.6)


def write_strobe(
    path: Path,
    geometry: dict,
    poses: np.ndarray,
    scene: dict | None = None,
    frames: int = 10,
    title: str = "",
) -> Path:
    """Draw one env's episode: ``poses`` (T, B, 7) its bodies' world poses at every policy step (body 0 is the
    base, whose path is drawn), the bodies at ``frames`` evenly spaced steps, on ``scene`` (``Scene.scene``'s
    ``mesh`` and/or ``boxes``); written as a PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from viz.bodies import BODY_COLOURS

    poses = np.asarray(poses, np.float32)
    if poses.ndim != 3 or poses.shape[-1] != 7 or len(poses) == 0:
        raise ValueError(f"poses must be (T, B, 7) with T >= 1, got {poses.shape}")
    base = poses[:, 0, :3]
    lo, hi = base.min(0) - 0.8, base.max(0) + 0.8
    lo[2], hi[2] = base[:, 2].min() - 0.8, base[:, 2].max() + 0.4  # the feet and the ground below the base
    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(projection="3d")
    if scene and "mesh" in scene:
        _terrain(ax, scene["mesh"], lo[:2], hi[:2])
    if scene and "boxes" in scene:
        _gates(ax, scene["boxes"])
    ax.plot(base[:, 0], base[:, 1], base[:, 2], color="black", lw=1.0)
    shown = np.unique(np.linspace(0, len(poses) - 1, max(frames, 1)).round().astype(int))
    for n, t in enumerate(shown):
        polygons = body_polygons(geometry, poses[t])
        colours = [np.array(BODY_COLOURS[b % len(BODY_COLOURS)]) / 255.0 for _, b in polygons]
        alpha = 0.35 + 0.65 * (n + 1) / len(shown)
        ax.add_collection3d(
            Poly3DCollection([p for p, _ in polygons], facecolors=colours, edgecolors="none", alpha=alpha)
        )
    span = np.maximum(hi - lo, (1.5, 1.5, 1.0))  # the axes to scale, a short path still framed
    middle = (hi + lo) / 2
    for set_lim, m, half in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), middle, span / 2, strict=True):
        set_lim(m - half, m + half)
    ax.set_box_aspect(tuple(span))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.locator_params(axis="z", nbins=3)
    travel = base[-1, :2] - base[0, :2]
    ax.view_init(elev=20, azim=float(np.degrees(np.arctan2(travel[1], travel[0]))) - 75)  # from the side
    ax.set_title(title or f"{len(shown)} instants of {len(poses)} policy steps")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path
