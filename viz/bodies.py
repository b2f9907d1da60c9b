"""Animated rigid bodies in a Rerun recording: the robots' or drones' shapes moving at every policy step.

An env with the ``sim.protocol.Bodies`` capability gives its bodies' shapes once and their world poses and markers
(feet in contact, the velocity command, rotor thrusts) at every step, or the poses of captured states (training
trajectories). ``BodyAnimation`` logs each shape static in its body's frame (``bodies/env<k>/<body>``), gathers the
poses frame by frame on the host, and writes every body's transforms as one column on the ``step`` and ``time``
timelines (one ``send_columns`` per body, not one log call per step). Newton's ``ViewerRerun`` logs a Newton model
the same way, but it writes through Rerun's global recording and starts a gRPC server and a web viewer (or spawns a
native one) unless it is given an address: our recordings are explicit streams written to files on headless
machines, beside other streams, and the drone has no Newton model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BODY_COLOURS = [(90, 110, 140), (200, 120, 60), (120, 160, 90), (160, 90, 150)]
MARKER_COLOURS = {True: (230, 40, 40), False: (120, 120, 120)}


class BodyAnimation:
    """Frames of animated bodies written to ``rec`` (a ``viz.recording.Recording``): one item per animated env or
    trajectory, named by ``items`` under ``root`` (``root/<item>/<body>``), with the shapes of ``geometry``
    (``Bodies.body_geometry``), logged static once. With ``rec`` None the frames are only gathered (``poses``:
    what ``viz.strobe`` draws) and ``write`` is not called."""

    def __init__(self, rec, geometry: dict, items: Sequence[str], root: str = "bodies"):
        self.rec, self.geometry, self.items, self.root = rec, geometry, list(items), root
        self.poses: list[np.ndarray] = []  # per frame (items, B, 7)
        self.markers: list[dict] = []
        self._log_shapes()

    @classmethod
    def of_envs(cls, rec, env, envs: Sequence[int], root: str = "bodies") -> BodyAnimation:
        """Envs ``envs`` of ``env`` (a ``sim.protocol.Bodies``) as items ``env<k>`` (``capture`` adds their frames)."""
        return cls(rec, env.body_geometry(), [f"env{e}" for e in envs], root)

    def entity(self, item: str, body: str) -> str:
        return f"{self.root}/{item}/{body}"

    def _log_shapes(self) -> None:
        """Each body's shapes, static, in the body's frame (its transform comes with the frames)."""
        if self.rec is None:
            return
        rr, names = self.rec.rr, self.geometry["names"]
        for item in self.items:
            for kind, s in self.geometry["shapes"].items():
                for b, name in enumerate(names):
                    sel = np.asarray(s["body"]) == b
                    if not sel.any():
                        continue
                    size, pos, quat = (
                        np.asarray(s[k], np.float32)[sel] for k in ("size", "position", "quaternion")
                    )
                    colour = BODY_COLOURS[b % len(BODY_COLOURS)]
                    self.rec.log(
                        f"{self.entity(item, name)}/{kind}",
                        _shapes(rr, kind, size, pos, quat, colour),
                        static=True,
                    )

    def reset(self) -> None:
        """Drop the frames written (a new snapshot follows)."""
        self.poses, self.markers = [], []

    def add_frame(self, poses: np.ndarray, markers: dict | None = None) -> None:
        """One frame: ``poses`` (items, B, 7) world poses; ``markers`` as ``Bodies.body_markers`` gives them, cut
        to the items (numpy), or None."""
        self.poses.append(np.asarray(poses, np.float32))
        self.markers.append(markers or {"arrows": {}, "points": {}})

    def capture(self, env, ids: Sequence[int]) -> None:
        """The current step of envs ``ids`` of ``env`` (the items of ``of_envs``): their poses and markers (one
        device-to-host copy each)."""
        ids = list(ids)
        m = env.body_markers()
        self.add_frame(
            env.body_poses()[ids].detach().cpu().numpy(),
            {
                "arrows": {
                    k: (o[ids].cpu().numpy(), v[ids].cpu().numpy())
                    for k, (o, v) in m.get("arrows", {}).items()
                },
                "points": {
                    k: (p[ids].cpu().numpy(), a[ids].cpu().numpy())
                    for k, (p, a) in m.get("points", {}).items()
                },
            },
        )

    def write(self, policy_dt: float, first_step: int = 0, extra_times: dict[str, int] | None = None) -> None:
        """Every frame: body transforms and markers at steps ``first_step``, ``first_step + 1``, ... on the ``step``
        timeline and at ``step * policy_dt`` seconds on ``time`` (``extra_times``: more sequence timelines held at
        one value, e.g. the training iteration)."""
        if not self.poses:
            return
        rr = self.rec.rr
        steps = np.arange(first_step, first_step + len(self.poses))
        indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=steps * policy_dt)]
        for name, value in (extra_times or {}).items():
            indexes.append(rr.TimeColumn(name, sequence=np.full(len(steps), value)))
        poses = np.stack(self.poses)  # (T, items, B, 7)
        for k, item in enumerate(self.items):
            for b, name in enumerate(self.geometry["names"]):
                columns = rr.Transform3D.columns(
                    translation=poses[:, k, b, :3], quaternion=poses[:, k, b, 3:]
                )
                self.rec.send_columns(self.entity(item, name), indexes, columns)
            self._write_markers(k, item, indexes)

    def _write_markers(self, k: int, item: str, indexes) -> None:
        rr, frames = self.rec.rr, self.markers
        for name in frames[0]["arrows"]:
            origins = np.concatenate([f["arrows"][name][0][k] for f in frames])
            vectors = np.concatenate([f["arrows"][name][1][k] for f in frames])
            lengths = [len(f["arrows"][name][0][k]) for f in frames]
            columns = rr.Arrows3D.columns(origins=origins, vectors=vectors).partition(lengths)
            self.rec.send_columns(f"{self.root}/{item}/markers/{name}", indexes, columns)
        for name in frames[0]["points"]:
            positions = np.concatenate([f["points"][name][0][k] for f in frames])
            active = np.concatenate([f["points"][name][1][k] for f in frames])
            colours = np.array([MARKER_COLOURS[bool(a)] for a in active], np.uint8)
            lengths = [len(f["points"][name][0][k]) for f in frames]
            columns = rr.Points3D.columns(
                positions=positions, colors=colours, radii=np.full(len(active), 0.03)
            )
            self.rec.send_columns(f"{self.root}/{item}/markers/{name}", indexes, columns.partition(lengths))


def _shapes(rr, kind: str, size: np.ndarray, pos: np.ndarray, quat: np.ndarray, colour):
    """Rerun primitives for shapes of one kind in their body's frame (``sim.protocol.Bodies`` sizes)."""
    quats = [rr.Quaternion(xyzw=q) for q in quat]
    colours = [colour] * len(size)
    if kind == "box":
        return rr.Boxes3D(
            centers=pos,
            half_sizes=size,
            quaternions=quats,
            colors=colours,
            fill_mode=rr.components.FillMode.Solid,
        )
    if kind == "sphere":
        return rr.Ellipsoids3D(
            centers=pos,
            half_sizes=np.repeat(size[:, :1], 3, axis=1),
            colors=colours,
            fill_mode=rr.components.FillMode.Solid,
        )
    if kind == "cylinder":
        return rr.Cylinders3D(
            lengths=2 * size[:, 1],
            radii=size[:, 0],
            centers=pos,
            quaternions=quats,
            colors=colours,
            fill_mode=rr.components.FillMode.Solid,
        )
    raise ValueError(f"unknown shape kind {kind!r}")
