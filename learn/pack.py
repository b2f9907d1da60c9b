"""Several training runs in one process on one batched env: design (b) of the grid issue.

Each run keeps everything a run alone has -- its policy, optimiser, normaliser, buffer hooks, generators, metrics,
run directory, checkpoints and resume -- and sees its own block of the batched env (``sim.env_slice.EnvSlice``).
The rollout is stacked: per step one evaluation of every run's policy at once (``learn.stacked``: stacked weights,
one batched product per layer, each run's action noise from its own generator), one env step with all the
actions, one pass of the step's bookkeeping over all runs' envs (``learn.rollout``), then each run's buffer hooks
on its block. So a step of R runs launches about what a step of one run launches, plus one noise draw and the
hooks' work per run, instead of R times everything: on a GPU a step of small envs costs what it launches. The
returns are computed once for the pack's storage, each run's block is copied into its own storage, and every run
updates on its own. A run in a pack gives the numbers it gives alone with the same seed (on the CPU bit for bit,
tested), as long as its block of the batched env behaves like the env alone (the task seeds every block like an
env of its own: ``DroneRacingEnv(seed=(s0, s1, ...))``, ``QuadrupedEnv(seed=(s0, s1, ...))``; for the quadruped the
per-world physics of a bigger Newton model is the same, tested on the CPU). After the rollout (its summaries, the
update, evaluation, checkpoints) the global torch RNG is swapped per run, for anything a run draws from it; the
rollout itself draws only from the runs' own generators (action noise, the buffers' restarts: hooks that work
between steps must draw from generators of their own, as ``learn.hooks`` says).
"""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Callable

import torch
from tqdm import tqdm

from learn import rollout
from learn.captured_rollout import captured_rollout_for
from learn.evaluate import Validation
from learn.hooks import HookGroup, answer_together
from learn.ppo import run_steps
from learn.runner import OnPolicyRunner
from learn.stacked import StackedPolicy
from learn.stop import stop_on_sigterm
from learn.storage import RolloutStorage
from sim.env_slice import EnvSlice


def sliced_extras(extras: dict, sl: slice) -> dict:
    """A run's block of the pack env's step ``extras`` (every tensor's [sl], nested dicts alike)."""
    return {
        k: sliced_extras(v, sl) if isinstance(v, dict) else v[sl] if torch.is_tensor(v) else v
        for k, v in extras.items()
    }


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


class RunStreams:
    """On CUDA, one stream per run for the runs' updates, so that one run's minibatch step (a graph replay, a CL
    step) runs on the GPU while the host launches the next run's; on the CPU, none (the work runs in turn).

    The interleaved phase is fenced on both sides: ``begin`` makes every run's stream wait for the work queued
    so far (the rollout that filled the storages), ``join`` makes the current stream wait for every run's. So
    whatever a run's update allocates or frees on its stream is ordered against the shared rollout's use of
    it, and a run's update touches only what is its own (policy, optimiser, storage, buffer)."""

    def __init__(self, device: str, runs: int):
        cuda = str(device).startswith("cuda")
        self.streams = [torch.cuda.Stream(torch.device(device)) for _ in range(runs)] if cuda else None

    def begin(self) -> None:
        if self.streams is not None:
            for stream in self.streams:
                stream.wait_stream(torch.cuda.current_stream(stream.device))

    def use(self, k: int):
        """A context that queues run k's work on its stream."""
        return torch.cuda.stream(self.streams[k]) if self.streams is not None else contextlib.nullcontext()

    def join(self) -> None:
        if self.streams is not None:
            for stream in self.streams:
                torch.cuda.current_stream(stream.device).wait_stream(stream)


