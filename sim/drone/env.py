"""Batched quadrotor racing env: Warp state, torch views, the ``VecEnv`` protocol of ``sim.protocol``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np
import torch
import warp as wp

from sim.checks import non_negative, positive, require
from sim.drone import kernels as K
from sim.drone.quadrotor import QuadrotorParams
from sim.drone.tracks import Track, get_track, track_to_warp
from sim.env_base import WarpVecEnv
from sim.quat import quat_rotate
from sim.state_io import gather_rows, restore_inputs, scatter_rows_masked


@dataclass(kw_only=True)
class DroneEnvConfig:
    """Task settings of drone racing; reward terms follow Swift (Kaufmann et al. 2023) / Xing et al. 2024."""

    episode_length_s: float = 20.0
    """Time limit of an episode [s]; reaching it is a time-out (bootstrapped), not a termination."""
    laps: int = 1
    """Laps after which the episode ends successfully."""
    w_progress: float = 1.0
    """Reward per metre of progress towards the next gate centre (d_{t-1} - d_t)."""
    w_gate: float = 5.0
    """Bonus for passing the next gate."""
    w_rate: float = 5e-4
    """Penalty on |omega|^2 [(rad/s)^-2] per step."""
    w_action_rate: float = 1e-4
    """Penalty on |a_t - a_{t-1}|^2 per step."""
    crash_penalty: float = 5.0
    """Penalty for hitting the ground, a gate frame or the arena bounds (ends the episode)."""
    start_pos_noise: float = 0.2
    """Half-width of the uniform start-position noise per axis [m]."""
    start_yaw_noise: float = 0.2
    """Half-width of the uniform start-yaw noise [rad]."""
    start_vel_noise: float = 0.1
    """Half-width of the uniform start-velocity noise per axis [m/s]."""
    actions: Literal["tanh", "clip"] = "tanh"
    """How the policy's actions map into [-1, 1]^4: through tanh, as agile_flight's PPO sends them to Flightmare
    (``use_tanh_act``), or clipped."""
    quad: QuadrotorParams = field(default_factory=QuadrotorParams)

    SAVED_BEFORE: ClassVar[dict[str, str]] = {"actions": "clip"}
    """Values of fields that configs saved before them lack (``learn.config.from_dict``): actions were clipped."""

    def validate(self) -> None:
        positive(self, "episode_length_s", prefix="env.")
        require("env.actions", self.actions, self.actions in ("tanh", "clip"), "'tanh' or 'clip'")
        require("env.laps", self.laps, isinstance(self.laps, int) and self.laps >= 1, "an integer >= 1")
        non_negative(self, "w_progress", "w_gate", "w_rate", "w_action_rate", "crash_penalty", prefix="env.")
        non_negative(self, "start_pos_noise", "start_yaw_noise", "start_vel_noise", prefix="env.")
        self.quad.validate(prefix="env.quad.")


class DroneRacingEnv(WarpVecEnv):
    """``num_envs`` quadrotors racing one track; every buffer is allocated once and viewed by torch zero-copy.

    Tensors as in ``WarpVecEnv``: ``obs`` (N, 18), ``actions`` (N, 4) normalised collective thrust and body rates;
    ``outcome`` codes 1 crash, 2 time-out, 3 lap completed, 4 non-finite state detected and reset; ``states``
    (N, state_dim) the flat state rows.
    """

    num_obs = K.NUM_OBS
    num_actions = 4
    state_dim = K.STATE_DIM
    graph_safe_step = True
    """``step`` is an action copy and one kernel, no host work: a CUDA graph may record many steps."""

    def __init__(
        self,
        cfg: DroneEnvConfig,
        num_envs: int,
        track: str | Track = "split_s",
        device: str = "cpu",
        seed: int | tuple[int, ...] = 0,
    ):
        cfg.validate()
        self.cfg = cfg
        self.track: Track = track if isinstance(track, Track) else get_track(track)
        self.track.validate()
        self._init_device(num_envs, device, cfg.episode_length_s, cfg.quad.policy_dt)
        self._model = cfg.quad.to_warp()
        self._track = track_to_warp(self.track, self.device)
        self._task = self._make_task(cfg)
        with wp.ScopedDevice(self._wp_device):
            self._rows = wp.zeros((num_envs, K.STATE_DIM), dtype=wp.float32)
            actions = wp.zeros(num_envs, dtype=wp.vec4)
        self._allocate_outputs(self._seed_rng(seed), actions)
        self.states = wp.to_torch(self._rows)
        self.reset()

    def _make_task(self, cfg: DroneEnvConfig) -> K.RaceTask:
        t = K.RaceTask()
        t.w_progress, t.w_gate, t.w_rate = cfg.w_progress, cfg.w_gate, cfg.w_rate
        t.w_action_rate, t.crash_penalty = cfg.w_action_rate, cfg.crash_penalty
        t.max_steps, t.laps = self.max_episode_length, cfg.laps
        t.start_pos_noise, t.start_yaw_noise = cfg.start_pos_noise, cfg.start_yaw_noise
        t.start_vel_noise = cfg.start_vel_noise
        t.hover_motor = cfg.quad.hover_motor_speed()
        t.hover_action = wp.vec4(*cfg.quad.hover_action().tolist())
        t.tanh_actions = int(cfg.actions == "tanh")
        return t

    def _seed_rng(self, seed: int | tuple[int, ...]) -> np.ndarray:
        """Per-env RNG seeds, per block of envs (``WarpVecEnv._seed_blocks``)."""
        seeds, block = self._seed_blocks(seed)
        return np.concatenate(
            [np.random.default_rng(s).integers(1, 2**32 - 1, size=block, dtype=np.uint32) for s in seeds]
        )

    def _launch_envs(self, kernel, inputs: list) -> None:
        """One thread per env."""
        self._launch(kernel, self.num_envs, inputs)

    # --- VecEnv protocol -------------------------------------------------------------------------------------
    def reset(self) -> torch.Tensor:
        self._launch_envs(
            K.drone_reset_kernel, [self._track, self._task, self._all, self._rows, self._rng, self._obs]
        )
        return self._clear_outputs()

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        self.actions.copy_(actions)
        self.step_kernel()
        return self._step_result()

    def step_kernel(self) -> None:
        """Launch the fused step with the actions already in the action buffer (graph-capturable)."""
        # the model, track and task; the actions; the states and RNG it advances in place; then what it writes
        inputs = [self._model, self._track, self._task, self._actions, self._rows, self._rng]
        outputs = [self._obs, self._reward, self._done, self._time_out, self._outcome, self._episode_steps]
        self._launch_envs(K.drone_step_kernel, inputs + outputs)

    def capture(self, env_ids: torch.Tensor | None = None) -> torch.Tensor:
        if env_ids is None:
            return self.states.clone()
        return self._gather(self._capture_ids(env_ids))

    def capture_range(self, start: int, stop: int) -> torch.Tensor:
        return self.states[start:stop].clone()

    def _gather(self, ids: torch.Tensor) -> torch.Tensor:
        out = torch.empty((ids.shape[0], self.state_dim), dtype=torch.float32, device=self.device)
        gather_rows(self._rows, wp.from_torch(ids), wp.from_torch(out))
        return out

    def restore(self, states: torch.Tensor, mask: torch.Tensor, new_episode: bool = False) -> None:
        src, m = restore_inputs(states, mask, self)
        scatter_rows_masked(src, m, self._rows)
        if new_episode:
            self._launch_envs(K.drone_begin_episode_kernel, [m, self._rows])
        self._launch_envs(K.drone_observe_kernel, [self._track, m, self._rows, self._obs])

    def hover_policy_action(self) -> torch.Tensor:
        """(4,) the action a policy sends for hover thrust and zero body rates: the quadrotor's hover action, through
        atanh when the env passes actions through tanh."""
        hover = torch.tensor(self.cfg.quad.hover_action(), dtype=torch.float32, device=self.device)
        return torch.atanh(hover) if self.cfg.actions == "tanh" else hover

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Everything that determines the env's future: state rows and per-env RNG states (for exact resume)."""
        return {"rows": self.states.clone(), "rng": self.rng_state()}

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        self.states.copy_(d["rows"].to(self.device))
        self.load_rng_state(d["rng"])
        self._launch_envs(K.drone_observe_kernel, [self._track, self._all, self._rows, self._obs])

    # --- task metrics -------------------------------------------------------------------------------------------
    def episode_metrics(self, outcome: torch.Tensor, steps: torch.Tensor) -> dict[str, torch.Tensor]:
        """Success flag, lap time [s] and non-finite resets for episodes with the given outcome codes / lengths."""
        success = outcome == K.OUTCOME_LAP
        return {
            "success": success,
            "lap_time": steps.to(torch.float32) * self.policy_dt,
            "nonfinite": outcome == K.OUTCOME_NONFINITE,
        }

    def scene(self) -> dict:
        """Static geometry for visualisation: the gates as boxes (centres [m], half sizes [m], xyzw rotations)."""
        t = self.track
        outer = t.half_sizes() + t.frame_width  # (G, 2)
        yaw = np.radians(np.array(t.gate_yaws_deg))
        quats = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
        return {
            "boxes": {
                "centers": np.array(t.gate_centers, dtype=np.float32),
                "half_sizes": np.concatenate([np.full((t.num_gates, 1), 0.05), outer], axis=1).astype(
                    np.float32
                ),
                "quaternions": quats.astype(np.float32),
                "labels": [f"G{i + 1}" for i in range(t.num_gates)],
            },
            "start": np.array(t.start, dtype=np.float32),
        }

    # --- recordings (sim.protocol.Bodies) --------------------------------------------------------------------------
    THRUST_ARROW_M_PER_N = 0.05
    """Length of a rotor's thrust arrow per newton (hover: ~9 cm)."""

    def body_geometry(self) -> dict:
        """The quadrotor as one body: a flat box for the frame and a disc (cylinder) per rotor at the arms' ends."""
        q = self.cfg.quad
        rotors = np.stack([q.arm_x, q.arm_y, np.full(4, 0.02)], axis=1).astype(np.float32)
        no_turn = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (4, 1))
        return {
            "names": ["body"],
            "shapes": {
                "box": {
                    "body": np.zeros(1, np.int64),
                    "size": np.array([[0.06, 0.06, 0.015]], np.float32),
                    "position": np.zeros((1, 3), np.float32),
                    "quaternion": no_turn[:1],
                },
                "cylinder": {
                    "body": np.zeros(4, np.int64),
                    "size": np.tile(np.array([0.05, 0.004, 0.0], np.float32), (4, 1)),
                    "position": rotors,
                    "quaternion": no_turn,
                },
            },
        }

    def body_poses(self) -> torch.Tensor:
        """(N, 1, 7) the body's world pose: position [m], attitude xyzw (body -> world)."""
        return self.state_body_poses(self.states)

    def state_body_poses(self, states: torch.Tensor) -> torch.Tensor:
        """(M, 1, 7) the body pose of captured states (M, state_dim): their position and attitude."""
        return states[:, None, K.POS : K.QUAT + 4]

    def body_markers(self) -> dict:
        """Each rotor's thrust as an arrow along the body's z axis from the rotor (``THRUST_ARROW_M_PER_N``)."""
        q = self.cfg.quad
        pose = self.body_poses()[:, 0]
        arms = torch.tensor(
            np.stack([q.arm_x, q.arm_y, np.zeros(4)], axis=1), dtype=pose.dtype, device=pose.device
        )
        quat = pose[:, None, 3:].expand(-1, 4, -1)
        origins = pose[:, None, :3] + quat_rotate(quat, arms.expand(pose.shape[0], -1, -1))
        thrust = q.thrust_coef * self.states[:, K.MOTORS : K.MOTORS + 4] ** 2  # [N]
        up = quat_rotate(quat, torch.tensor([0.0, 0.0, 1.0], device=pose.device).expand_as(origins))
        return {
            "arrows": {"thrust": (origins, up * (self.THRUST_ARROW_M_PER_N * thrust)[..., None])},
            "points": {},
        }

    def positions(self, states: torch.Tensor) -> torch.Tensor:
        """World positions [m] of captured states (M, state_dim) -> (M, 3): where a state lies on the track."""
        return states[:, K.POS : K.POS + 3]
