"""A block of a batched env seen as an env of its own: how several training runs share one simulator.

``EnvSlice(env, start, stop)`` is the ``sim.protocol.VecEnv`` of envs start..stop-1 of ``env`` (views of its
outputs, capture / restore confined to the block) and forwards the optional capabilities ``env`` has. It cannot
step alone: the pack (``learn.pack``) steps the whole env once with every block's actions and does the step's
bookkeeping for all blocks at once; a run's buffer hooks then see their block.
"""

from __future__ import annotations

import functools

import torch

FORWARDED = (
    "reward_term_names",
    "episode_metrics",
    "positions",
    "state_group_names",
    "state_groups",
    "scene",
    "graph_safe_step",
    "warp_device",
    "graph_recording",
)
"""The batched env's optional capabilities that a block forwards unchanged (``EnvSlice.__getattr__``)."""


class SharedRestore:
    """The restores of every block of a batched env within one env step, applied as one restore of the batched env
    (``flush``, by the pack after every run's hooks ran): each block's restore only writes its states and mask
    here (a later restore of an env before the flush wins). Without it every block's restore is a restore of the
    whole batched env (masked to the block), R of them per step for R runs -- for the quadruped each one is a
    masked FK and solver reset over every world."""

    def __init__(self, env):
        self.env = env
        self.states = torch.zeros(env.num_envs, env.state_dim, dtype=torch.float32, device=env.device)
        """[num_envs, state_dim]: the states to restore, in the rows ``mask`` marks."""
        self.mask = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        self.pending = False
        """Whether a block wrote a restore since the last flush (host-side: set and cleared within one step)."""

    def write(self, rows: slice, states: torch.Tensor, mask: torch.Tensor) -> None:
        """Mark the envs ``rows`` where ``mask`` (of the block) holds for a restore to ``states`` (of the block)."""
        block, marked = self.states[rows], self.mask[rows]
        states = states.to(device=block.device, dtype=torch.float32)
        torch.where(mask[:, None].to(block.device), states, block, out=block)
        marked |= mask.to(block.device)
        self.pending = True

    def flush(self, new_episode: bool = True) -> None:
        """Restore the marked envs, then clear the marks; nothing where no block restored."""
        if self.pending:
            self.env.restore(self.states, self.mask, new_episode=new_episode)
            self.mask.zero_()
            self.pending = False


class EnvSlice:
    """Envs start..stop-1 of a batched ``WarpVecEnv``; tensors are views of the batched env's buffers. With
    ``shared`` (a pack's ``SharedRestore`` of the batched env) a restore is written there and applied at the
    pack's next flush; else it goes through a ``SharedRestore`` of the block's own, flushed at once."""

    rolls_out_in_pack = True
    """A block steps only with its batched env: its run's rollout is its pack's (``learn.pack``), one CUDA graph
    there with ``--rollout-graph``, so the run itself records none."""

    def __init__(self, env, start: int, stop: int, shared: SharedRestore | None = None):
        if not 0 <= start < stop <= env.num_envs:
            raise ValueError(f"env block {start}..{stop} does not lie in the env's {env.num_envs} envs")
        if shared is not None and shared.env is not env:
            raise ValueError("an env block's shared restore must belong to its batched env")
        self.base, self.start, self.stop, self.shared = env, start, stop, shared
        self.sl = slice(start, stop)
        self.num_envs = stop - start
        self.num_obs, self.num_actions, self.state_dim = env.num_obs, env.num_actions, env.state_dim
        self.max_episode_length, self.device = env.max_episode_length, env.device
        self.policy_dt = env.policy_dt
        self._own_restore: SharedRestore | None = None  # made at the first restore without ``shared``

    def __getattr__(self, name: str):
        """The batched env's optional capabilities (``sim.protocol``): per-env tensors sliced, methods forwarded;
        an attribute the batched env lacks is missing here too."""
        if name in ("base", "sl", "shared", "_own_restore"):  # not set yet: no recursion
            raise AttributeError(name)
        if name == "reward_terms":
            return self.base.reward_terms[self.sl]
        if name == "nominal_origins":  # the block's rows; missing where the batched env has none
            origins = self.base.nominal_origins
            return lambda: origins()[self.sl]
        if name == "log_metrics":  # the block's own figures
            return functools.partial(self.base.log_metrics, self.sl)
        if name in FORWARDED:
            return getattr(self.base, name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    # --- VecEnv protocol ----------------------------------------------------------------------------------------
    def get_observations(self) -> torch.Tensor:
        return self.base.obs[self.sl]

    def reset(self) -> torch.Tensor:
        raise RuntimeError("an env block cannot reset alone; reset the batched env")

    def step(self, actions: torch.Tensor):
        raise RuntimeError("an env block cannot step alone; the pack steps the batched env (learn.pack)")

    def capture(self, env_ids: torch.Tensor | None = None) -> torch.Tensor:
        if env_ids is None:
            return self.base.capture_range(self.start, self.stop)
        if not isinstance(env_ids, torch.Tensor) or env_ids.dim() != 1:
            raise ValueError("capture: env_ids must be a 1-D tensor of env indices")
        return self.base.capture(env_ids.to(self.device) + self.start)  # the batched env checks the range

    def restore(self, states: torch.Tensor, mask: torch.Tensor, new_episode: bool = False) -> None:
        if states.shape != (self.num_envs, self.state_dim) or mask.shape != (self.num_envs,):
            raise ValueError(
                f"restore: states {tuple(states.shape)} / mask {tuple(mask.shape)} do not match env"
            )
        if mask.dtype != torch.bool:
            raise ValueError(f"restore: mask must be a bool tensor (one entry per env), got {mask.dtype}")
        if self.shared is not None:
            if not new_episode:
                raise ValueError("restore: a pack's env blocks restore new episodes only")
            self.shared.write(self.sl, states, mask)
            return
        if self._own_restore is None:  # batched-env-sized, allocated once; the other blocks stay unmarked
            self._own_restore = SharedRestore(self.base)
        self._own_restore.write(self.sl, states, mask)
        self._own_restore.flush(new_episode)

    # --- exact resume of the block ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The batched env's state dict with every per-env entry cut to this block."""
        n = self.base.num_envs
        return {
            k: (v[self.sl].clone() if v.dim() and v.shape[0] == n else v)
            for k, v in self.base.state_dict().items()
        }

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None:
        """Write this block's saved state into the batched env (the other blocks keep theirs)."""
        full = self.base.state_dict()
        n = self.base.num_envs
        for k, v in d.items():
            if full[k].dim() and full[k].shape[0] == n:
                full[k][self.sl] = v.to(full[k].device)
        self.base.load_state_dict(full)
