"""Throughput of the quadruped task: ``python -m apps.bench.quadruped [--device cuda:0] [--sizes 1024 4096]``.

For each env count, in one process on one device, env-steps/s of
- ``physics``: the bare solver substeps of a policy step (``decimation`` MuJoCo Warp steps + contact sensor; one
  CUDA graph on GPU) -- the floor everything else is compared with,
- ``env_step``: ``env.step(actions)`` (PD targets, physics, rewards/terminations/resets, FK + observation),
- ``rollout``: the runner's rollout (env steps + policy inference + storage + GAE),
- ``iteration``: a full PPO training iteration (rollout + update), i.e. end-to-end training throughput,
and the ratios env_step/physics and iteration/physics. Table on stdout, JSON to ``--out``.

``--profile DIR`` then runs one more training iteration per size under ``torch.profiler`` with its phases labelled
(``rollout/act``: policy and capture, ``env/step``, ``rollout/observe``: storage and episode sums,
``rollout/returns``: returns and advantages, ``rollout/end``: the buffer hooks and episode statistics,
``update``: the PPO epochs) and writes ``DIR/profile_<envs>.txt`` (the phases' host and device time, then the top
ops) and ``DIR/trace_<envs>.json.gz`` (a Chrome / Perfetto trace):
where an iteration's time goes beyond the physics (the grid issue's targets).

On CUDA it also runs the PPO update eagerly and as a CUDA graph (``--ppo.cuda-graph``) from the same state:
``update_eager_ms`` / ``update_graph_ms``, their host syncs (``update_*_syncs``), the largest absolute and
relative parameter difference and both final learning rates, whether a NaN advantage makes both raise with the
same parameters (``update_nan_guard_same``), and the iteration with the other setting (``iteration_graph`` or
``iteration_eager``); a capture that fails is reported as ``update_graph_error``. Then the rollout eagerly and
as one CUDA graph (``--rollout-graph``) from the same state (``collect_eager`` / ``collect_graph``, the first
step's difference, ``rollout_graph_error`` on a failed capture) and the iteration with both graphs
(``iteration_rollout_graph``).
"""

from __future__ import annotations

import copy
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import warp as wp

from apps.bench.drone import timed
from apps.bench.profiling import profile_iteration
from apps.bench.rollout import compare_rollouts, iteration_rate
from apps.train_quadruped import quadruped_ppo
from learn.config import cli
from learn.graph_capture import count_host_syncs
from learn.io import write_json
from learn.ppo import PPOConfig
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.protocol import resolve_device
from sim.quadruped import kernels as K
from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig


@dataclass(kw_only=True)
class BenchConfig:
    """What the quadruped bench measures: the device, env counts, the env settings (contact options included)
    and timing lengths."""

    device: str = "auto"
    sizes: list[int] = field(default_factory=lambda: [1024, 4096])
    min_time_s: float = 2.0
    """Repeat each step measurement until at least this long has passed."""
    iterations: int = 3
    """Training iterations timed (after one warm-up iteration)."""
    env: QuadrupedEnvConfig = field(default_factory=QuadrupedEnvConfig)
    ppo: PPOConfig = field(default_factory=quadruped_ppo)
    """The quadruped's training PPO (apps.train_quadruped)."""
    variants: list[str] = field(default_factory=list)
    """Contact variants (``CONTACT_VARIANTS``) measured beside the configured env at every size, in turns in this
    process: physics and env_step of each and their ratios to the configured env's (issue 47)."""
    out: Path | None = None
    profile: Path | None = None
    """Write a profile of one training iteration per size into this folder (see the module docstring)."""


