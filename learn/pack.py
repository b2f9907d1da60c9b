"""Several training runs in one process on one batched env: design (b) of the grid issue.

Each run keeps everything a run alone has -- its policy, optimiser, normaliser, buffer hooks, generators, metrics,
run directory, checkpoints and resume -- and sees its own block of the batched env (``sim.env_slice.EnvSlice``).
Per rollout step the pack asks every run for its actions, steps the batched env once with all of them, and hands
every run its block of the result; then every run updates on its own. The global torch RNG (action sampling,
anything else a run draws from it) is swapped per run, so a run in a pack produces the same numbers as the run
alone with the same seed, as long as its block of the batched env behaves like the env alone (the task seeds every
block like an env of its own: ``DroneRacingEnv(seed=(s0, s1, ...))``, ``QuadrupedEnv(seed=(s0, s1, ...))``;
for the quadruped the per-world physics of a bigger Newton model is the same, tested on the CPU).
"""

from __future__ import annotations

import contextlib
import itertools
import time

import torch
from tqdm import tqdm

from learn.runner import OnPolicyRunner
from sim.env_slice import EnvSlice


class TorchRng:
    """One run's global torch RNG state (CPU, and the CUDA device's when the run is on one)."""

    def __init__(self, device: str):
        self.cuda_device = torch.device(device) if str(device).startswith("cuda") else None
        self.cpu = torch.get_rng_state()
        self.cuda = torch.cuda.get_rng_state(self.cuda_device) if self.cuda_device is not None else None

    @contextlib.contextmanager
    def active(self):
        """Run the block with this run's RNG state as the global one; the outer state comes back afterwards."""
        outer_cpu = torch.get_rng_state()
        outer_cuda = torch.cuda.get_rng_state(self.cuda_device) if self.cuda_device is not None else None
        torch.set_rng_state(self.cpu)
        if self.cuda_device is not None:
            torch.cuda.set_rng_state(self.cuda, self.cuda_device)
        try:
            yield
        finally:
            self.cpu = torch.get_rng_state()
            torch.set_rng_state(outer_cpu)
            if self.cuda_device is not None:
                self.cuda = torch.cuda.get_rng_state(self.cuda_device)
                torch.cuda.set_rng_state(outer_cuda, self.cuda_device)


class RunPack:
    """Train ``runners`` (each on an ``EnvSlice`` of ``env``, built right before its ``TorchRng``) in lockstep."""

    def __init__(self, env, runners: list[OnPolicyRunner], rngs: list[TorchRng], progress: bool = True):
        if not runners or len(runners) != len(rngs):
            raise ValueError("a pack needs one RNG state per run and at least one run")
        slices = [r.env for r in runners]
        if not all(isinstance(s, EnvSlice) and s.base is env for s in slices):
            raise ValueError("every run of a pack must train on an EnvSlice of the pack's env")
        bounds = [(s.start, s.stop) for s in slices]
        gaps = any(a[1] != b[0] for a, b in itertools.pairwise(bounds))
        if bounds[0][0] != 0 or bounds[-1][1] != env.num_envs or gaps:
            raise ValueError("the runs' env blocks must tile the pack's env in order")
        shared = {"iteration": [r.iteration for r in runners], "rollout length": [r.storage.num_steps for r in runners],
                  "iteration target": [r.cfg.iterations for r in runners]}  # fmt: skip
        for what, values in shared.items():
            if len(set(values)) != 1:
                raise ValueError(f"the runs of a pack must share their {what}, got {sorted(set(values))}")
        self.env, self.runners, self.rngs, self.progress = env, runners, rngs, progress

    def _each(self, fn, *per_run: list) -> list:
        """fn(runner, *its entries of per_run) for every run under its own RNG state; the results in run order."""
        out = []
        for runner, rng, *args in zip(self.runners, self.rngs, *per_run, strict=True):
            with rng.active():
                out.append(fn(runner, *args))
        return out

    @torch.no_grad()
    def rollout(self) -> list[dict[str, float]]:
        self._each(lambda r: r.begin_rollout())
        for _ in range(self.runners[0].storage.num_steps):
            actions = torch.cat(self._each(lambda r: r.act()))
            result = self.env.step(actions)
            self._each(lambda r, result=result: r.observe(*r.env.split_step(result)))
        self._each(lambda r: r.compute_returns())
        return self._each(lambda r: r.end_rollout())

    def learn(self) -> list[dict[str, float]]:
        """Train every run to its iteration target; each run's last record."""
        self._each(lambda r: r.open_logs())
        total, first = self.runners[0].cfg.iterations, self.runners[0]
        bar = tqdm(total=total, initial=first.iteration, disable=not self.progress, dynamic_ncols=True)
        records: list[dict[str, float]] = [{} for _ in self.runners]
        while first.iteration < total:
            t0 = time.perf_counter()
            stats = self.rollout()
            rollout_s = time.perf_counter() - t0
            records = self._each(lambda r, st, s=rollout_s: r.finish_iteration(st, s), stats)
            bar.update(1)
        bar.close()
        self._each(lambda r: r.sync_logs())
        return records

    def close(self) -> None:
        self._each(lambda r: r.close_logs())
