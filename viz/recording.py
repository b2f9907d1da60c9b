"""Rerun recordings (rerun-sdk): the task's static scene, trajectories and buffer states, written to an .rrd file.

Every call goes through an explicit ``rr.RecordingStream`` (no global state), and a failure to write is reported
once and then ignored, so that a recording never stops training.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class Recording:
    """An .rrd file being written; methods are no-ops after the first failure (reported once on stdout)."""

    def __init__(self, path: Path, application_id: str = "warp-isb", blueprint=None):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.failed = False
        self.rec = rr.RecordingStream(application_id, recording_id=self.path.stem)
        self._guard(self._open, blueprint)
        self.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _open(self, blueprint) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(self.path, default_blueprint=blueprint)

    def _guard(self, fn, *args, **kwargs) -> None:
        if self.failed:
            return
        try:
            fn(*args, **kwargs)
        except Exception as e:
            self.failed = True
            print(
                f"warning: rerun recording {self.path} failed ({type(e).__name__}: {e}); continuing without it"
            )

    def set_time(self, timeline: str, value: int) -> None:
        self._guard(self.rec.set_time, timeline, sequence=int(value))

    def log(self, entity: str, archetype, static: bool = False) -> None:
        self._guard(self.rec.log, entity, archetype, static=static)

    def scene(self, scene: dict) -> None:
        """Static scene of a task: ``boxes`` (gates) and/or ``mesh`` (terrain), as ``env.scene()`` returns it."""
        rr = self.rr
        if "boxes" in scene:
            b = scene["boxes"]
            gates = rr.Boxes3D(
                centers=b["centers"],
                half_sizes=b["half_sizes"],
                quaternions=b["quaternions"],
                labels=b["labels"],
                fill_mode=rr.components.FillMode.MajorWireframe,
            )
            self.log("scene/gates", gates, static=True)
        if "mesh" in scene:
            m = scene["mesh"]
            terrain = rr.Mesh3D(
                vertex_positions=m["vertices"], triangle_indices=m["triangles"], vertex_colors=m.get("colors")
            )
            self.log("scene/terrain", terrain, static=True)
        if "start" in scene:
            self.log("scene/start", rr.Points3D(np.asarray(scene["start"])[None], radii=0.15), static=True)

    def trajectories(self, entity: str, strips: list[np.ndarray]) -> None:
        """Line strips, one (L_i, 3) array of positions [m] per trajectory."""
        self.log(
            entity, self.rr.LineStrips3D([np.asarray(s, dtype=np.float32) for s in strips if len(s) > 1])
        )

    def send_columns(self, entity: str, indexes, columns) -> None:
        """Many time points of an entity at once (``rr.RecordingStream.send_columns``)."""
        self._guard(self.rec.send_columns, entity, indexes=indexes, columns=columns)

    def scalar(self, entity: str, value: float) -> None:
        if value is not None and np.isfinite(value):
            self.log(entity, self.rr.Scalars(float(value)))

    def close(self) -> None:
        if not self.failed:
            try:
                self.rec.flush()
                self.rec.disconnect()
            except Exception:
                pass