CONTACT_VARIANTS = {
    "trimmed": {"collision_shapes": "trimmed"},
    "condim1": {"body_condim": 1},
    "trimmed_condim1": {"collision_shapes": "trimmed", "body_condim": 1},
    "solver5": {"solver_iterations": 5, "ls_iterations": 6},
    "analytic_feet": {"foot_contacts": "analytic"},
    "analytic_feet_solver5": {"foot_contacts": "analytic", "solver_iterations": 5, "ls_iterations": 6},
    "feet_only": {"foot_contacts": "feet_only"},
    "feet_only_solver5": {"foot_contacts": "feet_only", "solver_iterations": 5, "ls_iterations": 6},
}
"""Cheaper-contact settings of ``QuadrupedEnvConfig`` the bench compares with the configured env (``--variants``):
15 colliding shapes instead of 25, frictionless body contacts, both, half the solver's iterations, the feet's
terrain contacts in closed form (the other shapes through Newton's pipeline), the feet's alone (the other shapes
checked against the field, not held up), and each of the two with half the iterations."""
VARIANT_ROUNDS = 3
"""Turns of the variants' measurements (each env measured once per turn; its best turn kept): machine drift
spreads over all of them instead of favouring one."""


def bench_variants(n: int, cfg: BenchConfig, device: str) -> dict[str, float]:
    """``variant_<name>_physics`` / ``_env_step`` [env-steps/s] of the configured env and of every ``cfg.variants``
    at ``n`` envs, in ``VARIANT_ROUNDS`` turns, and each variant's ``_physics_ratio`` / ``_env_step_ratio`` to
    the configured env's."""
    settings = {"configured": {}} | {v: CONTACT_VARIANTS[v] for v in cfg.variants}
    envs = {name: QuadrupedEnv(replace(cfg.env, **kw), n, device, seed=0) for name, kw in settings.items()}
    actions = torch.zeros(n, K.NUM_JOINTS, device=device)
    for env in envs.values():
        env.step(actions)  # compiles (and captures the physics graph on CUDA)
    rates: dict[str, float] = {}
    for _ in range(VARIANT_ROUNDS):
        for name, env in envs.items():
            for kind, step in (("physics", env.physics_step), ("env_step", lambda e=env: e.step(actions))):
                rate = n * timed(step, device, cfg.min_time_s / VARIANT_ROUNDS)
                key = f"variant_{name}_{kind}"
                rates[key] = max(rates.get(key, 0.0), rate)
    for name in cfg.variants:
        for kind in ("physics", "env_step"):
            own, base = rates[f"variant_{name}_{kind}"], rates[f"variant_configured_{kind}"]
            rates[f"variant_{name}_{kind}_ratio"] = own / base
    return rates


GRAPH_FIGURES = (
    "update_",
    "iteration_graph",
    "iteration_eager",
    "iteration_rollout",
    "collect_",
    "rollout_graph",
)
"""Prefixes of the figures the CUDA graph comparisons add (printed under the table)."""

UPDATE_MODES = (("eager", False), ("graph", True))
"""(name, PPOConfig.cuda_graph) of the two updates compare_updates runs."""