class RunPack:
    """Train ``runners`` (each on an ``EnvSlice`` of ``env``, built right before its ``TorchRng``) in lockstep."""

    def __init__(
        self,
        env,
        runners: list[OnPolicyRunner],
        rngs: list[TorchRng],
        progress: bool = True,
        eval_env=None,
        interleave: bool = True,
    ):
        if not runners or len(runners) != len(rngs):
            raise ValueError("a pack needs one RNG state per run and at least one run")
        if eval_env is not None and any(r.eval_env is not None for r in runners):
            raise ValueError(
                "a pack with an evaluation env evaluates its runs; they must have none of their own"
            )
        slices = [r.env for r in runners]
        if not all(isinstance(s, EnvSlice) and s.base is env for s in slices):
            raise ValueError("every run of a pack must train on an EnvSlice of the pack's env")
        bounds = [(s.start, s.stop) for s in slices]
        gaps = any(a[1] != b[0] for a, b in itertools.pairwise(bounds))
        if bounds[0][0] != 0 or bounds[-1][1] != env.num_envs or gaps:
            raise ValueError("the runs' env blocks must tile the pack's env in order")
        shared = {
            "iteration": [r.iteration for r in runners],
            "rollout length": [r.storage.num_steps for r in runners],
            "iteration target": [r.cfg.iterations for r in runners],
            "env count": [s.num_envs for s in slices],
            "discount and lambda": [(r.ppo_cfg.gamma, r.ppo_cfg.lam) for r in runners],
        }
        for what, values in shared.items():
            if len(set(values)) != 1:
                raise ValueError(f"the runs of a pack must share their {what}, got {sorted(set(values))}")
        self.env, self.runners, self.rngs, self.progress = env, runners, rngs, progress
        first, steps = runners[0], runners[0].storage.num_steps
        self.policy = StackedPolicy([r.policy for r in runners], slices[0].num_envs)
        self.generators = [r.action_generator for r in runners]
        self.device, self.hooks = env.device, HookGroup([r.hooks for r in runners])
        self.needs_states = self.hooks.needs_states
        self.tally = rollout.EpisodeTally(
            len(runners), slices[0].num_envs, steps, first.tally.term_names, env.device
        )
        for runner, part in zip(runners, self.tally.adopt([r.tally for r in runners]), strict=True):
            runner.use_tally(part)  # each run reads and checkpoints its episodes through views of the pack's
        state_dim = env.state_dim if self.needs_states else 0
        self.storage = RolloutStorage(
            steps, env.num_envs, env.num_obs, env.num_actions, env.device, state_dim
        )
        shared = {id(s.shared): s.shared for s in slices}
        if len(shared) != 1:
            raise ValueError("the env blocks of a pack must share one restore (or none)")
        self.shared_restore = next(iter(shared.values()))
        """Where the runs' hooks write their restores (``sim.env_slice.SharedRestore``), applied after every
        hook call of the pack's rollout that may have written one; None: each restore applies at once."""
        self.packed, self.unpacked = self._pack_steps(slices[0].num_envs)
        for runner in runners:
            runner.captured_rollout = None  # the pack's rollout is the one that runs (and may be a graph)
        self.captured = captured_rollout_for(self) if first.cfg.rollout_graph else None
        self.validation = Validation(eval_env, len(runners)) if eval_env is not None else None
        """Every run's evaluation envs as one env, block k run k's (evaluated at once: ``evaluate``)."""
        self.streams = RunStreams(env.device, len(runners)) if interleave else None
        """Where the runs' updates interleave (``update``); None: each run's whole update after the one before."""

    def _pack_steps(self, n: int) -> tuple[list, list[OnPolicyRunner]]:
        """The runs' between-step work: per hook class, what it does for all its runs at once
        (``RunnerHooks.packed_steps``: the ISB's restarts), and the runs whose hooks step on their own."""
        by_class: dict[type, list[tuple[int, object]]] = {}
        for k, runner in enumerate(self.runners):
            by_class.setdefault(type(runner.hooks), []).append((k, runner.hooks))
        packed, blocks = [], set()
        for cls, members in by_class.items():
            steps = cls.packed_steps(members, len(self.runners), n, self.shared_restore)
            if steps is not None:
                packed.append(steps)
                blocks |= {k for k, _ in members}
        return packed, [r for k, r in enumerate(self.runners) if k not in blocks]

    def _each(self, fn, *per_run: list) -> list:
        """fn(runner, *its entries of per_run) for every run under its own RNG state; the results in run order."""
        out = []
        for runner, rng, *args in zip(self.runners, self.rngs, *per_run, strict=True):
            with rng.active():
                out.append(fn(runner, *args))
        return out

    @torch.no_grad()
    def rollout(self) -> list[dict[str, float]]:
        """Every run's rollout into its storage (stacked, see the module; replayed as one CUDA graph with
        ``--rollout-graph`` where it can be); each run's episode statistics, with ``time/collect_s`` (the stacked
        steps' device work, the same for every run) apart from each run's end-of-rollout work."""
        work = self.captured.run if self.captured is not None else self.collect
        collect_s = rollout.timed(work, self.env.device)
        stats = [{**st, "time/collect_s": collect_s} for st in self.end_rollouts()]
        self._flush_restores()  # a buffer's summary may restore envs too (none does today)
        return stats

    def end_rollouts(self) -> list[dict[str, float]]:
        """Every run's end of rollout (``OnPolicyRunner.end_rollout_steps``), each run's steps under its RNG state;
        the requests the runs' hooks yield meanwhile (the ISB's k-means) answered together
        (``learn.hooks.answer_together``: the clusterings side by side), so every run gets its numbers alone."""
        steps = [runner.end_rollout_steps() for runner in self.runners]
        stats: list[dict[str, float] | None] = [None] * len(steps)
        answers: dict[int, object] = dict.fromkeys(range(len(steps)))
        try:
            while answers:
                requests = {}
                for k, answer in answers.items():
                    with self.rngs[k].active():
                        try:
                            requests[k] = steps[k].send(answer)
                        except StopIteration as done:
                            stats[k] = done.value
                answers = dict(zip(requests, answer_together(list(requests.values())), strict=True))
        finally:  # an error ends the other runs' ends of rollout where they are, then goes on
            for steps_k in steps:
                steps_k.close()
        return stats

    def _flush_restores(self) -> None:
        if self.shared_restore is not None:
            self.shared_restore.flush()

    @torch.no_grad()
    def collect(self) -> None:
        """The rollout's device work for every run, what a rollout graph records."""
        env, tally, storage, first = self.env, self.tally, self.storage, self.runners[0]
        gamma, lam = first.ppo_cfg.gamma, first.ppo_cfg.lam
        self.policy.refresh()  # the runs' parameters and normalisers after their last update
        tally.begin()
        for runner in self.runners:
            runner.hooks.before_rollout()
        for steps in self.packed:
            steps.begin()
        self._flush_restores()
        for _ in range(storage.num_steps):
            actions = rollout.act(tally, env, self.policy, self.generators, self.needs_states)
            _, rewards, dones, extras = env.step(actions)
            rollout.observe(tally, storage, env, gamma, rewards, dones, extras)
            for runner in self.unpacked:
                sl = runner.env.sl
                runner.hooks.after_env_step(runner.env, dones[sl], sliced_extras(extras, sl))
            for steps in self.packed:
                steps.step(env, dones, extras)
            self._flush_restores()
            tally.t += 1
        rollout.compute_returns(storage, env, self.policy, gamma, lam)
        for runner in self.runners:
            runner.storage.take(storage, runner.env.sl)
        storage.clear()

    # --- what a rollout graph records and relies on (learn.captured_rollout.RolloutOwner) ----------------------
    def graph_generators(self) -> list[torch.Generator]:
        return [*self.generators, *self.hooks.graph_generators()]

    def graph_storages(self) -> list:
        return [r.storage for r in self.runners]

    def graph_host_objects(self) -> dict[str, object]:
        objects = {
            "pack": self,
            "rollout": self.tally,
            "storage": self.storage,
            "env": self.env,
            "policy_stack": self.policy,
        }
        for k, runner in enumerate(self.runners):
            objects.update({f"run{k}.{name}": obj for name, obj in runner.graph_host_objects().items()})
        objects.update({f"pack{i}.hooks_restarts": steps for i, steps in enumerate(self.packed)})
        return objects

    def graph_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {f"stack.{i}": t for i, t in enumerate(self.policy.own_tensors())}
        for k, runner in enumerate(self.runners):
            tensors.update({f"run{k}.{name}": t for name, t in runner.graph_tensors().items()})
        return tensors

    def learn(self, on_iteration: Callable[[list[dict]], None] | None = None) -> list[dict[str, float]]:
        """Train every run to its iteration target (or to a clean stop on SIGTERM: ``learn.stop``, every run
        checkpointed); each run's last record. ``on_iteration`` sees the runs' records after every iteration."""
        self._each(lambda r: r.open_logs())
        total, first = self.runners[0].cfg.iterations, self.runners[0]
        bar = tqdm(total=total, initial=first.iteration, disable=not self.progress, dynamic_ncols=True)
        records: list[dict[str, float]] = [{} for _ in self.runners]
        with stop_on_sigterm() as stop:
            while first.iteration < total and not stop.requested:
                t0 = time.perf_counter()
                stats = self.rollout()
                rollout_s = time.perf_counter() - t0
                records = self.update(stats, rollout_s)
                evaluations = self.evaluate() if first.evaluation_due() else [None] * len(self.runners)
                records = self._each(lambda r, rec, ev: r.end_iteration(rec, ev), records, evaluations)
                bar.update(1)
                if on_iteration is not None:
                    on_iteration(records)
            # still inside the handler's block: a second SIGTERM cannot cut the saves
            if stop.requested and first.iteration < total:
                for r in self.runners:
                    r.stop_code = stop.exit_code
                self._each(lambda r: r.stop_cleanly())
        bar.close()
        self._each(lambda r: r.sync_logs())
        return records

    def update(self, stats: list[dict[str, float]], rollout_s: float) -> list[dict[str, float]]:
        """Every run's update (``OnPolicyRunner.update_steps``), their optimiser steps interleaved: one step of
        each run in turn, each under its own RNG state and (on CUDA) on its own stream (``RunStreams``). A run's
        steps are the ones it takes alone, in the same order; only other runs' steps come in between. Each
        run's ``time/update_s`` is thus the time until its update ended in the interleaved phase."""
        steps = [r.update_steps(st, rollout_s) for r, st in zip(self.runners, stats, strict=True)]
        if self.streams is None:
            return self._each(lambda r, steps_k: run_steps(steps_k), steps)
        records: list[dict[str, float] | None] = [None] * len(steps)
        self.streams.begin()
        try:
            while any(record is None for record in records):
                for k, (rng, steps_k) in enumerate(zip(self.rngs, steps, strict=True)):
                    if records[k] is not None:
                        continue
                    with rng.active(), self.streams.use(k):
                        try:
                            next(steps_k)
                        except StopIteration as done:
                            records[k] = done.value
        finally:  # a run's error (a non-finite loss) ends the others' updates where they are, then goes on
            for steps_k in steps:
                steps_k.close()
            self.streams.join()
        return records

    def evaluate(self) -> list[dict | None]:
        """Every run's evaluation from its block of the pack's evaluation env, with the stacked policy: one
        batched rollout instead of one per run, giving each run the numbers it gets alone (each evaluation
        starts from the env as built, ``learn.evaluate.Validation``). None per run without an env."""
        if self.validation is None:
            return [None] * len(self.runners)
        self.policy.refresh()  # the runs' parameters and normalisers after this iteration's updates
        return self.validation(self.policy)

    @property
    def stopped(self) -> bool:
        """Stopped by SIGTERM before the last iteration."""
        return self.runners[0].stopped

    def close(self) -> None:
        self._each(lambda r: r.close_logs())
