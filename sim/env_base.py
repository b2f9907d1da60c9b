"""What every Warp task env shares: the device and its stream, the step outputs and their torch views, the
per-env RNG, the reset tail and the step result of ``sim.protocol.VecEnv``.

A task derives from ``WarpVecEnv``, calls ``_init_device`` first and ``_allocate_outputs`` once it has drawn its
per-env RNG seeds, and implements ``reset`` / ``step`` / ``capture`` / ``restore`` with its own kernels.

Stream policy (one for all tasks): on CUDA, torch is switched to the Warp device's stream, so torch ops, Warp
launches and the solvers' internal launches are ordered on one stream and a CUDA graph captures all of them.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
import warp as wp

from sim.protocol import resolve_device
from sim.state_io import capture_ids


class WarpVecEnv:
    """Base of the batched Warp envs; tensors are torch views of Warp memory, shapes [env, ...]:
    ``obs`` (N, num_obs) float32; ``rewards`` (N,) float32; ``dones`` / ``time_outs`` (N,) bool; ``outcome`` (N,)
    int32 (0 while running, else the task's end code) and ``episode_steps`` (N,) int32 of the episodes that ended
    at the last step; ``actions`` (N, num_actions) float32, the action buffer the step kernels read."""

    num_obs: int
    num_actions: int
    state_dim: int

    def _init_device(self, num_envs: int, device: str, episode_length_s: float, policy_dt: float) -> None:
        """Check the env count, resolve the device, apply the stream policy; set the time limit in steps."""
        if not isinstance(num_envs, int) or num_envs <= 0:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = num_envs
        self.device = resolve_device(device)
        self._wp_device = wp.get_device(self.device)
        if self.is_cuda:
            torch.cuda.set_stream(wp.stream_to_torch(self._wp_device.stream))
        self.policy_dt = policy_dt
        self.max_episode_length = int(math.ceil(episode_length_s / policy_dt))

    def _allocate_outputs(self, rng_seeds: np.ndarray, actions: wp.array) -> None:
        """The step outputs, the all-envs mask and the per-env RNG states (uint32 seeds, one per env), on the env's
        device; ``actions`` is the task's action array (any Warp dtype of num_actions floats per env)."""
        n = self.num_envs
        with wp.ScopedDevice(self._wp_device):
            self._rng = wp.array(rng_seeds.astype(np.uint32), dtype=wp.uint32)
            self._obs = wp.zeros((n, self.num_obs), dtype=wp.float32)
            self._reward = wp.zeros(n, dtype=wp.float32)
            self._done = wp.zeros(n, dtype=wp.bool)
            self._time_out = wp.zeros(n, dtype=wp.bool)
            self._outcome = wp.zeros(n, dtype=wp.int32)
            self._episode_steps = wp.zeros(n, dtype=wp.int32)
            self._all = wp.ones(n, dtype=wp.bool)
        self._actions = actions
        self.obs, self.rewards = wp.to_torch(self._obs), wp.to_torch(self._reward)
        self.dones, self.time_outs = wp.to_torch(self._done), wp.to_torch(self._time_out)
        self.outcome, self.episode_steps = wp.to_torch(self._outcome), wp.to_torch(self._episode_steps)
        self.actions = wp.to_torch(actions).view(n, self.num_actions)

    def _seed_blocks(self, seed: int | tuple[int, ...]) -> tuple[tuple[int, ...], int]:
        """``seed`` as R seeds and the size of R equal blocks of envs: block k is drawn like an env of num_envs / R
        envs with seed k (the runs of ``learn.pack`` share one batched env); one seed is one block."""
        seeds = seed if isinstance(seed, tuple) else (seed,)
        if self.num_envs % len(seeds):
            raise ValueError(f"num_envs {self.num_envs} is not a multiple of the {len(seeds)} seeds")
        return seeds, self.num_envs // len(seeds)

    @property
    def is_cuda(self) -> bool:
        return self._wp_device.is_cuda

    @property
    def warp_device(self) -> wp.context.Device:
        """The Warp device every array of the env lives on (its stream is the one torch uses)."""
        return self._wp_device

    def _launch(self, kernel, dim: int | tuple[int, ...], inputs: list) -> None:
        """One launch of ``kernel`` over ``dim`` threads on the env's device (and so on its stream)."""
        wp.launch(kernel, dim=dim, inputs=inputs, device=self._wp_device)

    def _clear_outputs(self) -> torch.Tensor:
        """The tail of ``reset``: no env is done, timed out or ending; returns the observations."""
        self.dones.zero_()
        self.time_outs.zero_()
        self.outcome.zero_()
        return self.obs

    def _step_result(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """``step``'s return value from the output buffers the step kernels just wrote."""
        extras = {
            "time_outs": self.time_outs,
            "episode": {"outcome": self.outcome, "steps": self.episode_steps},
        }
        return self.obs, self.rewards, self.dones, extras

    def _capture_ids(self, env_ids: torch.Tensor | None) -> torch.Tensor:
        """``capture``'s env ids as int32 on the env's device: every env when None (valid by construction, no host
        check: the rollout's hot path), else checked by ``sim.state_io.capture_ids``."""
        if env_ids is None:
            return torch.arange(self.num_envs, dtype=torch.int32, device=self.device)
        return capture_ids(env_ids, self)

    def get_observations(self) -> torch.Tensor:
        return self.obs

    def graph_recording(self) -> contextlib.AbstractContextManager:
        """Entered while a caller records steps into its own CUDA graph (``learn.captured_rollout``); a task whose
        solvers record differently then overrides it (the quadruped)."""
        return contextlib.nullcontext()

    def capture_range(self, start: int, stop: int) -> torch.Tensor:
        """``capture`` of the envs start..stop-1 (a block of a batched env, ``sim.env_slice``), without the
        host-side id check (the range is checked once by the caller)."""
        return self._gather(torch.arange(start, stop, dtype=torch.int32, device=self.device))

    def _gather(self, ids: torch.Tensor) -> torch.Tensor:
        """(len(ids), state_dim) state rows of the (valid, int32) env ids."""
        raise NotImplementedError

    def rng_state(self) -> torch.Tensor:
        """The per-env RNG states (N,) as int64 on the CPU (uint32 values), for ``state_dict``."""
        return torch.from_numpy(self._rng.numpy().astype(np.int64))

    def load_rng_state(self, rng: torch.Tensor) -> None:
        self._rng.assign(rng.cpu().numpy().astype(np.uint32))
