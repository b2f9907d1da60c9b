"""Rerun recording of training: where the initial-state buffer's states lie and which cluster each belongs to.

Logged on the ``iteration`` timeline every ``every`` iterations (training scalars every iteration):
- ``/scene/...``: the task's static geometry (``env.scene()``: gates as boxes, or a terrain mesh);
- ``/buffer/visited``: positions of (a subsample of) the visited states V;
- ``/buffer/isb``: the selected ISB states, larger, ``class_ids`` = k-means cluster (named by the annotation
  context at ``/``);
- ``/buffer/trajectories``: a few rollout trajectories that began at ISB states, as line strips;
- ``/buffer/bodies/traj<j>``: the task's bodies (``sim.protocol.Bodies``) along the first of them, on the ``step``
  timeline at the snapshot's iteration;
- ``/embedding/{visited,isb,centers}``: the CL embedding (cl) or normalised observation (obs) projected to 2-D by
  PCA on the training device, coloured by cluster;
- ``/metrics/...``: mean reward, validation reward (Overall/Easy/Hard for the quadruped), success rate, lap time,
  ISB start fraction, buffer time.
"""

from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np
import torch

from buffer.isb import InitialStateBuffer
from learn.storage import RolloutStorage
from sim.protocol import Bodies, Scene, supports
from viz.recording import Recording

SCALARS = {
    "train/episode_return": "metrics/train_return",
    "eval/return": "metrics/validation_return",
    "eval/return_easy": "metrics/validation_return_easy",
    "eval/return_hard": "metrics/validation_return_hard",
    "eval/success_rate": "metrics/success_rate",
    "eval/lap_time": "metrics/lap_time",
    "buffer/isb_start_fraction": "metrics/isb_start_fraction",
    "buffer/time_s": "metrics/buffer_time_s",
}


def default_blueprint():
    """The viewer layout of a training recording: the 3D scene beside the embedding's PCA and the curves."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/", contents=["/scene/**", "/buffer/**"], name="scene"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/embedding", name="embedding (PCA)"),
                rrb.TimeSeriesView(origin="/metrics", name="training"),
            ),
            column_shares=[2, 1],
        )
    )


def pca_2d(x: torch.Tensor, *others: torch.Tensor) -> list[torch.Tensor]:
    """Project x (M, E) and ``others`` onto x's first two principal axes (computed on x's device)."""
    mean = x.mean(0, keepdim=True)
    _, _, v = torch.pca_lowrank(x - mean, q=min(2, x.shape[1]), center=False)
    return [(t - mean) @ v for t in (x, *others)]


def cluster_colors(k: int) -> np.ndarray:
    """(k, 3) uint8 colours, one per cluster, evenly spread in hue."""
    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb(i / max(k, 1), 0.8, 0.95)] for i in range(k)],
        dtype=np.uint8,
    )


class TrainingRecorder:
    """Writes the recording; pass ``recorder.on_iteration`` to ``OnPolicyRunner.learn``."""

    def __init__(
        self,
        path: Path,
        env,
        isb: InitialStateBuffer | None,
        storage: RolloutStorage,
        every: int = 10,
        max_points: int = 4000,
        num_trajectories: int = 8,
        seed: int = 0,
        num_bodies: int = 2,
    ):
        self.env, self.isb, self.storage = env, isb, storage
        self.every, self.max_points, self.num_trajectories = every, max_points, num_trajectories
        self.generator = torch.Generator().manual_seed(seed)
        self.rec = Recording(path, "warp-isb-train", blueprint=default_blueprint())
        if supports(env, Scene):
            self.rec.scene(env.scene())
        self.bodies = None
        """The bodies moving along the first ``num_bodies`` ISB trajectories of a snapshot (``viz.bodies``)."""
        if isb is not None and num_bodies > 0 and supports(env, Bodies):
            from viz.bodies import BodyAnimation

            items = [f"traj{j}" for j in range(min(num_bodies, num_trajectories))]
            self.bodies = [
                BodyAnimation(self.rec, env.body_geometry(), [item], "buffer/bodies") for item in items
            ]
        if isb is not None:
            import rerun as rr

            k = isb.cfg.num_clusters
            colors = cluster_colors(k)
            classes = [
                rr.AnnotationInfo(id=i, label=f"cluster {i}", color=tuple(int(c) for c in colors[i]))
                for i in range(k)
            ]
            self.rec.log("/", rr.AnnotationContext(classes), static=True)

    def on_iteration(self, record: dict) -> None:
        it = int(record["iteration"])
        self.rec.set_time("iteration", it)
        for key, entity in SCALARS.items():
            if record.get(key) is not None:
                self.rec.scalar(entity, record[key])
        if self.isb is not None and it % self.every == 0 and self.isb.isb.shape[0] > 0:
            self._log_buffer(it)

    @torch.no_grad()
    def _log_buffer(self, iteration: int) -> None:
        import rerun as rr

        isb, v = self.isb, self.isb.visited
        trajectories = self._isb_trajectories()
        sub = torch.randperm(v.size, generator=self.generator)[: self.max_points].to(v.states.device)
        visited_pos = self.env.positions(v.states[sub]).cpu().numpy()
        isb_pos = self.env.positions(isb.isb).cpu().numpy()
        labels = isb.isb_labels.cpu().numpy()
        self.rec.log("buffer/visited", rr.Points3D(visited_pos, radii=0.03, colors=[160, 160, 160]))
        self.rec.log("buffer/isb", rr.Points3D(isb_pos, radii=0.12, class_ids=labels))
        self.rec.trajectories(
            "buffer/trajectories", [self.env.positions(s).cpu().numpy() for s in trajectories]
        )
        for animation, states in zip(self.bodies or [], trajectories, strict=False):
            animation.reset()
            for pose in self.env.state_body_poses(states).cpu().numpy():
                animation.add_frame(pose[None])
            animation.write(self.env.policy_dt, extra_times={"iteration": iteration})
        if isb.selected_obs is not None and isb.centers is not None:
            feats = isb.features(v.obs[sub])
            sel = isb.features(isb.selected_obs)
            f2, s2, c2 = pca_2d(feats, sel, isb.centers)
            sel_labels = labels[-sel.shape[0] :]
            self.rec.log(
                "embedding/visited", rr.Points2D(f2.cpu().numpy(), radii=0.005, colors=[160, 160, 160])
            )
            self.rec.log("embedding/isb", rr.Points2D(s2.cpu().numpy(), radii=0.02, class_ids=sel_labels))
            self.rec.log(
                "embedding/centers",
                rr.Points2D(c2.cpu().numpy(), radii=0.04, class_ids=np.arange(c2.shape[0])),
            )

    def _isb_trajectories(self) -> list[torch.Tensor]:
        """The captured states (L, state_dim) of up to num_trajectories episodes of the last rollout that began at
        an ISB state."""
        starts, states = self.isb.last_isb_starts, self.storage.states
        if starts is None or states is None:
            return []
        t_idx, e_idx = torch.nonzero(starts, as_tuple=True)
        out = []
        dones = self.storage.dones
        for t0, e in list(zip(t_idx.tolist(), e_idx.tolist(), strict=True))[: self.num_trajectories]:
            after = torch.nonzero(dones[t0:, e]).flatten()
            t1 = t0 + (int(after[0]) + 1 if after.numel() else dones.shape[0] - t0)
            out.append(states[t0:t1, e])
        return out

    def close(self) -> None:
        self.rec.close()