def compare_updates(runner: OnPolicyRunner, device: str, repeats: int = 3) -> dict[str, float]:
    """One rollout, then the PPO update from the same state (policy, Adam, learning rate, minibatch draws)
    eagerly and as a CUDA graph (``PPOConfig.cuda_graph``): each one's best time of ``repeats`` [ms], after a
    warm-up (the capture), and the largest parameter difference between the two results."""
    ppo = runner.ppo
    runner.rollout()
    ppo.eager_optimizer()  # the eager arm steps the eager Adam, whatever the runs before used
    policy0 = copy.deepcopy(ppo.policy.state_dict())
    adam0 = {
        id(p): {k: v.detach().clone() for k, v in ppo.optimizer.state[p].items()}
        for p in ppo.policy.parameters()
    }
    lr0, gen0, graph0 = ppo.learning_rate, ppo.generator.get_state(), ppo.cfg.cuda_graph

    def start(graph: bool) -> None:
        """The saved state back (in place: a graph keeps its tensors), the update set eager or graphed."""
        ppo.cfg.cuda_graph = graph
        ppo.policy.load_state_dict(policy0)
        for p in ppo.policy.parameters():
            for k, v in adam0[id(p)].items():
                ppo.optimizer.state[p][k].copy_(v)
        ppo.learning_rate = lr0
        for group in ppo.optimizer.param_groups:
            if not isinstance(group["lr"], torch.Tensor):
                group["lr"] = lr0
        ppo.generator.set_state(gen0)

    def update() -> None:
        ppo.update(runner.storage, runner.hooks)
        if ppo.cfg.cuda_graph and ppo.graph_failed is not None:  # PPO fell back to eager: report it
            raise RuntimeError(ppo.graph_failed)

    res, after = {}, {}
    for name, graph in UPDATE_MODES:
        times = []
        for _ in range(repeats + 1):
            start(graph)
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            update()
            wp.synchronize_device(device)
            times.append(time.perf_counter() - t0)
        res[f"update_{name}_ms"] = 1e3 * min(times[1:])
        if device.startswith("cuda"):
            start(graph)
            res[f"update_{name}_syncs"] = count_host_syncs(update)
        res[f"update_{name}_learning_rate"] = ppo.learning_rate
        after[name] = [p.detach().clone() for p in ppo.policy.parameters()]
    pairs = list(zip(after["eager"], after["graph"], strict=True))
    res["update_graph_max_param_diff"] = max(float((a - b).abs().max()) for a, b in pairs)
    res["update_graph_max_rel_diff"] = max(float(((a - b).abs() / (a.abs() + 1e-6)).max()) for a, b in pairs)
    # the guard: one NaN advantage spoils the first minibatch that draws it; both must raise and leave the same state
    adv = runner.storage.advantages
    clean = adv.clone()
    adv.view(-1)[0] = float("nan")
    for name, graph in UPDATE_MODES:
        start(graph)
        try:
            update()
            after[name] = None
        except FloatingPointError:
            after[name] = [p.detach().clone() for p in ppo.policy.parameters()]
    adv.copy_(clean)
    res["update_nan_guard_same"] = (
        after["eager"] is not None
        and after["graph"] is not None
        and all(
            torch.allclose(a, b, rtol=1e-4, atol=1e-6)
            for a, b in zip(after["eager"], after["graph"], strict=True)
        )
    )
    start(graph0)
    runner.storage.clear()
    return res


def time_other_setting(
    runner: OnPolicyRunner, device: str, iterations: int, samples: int
) -> dict[str, float]:
    """Training iterations with the other ``--ppo.cuda-graph`` setting than the run's: ``iteration_graph`` or
    ``iteration_eager`` [env-steps/s]; the run's own setting (and, for eager, Adam's eager form) comes back after."""
    ppo = runner.ppo
    own = ppo.cfg.cuda_graph
    ppo.cfg.cuda_graph = not own
    if own:
        ppo.eager_optimizer()
    rate = iteration_rate(runner, device, iterations, samples)
    ppo.cfg.cuda_graph = own
    if not own:
        ppo.eager_optimizer()
    return {"iteration_eager" if own else "iteration_graph": rate}


