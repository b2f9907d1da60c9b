"""On-policy runner: rollout -> hooks -> PPO update -> log -> evaluate -> checkpoint.

The hook points are where an initial-state buffer plugs in (``learn.hooks.RunnerHooks``); the runner itself knows
nothing about buffers or tasks beyond the ``VecEnv`` protocol.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from learn import distributed, rollout
from learn.captured_rollout import captured_rollout_for
from learn.evaluate import Validation
from learn.hooks import RunnerHooks, run_alone
from learn.io import load_checkpoint, save_checkpoint
from learn.loggers import LoggerName, RunLoggers, check_logger
from learn.modules import load_weights
from learn.ppo import PPO, PPOConfig, UpdateSteps, build_policy, run_steps
from learn.stacked import StackedPolicy
from learn.stop import STOPPED_EXIT_CODE, stop_on_sigterm
from learn.storage import RolloutStorage
from sim.protocol import LogMetrics, Stateful, VecEnv, supports

ACTION_SEED_OFFSET = 1_000_003
"""The action generator's seed is the run's seed plus this (apart from the other generators' streams)."""
CHECKPOINT = "checkpoint.pt"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"
POLICY_ONLY = "POLICY_ONLY"
"""Marker file of a run folder whose checkpoint holds only the policy (``tools.policies``): it plays, not resumes."""


@dataclass(kw_only=True)
class RunnerConfig:
    """Schedule and logging of a training run (every train config is one: ``apps.common.RunSettings``)."""

    iterations: int = 2000
    """PPO iterations (rollout + update)."""
    rollout_graph: bool = False
    """On CUDA, replay the rollout (policy, env steps, storage writes, returns) as one CUDA graph from the
    second iteration on (``learn.captured_rollout``); one process, and only where the env and the buffer hooks
    allow it (else the rollout runs eagerly, with a note)."""
    eval_every: int = 100
    """Evaluate from the nominal start every this many iterations (and after the last one); 0 disables."""
    save_every: int = 100
    """Write a checkpoint every this many iterations (and after the last one)."""
    progress: bool = True
    """Show a progress bar."""
    logger: LoggerName = "jsonl"
    """Besides metrics.jsonl (always written): tensorboard (event files in RUN/tensorboard) or wandb (needs the
    wandb package)."""
    wandb_project: str = "warp-isb"

    def validate_schedule(self) -> None:
        """One-line ValueErrors for a schedule that cannot run."""
        if not isinstance(self.iterations, int) or self.iterations <= 0:
            raise ValueError(f"iterations must be positive, got {self.iterations}")
        if self.save_every <= 0 or self.eval_every < 0:
            raise ValueError(
                f"need save_every >= 1 and eval_every >= 0 (got {self.save_every}, {self.eval_every})"
            )
        check_logger(self.logger)


class OnPolicyRunner:
    """One training run: rollouts into storage, PPO updates, buffer hooks, evaluation, metrics and crash-safe
    checkpoints."""

    def __init__(
        self,
        env: VecEnv,
        ppo_cfg: PPOConfig,
        runner_cfg: RunnerConfig,
        out_dir: Path,
        seed: int = 0,
        eval_env: VecEnv | None = None,
        hooks: RunnerHooks | None = None,
        progress_keys: dict[str, str] | None = None,
    ):
        runner_cfg.validate_schedule()
        self.env, self.eval_env = env, eval_env
        self.validation = Validation(eval_env) if eval_env is not None else None
        """Evaluations, each from the evaluation envs as built (``learn.evaluate``)."""
        self.cfg, self.ppo_cfg = runner_cfg, ppo_cfg
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.hooks = hooks or RunnerHooks()
        self.progress_keys = progress_keys or {}
        torch.manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.device = env.device
        self.action_generator = torch.Generator(device=self.device).manual_seed(seed + ACTION_SEED_OFFSET)
        """The rollout's action noise (a run's own, so that it draws the same alone and in a pack)."""
        self.policy = build_policy(env.num_obs, env.num_actions, ppo_cfg).to(self.device)
        self.dist = distributed.info()
        distributed.broadcast_module(self.policy)  # every rank starts from rank 0's parameters
        self.rollout_policy = StackedPolicy([self.policy], env.num_envs)
        """The policy as the rollout evaluates it (``learn.stacked``: views of its parameters)."""
        self.ppo = PPO(self.policy, ppo_cfg, self.generator)
        state_dim = env.state_dim if self.hooks.needs_states else 0
        self.storage = RolloutStorage(
            ppo_cfg.num_steps_per_env, env.num_envs, env.num_obs, env.num_actions, self.device, state_dim
        )
        self.iteration = 0
        self.saved_iteration = -1  # the iteration of the last checkpoint written
        self.stopped = False  # stopped by SIGTERM or Ctrl-C before the last iteration (``learn.stop``)
        self.stop_code = STOPPED_EXIT_CODE  # the exit code that says which (``learn.stop``)
        self.metrics_log: RunLoggers | None = None  # opened by learn(), after a resume picked the iteration
        self._resumed = False
        # envs that expose their reward terms (the quadruped) get legged_gym's per-term episode log
        self.tally = rollout.EpisodeTally(
            1, env.num_envs, self.storage.num_steps, rollout.reward_term_names(env), self.device
        )
        """The episodes' running figures and the rollout's sums (allocated once, zeroed in place by every
        ``begin_rollout``: fixed addresses, for ``learn.captured_rollout``; a pack makes them views of its own)."""
        self.last_eval: dict[str, float] = {}
        self.hooks.bind(self)
        # a run of a pack (an env block) rolls out in its pack's rollout, which the pack may record instead
        graph = runner_cfg.rollout_graph and not getattr(env, "rolls_out_in_pack", False)
        self.captured_rollout = captured_rollout_for(self) if graph else None

    # --- rollout ------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def rollout(self) -> dict[str, float]:
        """``num_steps_per_env`` env steps into the storage, then returns/advantages; the iteration's episode
        statistics and ``time/collect_s`` (the steps' device work, the buffer's end-of-rollout work not included).
        The steps are ``act`` / ``observe`` pairs (``learn.rollout``, which a pack of runs runs for all its runs at
        once: ``learn.pack``)."""
        work = self.captured_rollout.run if self.captured_rollout is not None else self.collect
        collect_s = rollout.timed(work, self.device)
        return {**self.end_rollout(), "time/collect_s": collect_s}

    @torch.no_grad()
    def collect(self) -> None:
        """The rollout's device work: ``begin_rollout``, the steps, the returns (what a rollout graph records)."""
        self.begin_rollout()
        for _ in range(self.storage.num_steps):
            self.observe(*self.env.step(self.act()))
        self.compute_returns()

    def use_tally(self, tally: rollout.EpisodeTally) -> None:
        """Keep the episodes' figures in ``tally`` (a pack's views of its own tally, with this run's figures copied
        in: ``EpisodeTally.adopt``) instead of this run's own: the pack's rollout writes them, this run reads and
        checkpoints them as before."""
        self.tally = tally

    def begin_rollout(self) -> None:
        self.tally.begin()
        self.hooks.before_rollout()

    @torch.no_grad()
    def act(self) -> torch.Tensor:
        """The policy's actions for the env's current observations (the rollout step's first half)."""
        return rollout.act(
            self.tally, self.env, self.rollout_policy, [self.action_generator], self.hooks.needs_states
        )

    @torch.no_grad()
    def observe(self, obs: torch.Tensor, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        """The env step's result for the actions of ``act``: storage, episode bookkeeping, buffer hooks."""
        rollout.observe(self.tally, self.storage, self.env, self.ppo_cfg.gamma, rewards, dones, extras)
        self.hooks.after_env_step(self.env, dones, extras)
        self.tally.t += 1

    @torch.no_grad()
    def compute_returns(self) -> None:
        """Returns and advantages of the rollout in the storage, bootstrapped from V of the last observation."""
        rollout.compute_returns(
            self.storage, self.env, self.rollout_policy, self.ppo_cfg.gamma, self.ppo_cfg.lam
        )

    # --- what a rollout graph records and relies on (learn.captured_rollout.RolloutOwner) ----------------------
    def graph_generators(self) -> list[torch.Generator]:
        """The generators a rollout draws from besides torch's default one (a rollout graph advances them)."""
        return [self.action_generator, *self.hooks.graph_generators()]

    def graph_storages(self) -> list[RolloutStorage]:
        return [self.storage]

    def graph_host_objects(self) -> dict[str, object]:
        objects = {
            "runner": self,
            "rollout": self.tally,
            "storage": self.storage,
            "env": self.env,
            "hooks": self.hooks,
            "hooks_rollout": getattr(self.hooks, "rows", None),
            "hooks_restarts": getattr(self.hooks, "restarts", None),
        }
        return {name: obj for name, obj in objects.items() if obj is not None}

    def graph_tensors(self) -> dict[str, torch.Tensor]:
        return {f"policy.{k}": t for k, t in self.policy.state_dict(keep_vars=True).items()}

    @torch.no_grad()
    def end_rollout(self) -> dict[str, float]:
        """After the returns (``compute_returns``): the buffer's hooks and the rollout's episode statistics."""
        return run_alone(self.end_rollout_steps())

    def end_rollout_steps(self):
        """``end_rollout`` as a generator of the hooks' requests (``RunnerHooks.after_rollout_steps``), for a pack
        that answers its runs' requests together."""
        yield from self.hooks.after_rollout_steps(self.storage, self.tally.starts)
        return self._rollout_stats()

    def _rollout_stats(self) -> dict[str, float]:
        r, env, storage = self.tally, self.env, self.storage
        stats = r.episode_stats()
        stats["train/rewarded_step_share"] = float(r.rewarded.sum()) / (storage.num_steps * env.num_envs)
        if supports(env, LogMetrics):  # the task's figures (the quadruped: terrain level, overflows)
            stats.update(env.log_metrics())
        return stats

    # --- loop ---------------------------------------------------------------------------------------------------
    def learn(self, on_iteration: Callable[[dict], None] | None = None) -> dict[str, float]:
        total = self.cfg.iterations
        main = self.dist.is_main
        self.open_logs()
        bar = tqdm(
            total=total, initial=self.iteration, disable=not (self.cfg.progress and main), dynamic_ncols=True
        )
        record: dict[str, float] = {}
        with stop_on_sigterm(self.dist.world_size == 1) as stop:  # under torchrun the ranks would disagree
            while self.iteration < total and not stop.requested:
                t0 = time.perf_counter()
                stats = self.rollout()
                record = self.finish_iteration(stats, time.perf_counter() - t0)
                bar.set_postfix(self._postfix(record), refresh=False)
                bar.update(1)
                if on_iteration is not None:
                    on_iteration(record)
            # still inside the handler's block: a second SIGTERM cannot cut the save
            if stop.requested and self.iteration < total:
                self.stop_code = stop.exit_code
                self.stop_cleanly()
        bar.close()
        self.sync_logs()
        return record

    def stop_cleanly(self) -> None:
        """After SIGTERM (``learn.stop``): the checkpoint of the iteration just finished, unless it has one."""
        self.stopped = True
        if self.dist.is_main and self.saved_iteration != self.iteration:
            self.save()
        if self.dist.is_main:
            print(
                f"{self.out_dir}: stopped by SIGTERM after iteration {self.iteration}, checkpoint written",
                flush=True,
            )

    def finish_iteration(self, stats: dict[str, float], rollout_s: float) -> dict[str, float]:
        """After a rollout: the PPO update, the iteration's record (logged on rank 0), evaluation and checkpoint
        when due. Returns the record."""
        return self.end_iteration(self.update_iteration(stats, rollout_s))

    def update_iteration(self, stats: dict[str, float], rollout_s: float) -> dict[str, float]:
        """The PPO update after a rollout and the iteration's record so far (``end_iteration`` completes it)."""
        return run_steps(self.update_steps(stats, rollout_s))

    def update_steps(self, stats: dict[str, float], rollout_s: float) -> UpdateSteps:
        """``update_iteration``, yielding after every optimiser step (``PPO.update_steps``): a pack interleaves
        its runs' updates with it."""
        t1 = time.perf_counter()
        self.hooks.before_update(self.ppo, self.storage)
        losses = yield from self.ppo.update_steps(self.storage, self.hooks)
        # like rsl-rl-lib 5: the normaliser moves once per iteration, after the update, so that acting, the
        # stored log-probs and the update all see the same normalisation
        self.policy.update_normalizer(self.storage.observations.flatten(0, 1))
        self.hooks.after_update(self.ppo)
        self.storage.clear()
        update_s = time.perf_counter() - t1
        self.iteration += 1
        steps = self.storage.num_steps * self.env.num_envs * self.dist.world_size  # all ranks' samples
        return {
            "iteration": self.iteration,
            "env_steps": self.iteration * steps,
            **stats,
            **{f"loss/{k}": v for k, v in losses.items()},
            "time/rollout_s": rollout_s,
            "time/update_s": update_s,
            "time/steps_per_s": steps / max(rollout_s + update_s, 1e-9),
            **self.hooks.metrics(),
        }

    def evaluation_due(self) -> bool:
        """Evaluate after the iteration just counted (every ``eval_every``, and after the last)."""
        last = self.iteration == self.cfg.iterations
        return self.cfg.eval_every > 0 and (self.iteration % self.cfg.eval_every == 0 or last)

    def end_iteration(self, record: dict[str, float], evaluation: dict | None = None) -> dict[str, float]:
        """Evaluation when due -- on the run's own evaluation envs, or ``evaluation`` when its pack evaluated
        it (``learn.pack``) -- then the record logged and the checkpoint when due (rank 0)."""
        main, last = self.dist.is_main, self.iteration == self.cfg.iterations
        if main and self.evaluation_due():
            if evaluation is None and self.validation is not None:
                (evaluation,) = self.validation(self.rollout_policy)
            if evaluation is not None:
                self.last_eval = {k: v for k, v in evaluation.items() if not k.startswith("time/")}
                record.update(evaluation)
        if main:
            self.metrics_log.write(_finite(record))
        if main and (self.iteration % self.cfg.save_every == 0 or last):
            self.save()
        return record

    def _postfix(self, record: dict) -> dict[str, str]:
        keys = {"reward": "train/episode_return", **self.progress_keys}
        src = {**self.last_eval, **record}
        return {short: f"{src[k]:.3g}" for short, k in keys.items() if k in src}

    # --- checkpoints --------------------------------------------------------------------------------------------
    def save(self) -> Path:
        """Write checkpoint.pt atomically; the one it replaces is kept as checkpoint.prev.pt."""
        path = self.out_dir / CHECKPOINT
        payload = {
            "iteration": self.iteration,
            "policy": self.policy.state_dict(),
            "optimizer": self.ppo.optimizer.state_dict(),
            "learning_rate": self.ppo.learning_rate,
            "hooks": self.hooks.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "generator": self.generator.get_state(),
            "action_generator": self.action_generator.get_state(),
            "env": self.env.state_dict() if supports(self.env, Stateful) else {},
            "episodes": {  # clones: in a pack these are views of every run's figures
                "return": self.tally.ep_return.clone(),
                "length": self.tally.ep_length.clone(),
                "started": self.tally.ep_started.clone(),
                "terms": self.tally.ep_terms.clone(),
            },
        }
        self.sync_logs()
        save_checkpoint(path, payload, keep_previous=self.out_dir / PREVIOUS_CHECKPOINT)
        self.saved_iteration = self.iteration
        return path

    def load(self, ck: dict) -> None:
        """Restore everything ``save`` wrote, so that training continues exactly (CPU, fixed seed)."""
        if ck.get("policy_only"):
            raise ValueError(
                "the checkpoint holds only the policy (tools.policies): it plays, it does not resume"
            )
        self.iteration = self.saved_iteration = int(ck["iteration"])
        load_weights(self.policy, ck["policy"], f"the checkpoint of {self.out_dir}")
        self.ppo.load_optimizer(ck["optimizer"], ck["learning_rate"])
        self.hooks.load_state_dict(ck["hooks"])
        torch.set_rng_state(ck["torch_rng"].cpu())
        if ck["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in ck["cuda_rng"]])
        self.generator.set_state(ck["generator"].cpu())
        if "action_generator" in ck:  # checkpoints before it drew from torch's default generator
            self.action_generator.set_state(ck["action_generator"].cpu())
        # the checkpoint holds rank 0's envs; other ranks keep their own
        if ck["env"] and self.dist.is_main and supports(self.env, Stateful):
            self.env.load_state_dict(ck["env"])
        r = self.tally
        r.ep_return.copy_(ck["episodes"]["return"])
        r.ep_length.copy_(ck["episodes"]["length"])
        r.ep_started.copy_(ck["episodes"]["started"])
        if "terms" in ck["episodes"]:  # checkpoints before the per-term log have none
            r.ep_terms.copy_(ck["episodes"]["terms"])

    def resume(self) -> Path:
        """Load the newest readable checkpoint of the run directory (falling back to the previous one with a
        warning) and drop metrics records written after it. Returns the checkpoint used."""
        path, ck = load_latest_checkpoint(self.out_dir, self.device)
        self.load(ck)
        self._resumed = True
        return path

    def open_logs(self, config: dict | None = None) -> None:
        """Open metrics.jsonl (and the configured logger) on rank 0; after ``resume``, records past the resumed
        iteration are dropped. ``learn`` calls it when nothing did before."""
        if self.metrics_log is None and self.dist.is_main:
            resumed_at = self.iteration if self._resumed else None
            self.metrics_log = RunLoggers(
                self.out_dir, self.cfg.logger, config, resumed_at, wandb_project=self.cfg.wandb_project
            )

    def sync_logs(self) -> None:
        """Make every record logged so far durable (rank 0; before a checkpoint and at the end of ``learn``)."""
        if self.metrics_log is not None:
            self.metrics_log.sync()

    def close_logs(self) -> None:
        if self.metrics_log is not None:
            self.metrics_log.close()
            self.metrics_log = None


def has_checkpoint(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint to resume from (the newest or the previous one)."""
    return any((Path(run_dir) / n).exists() for n in (CHECKPOINT, PREVIOUS_CHECKPOINT))


def load_latest_checkpoint(run_dir: Path, map_location: str = "cpu") -> tuple[Path, dict]:
    """checkpoint.pt, or checkpoint.prev.pt when the newest is unreadable (with a warning); ValueError if none."""
    errors = []
    for name in (CHECKPOINT, PREVIOUS_CHECKPOINT):
        path = Path(run_dir) / name
        if not path.exists():
            continue
        try:
            return path, load_checkpoint(path, map_location=map_location)
        except ValueError as e:
            errors.append(str(e))
            print(f"warning: {e}; trying the previous checkpoint", flush=True)
    raise ValueError(f"no readable checkpoint in {run_dir}" + (f" ({'; '.join(errors)})" if errors else ""))


def _finite(record: dict) -> dict:
    """JSON has no NaN: write non-finite floats as null."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