def bench_size(n: int, cfg: BenchConfig, device: str) -> dict[str, float]:
    """Env-steps/s of the bare physics, the env step and a training iteration at ``n`` envs, with the build
    time."""
    t0 = time.perf_counter()
    env = QuadrupedEnv(cfg.env, n, device, seed=0)
    res: dict[str, float] = {"num_envs": n, "build_s": time.perf_counter() - t0}
    actions = torch.zeros(n, env.num_actions, device=env.device)
    t0 = time.perf_counter()
    env.step(actions)  # compiles (and captures the physics graph on CUDA)
    wp.synchronize_device(device)
    res["first_step_s"] = time.perf_counter() - t0
    res["physics"] = n * timed(env.physics_step, device, cfg.min_time_s)
    res["env_step"] = n * timed(lambda: env.step(actions), device, cfg.min_time_s)
    with tempfile.TemporaryDirectory() as out:
        runner = OnPolicyRunner(
            env,
            cfg.ppo,
            RunnerConfig(iterations=10**6, eval_every=0, save_every=10**6, progress=False),
            Path(out),
        )
        samples = cfg.ppo.num_steps_per_env * n

        def rollout() -> None:
            runner.rollout()
            runner.storage.clear()

        res["rollout"] = samples * timed(rollout, device, 0.0)
        runner.cfg.iterations = runner.iteration + 1
        runner.learn()  # warm-up iteration
        wp.synchronize_device(device)
        res["iteration"] = iteration_rate(runner, device, cfg.iterations, samples)
        if device.startswith("cuda"):
            try:
                res.update(compare_updates(runner, device))
            except RuntimeError as e:  # a failed capture is a result too: the benchmark goes on
                res["update_graph_error"] = f"{type(e).__name__}: {e}"[:500]
                print(f"update graph: {res['update_graph_error']}", flush=True)
                runner.ppo.cfg.cuda_graph, runner.ppo.captured = False, None
                runner.storage.clear()
        if device.startswith("cuda") and "update_graph_error" not in res:
            res.update(time_other_setting(runner, device, cfg.iterations, samples))
        if device.startswith("cuda"):
            res.update(compare_rollouts(runner, device, samples))
        if runner.captured_rollout is not None:  # both graphs: the fastest training iteration there is
            own = runner.ppo.cfg.cuda_graph
            runner.ppo.cfg.cuda_graph = "update_graph_error" not in res
            res["iteration_rollout_graph"] = iteration_rate(runner, device, cfg.iterations, samples)
            runner.ppo.cfg.cuda_graph, runner.captured_rollout = own, None
            if not own:
                runner.ppo.eager_optimizer()
        if cfg.profile is not None:
            res.update(profile_iteration(runner, device, cfg.profile, str(n)))
        runner.close_logs()
    res["overflowed_world_substeps"] = int(env.overflow_count.sum().item())
    if cfg.variants:
        res.update(bench_variants(n, cfg, device))
    res["env_step_over_physics"] = res["physics"] / res["env_step"]
    res["iteration_over_physics"] = res["physics"] / res["iteration"]
    return res


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: a row per env count, printed and written as JSON to --out."""
    cfg = cli(BenchConfig, argv)
    unknown = [v for v in cfg.variants if v not in CONTACT_VARIANTS]
    if unknown:
        raise SystemExit(
            f"error: unknown --variants {', '.join(unknown)} (known: {', '.join(CONTACT_VARIANTS)})"
        )
    device = resolve_device(cfg.device)
    name = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
    rows = []
    for n in cfg.sizes:  # each size's row written as it comes: a run cut short keeps the sizes it finished
        rows.append(bench_size(n, cfg, device))
        if cfg.out is not None:
            cfg.out.parent.mkdir(parents=True, exist_ok=True)
            write_json(cfg.out, {"device": device, "name": name, "results": rows})
    print(f"device {device} ({name}); env-steps/s")
    keys = ["physics", "env_step", "rollout", "iteration", "env_step_over_physics", "iteration_over_physics"]
    print(f"{'envs':>6} " + " ".join(f"{k:>22}" for k in keys))
    for r in rows:
        print(
            f"{r['num_envs']:>6} "
            + " ".join(f"{r[k]:>22,.3f}" if "over" in k else f"{r[k]:>22,.0f}" for k in keys)
        )
    for r in rows:
        for v in cfg.variants:
            print(
                f"{r['num_envs']:>6} {v}: physics {r[f'variant_{v}_physics']:,.0f} "
                f"(x{r[f'variant_{v}_physics_ratio']:.2f}), env_step {r[f'variant_{v}_env_step']:,.0f} "
                f"(x{r[f'variant_{v}_env_step_ratio']:.2f}) against the configured env"
            )
    for r in rows:
        extra = {k: v for k, v in r.items() if k.startswith(GRAPH_FIGURES)}
        if extra:
            print(
                f"{r['num_envs']:>6} "
                + ", ".join(f"{k} {v:,.6g}" if isinstance(v, float) else f"{k} {v}" for k, v in extra.items())
            )


if __name__ == "__main__":
    main()
