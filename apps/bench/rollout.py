"""The rollout eagerly and as one CUDA graph, for either task:
``python -m apps.bench.rollout --task drone|quadruped [--num-envs N] [--device cuda:0] [--out FILE]``.

In one process on one device, one run's rollout device work (``OnPolicyRunner.collect``: policy, env steps,
storage, returns) from the same state eagerly and replayed (``--rollout-graph``, ``learn.captured_rollout``):
``collect_eager`` / ``collect_graph`` [env-steps/s], torch's host syncs in the eager one, the first step's
difference (same numbers expected: before any physics), both mean rewards; then training iterations with the
rollout graph and the update graph (``iteration_rollout_graph``) against plain ones (``iteration``); with
``--pack-runs R``, a pack of R runs' stacked rollout (``learn.pack``) beside them. On the CPU only the eager
figures (a graph needs CUDA). Table on stdout, JSON to ``--out``. The drone's 100-env rollout is
nothing but launches: the graph's case for the drone grid; ``apps.bench.quadruped`` runs the same comparison.
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import warp as wp

from apps.experiment import check_methods, dealt_runs
from learn.captured_rollout import EAGER_ROLLOUTS, CapturedRollout, rollout_graph_blocker
from learn.config import cli
from learn.graph_capture import host_sync_sites
from learn.io import write_json
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.protocol import resolve_device


@dataclass(kw_only=True)
class BenchRolloutConfig:
    """What the rollout bench runs: the task, env count, iterations and the pack of runs beside the one timed."""

    task: Literal["drone", "quadruped"] = "drone"
    num_envs: int = 100
    """Envs of the one run (the paper's drone runs have 100, its quadruped runs 1024)."""
    track: str = "split_s"
    """The drone's track."""
    device: str = "auto"
    iterations: int = 3
    """Training iterations timed per setting (after one warm-up iteration)."""
    pack_runs: int = 0
    """Also a pack of this many runs of ``pack_methods`` with ``num_envs`` envs each (``learn.pack``, one stacked
    rollout): ``pack_launches_per_step`` (per env step of all its runs; R runs alone launch R x ``launches_per_step``),
    ``pack_collect_eager`` and on CUDA ``pack_collect_graph`` [env-steps/s of all runs]. 0: no pack."""
    pack_methods: tuple[str, ...] = ("none",)
    """The pack's runs' methods, dealt in turn (``none random cl``: a pack of the drone grid's ``apps.experiment
    --pack 3``); run k is ``<method>_s<k>``."""
    profile: Path | None = None
    """With ``--pack-runs``: a profile of one of the pack's eager rollouts into this folder
    (``apps.bench.profiling.profile_pack_collect``: ``profile_pack_collect.txt``, its phases' host and device time and
    the top ops, and ``trace_pack_collect.json.gz``), where the pack's steps spend their time beyond the physics;
    then one whole training iteration of it (``profile_pack_iteration``: ``profile_pack_iteration.txt``, each
    run's end of rollout, i.e. its ISB selection, and the updates apart)."""
    out: Path | None = None


def _rng_state(device: str) -> torch.Tensor:
    return torch.cuda.get_rng_state(device) if device.startswith("cuda") else torch.get_rng_state()


def _set_rng_state(state: torch.Tensor, device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.set_rng_state(state, device)
    else:
        torch.set_rng_state(state)


def compare_rollouts(runner: OnPolicyRunner, device: str, samples: int, repeats: int = 3) -> dict[str, float]:
    """The rollout's device work (``OnPolicyRunner.collect``) eagerly and replayed as one CUDA graph, each from the
    same env state, episode sums and RNG state: ``collect_eager`` / ``collect_graph`` [env-steps/s, best of
    ``repeats``; the graph's first run, its capture, not timed], torch's host syncs in an eager one after the first
    (``collect_eager_syncs``: 0, or the capture fails), the largest difference of the first step's observations,
    actions, values and log-probs (before any physics: the same numbers in both), and both rollouts' mean reward
    (later steps may differ: the quadruped solver's warm start is not part of the saved state). Where no graph can
    be taken, ``rollout_graph_error`` says why. The graph stays with the runner (``runner.captured_rollout``)."""
    env, st = runner.env, runner.storage
    r = runner.tally
    episodes = [r.ep_return, r.ep_length, r.ep_started, r.ep_terms]
    env0, episodes0 = env.state_dict(), [t.clone() for t in episodes]
    rng0, actions0 = _rng_state(device), runner.action_generator.get_state()

    def start() -> None:
        env.load_state_dict(env0)
        for t, v in zip(episodes, episodes0, strict=True):
            t.copy_(v)
        _set_rng_state(rng0, device)
        runner.action_generator.set_state(actions0)
        st.clear()
        wp.synchronize_device(device)

    def run(fn) -> tuple[float, list[torch.Tensor], float]:
        times = []
        for _ in range(repeats + 1):
            start()
            t0 = time.perf_counter()
            fn()
            wp.synchronize_device(device)
            times.append(time.perf_counter() - t0)
        first = [t[0].clone() for t in (st.observations, st.actions, st.values, st.log_probs)]
        return samples / min(times[1:]), first, float(st.rewards.mean())

    res: dict[str, float] = {}
    start()
    res["collect_eager"], eager_first, res["collect_eager_mean_reward"] = run(runner.collect)
    start()  # after the warm-up (the first rollout may sync once); a capture fails at the first sync
    sites = host_sync_sites(runner.collect)
    res["collect_eager_syncs"], res["collect_eager_sync_sites"] = len(sites), sites[:5]
    blocker = rollout_graph_blocker(runner)
    if blocker is not None:
        st.clear()
        return {**res, "rollout_graph_error": blocker}
    captured = CapturedRollout(runner)
    captured.eager_since_key = EAGER_ROLLOUTS  # the runner's earlier rollouts were the warm-up
    rate, graph_first, mean_reward = run(captured.run)
    st.clear()
    if captured.failed is not None:
        return {**res, "rollout_graph_error": captured.failed[:500]}
    res["collect_graph"], res["collect_graph_mean_reward"] = rate, mean_reward
    res["collect_graph_first_step_diff"] = max(
        float((a - b).abs().max()) for a, b in zip(eager_first, graph_first, strict=True)
    )
    runner.captured_rollout = captured
    return res


VIEW_OPS = frozenset(
    {
        "aten::select",
        "aten::slice",
        "aten::view",
        "aten::unsqueeze",
        "aten::squeeze",
        "aten::expand",
        "aten::expand_as",
        "aten::broadcast_tensors",
        "aten::unbind",
        "aten::t",
        "aten::numpy_T",
        "aten::transpose",
        "aten::as_strided",
        "aten::alias",
        "aten::detach",
        "aten::reshape",
        "aten::empty",
        "aten::empty_like",
        "aten::lift_fresh",
        "aten::to",
        "aten::_to_copy",
    }
)
"""torch ops that launch nothing themselves (views, allocations, ``to`` without a change), left out of the CPU's
count unless they copy (``_launches``: ``to`` a new dtype, ``reshape`` of a strided tensor)."""


def launches_per_step(runner: OnPolicyRunner, device: str) -> float:
    """Device work one eager rollout (``collect``) launches per env step (``count_launches``). A small rollout's
    device time is this count times a few microseconds, graph or not (docs/archive/benchmarks.md)."""
    n = count_launches(runner.collect, device)
    runner.storage.clear()
    return n / runner.storage.num_steps


def count_launches(fn, device: str) -> int:
    """Device work ``fn()`` launches: on CUDA every kernel, copy and fill the profiler's CUPTI trace holds (Warp's
    kernels too); on the CPU the top-level torch ops that would launch one on a GPU (Warp's launches not
    counted)."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    cuda = device.startswith("cuda")
    with profile(activities=[ProfilerActivity.CUDA if cuda else ProfilerActivity.CPU]) as prof:
        fn()
        wp.synchronize_device(device)
    if cuda:
        return sum(1 for e in prof.events() if e.device_type == DeviceType.CUDA)
    return sum(
        1 for e in prof.events() if e.name.startswith("aten::") and not _inside_aten(e) and _launches(e)
    )


def _inside_aten(event) -> bool:
    parent = event.cpu_parent
    return parent is not None and parent.name.startswith("aten::")


def _launches(event) -> bool:
    """Whether a top-level torch op would launch device work: any op outside ``VIEW_OPS``, or one of them that
    copies data somewhere below it."""
    return event.name not in VIEW_OPS or _copies(event)


def _copies(event) -> bool:
    return any(child.name == "aten::copy_" or _copies(child) for child in event.cpu_children)


def iteration_rate(runner: OnPolicyRunner, device: str, iterations: int, samples: int) -> float:
    """Env-steps/s of ``iterations`` more training iterations of ``runner`` (``samples`` env-steps each)."""
    t0 = time.perf_counter()
    runner.cfg.iterations = runner.iteration + iterations
    runner.learn()
    wp.synchronize_device(device)
    return samples * iterations / (time.perf_counter() - t0)


def task_run(cfg: BenchRolloutConfig, device: str):
    """(env, PPOConfig) of one run of the task, as its train app sets them up."""
    if cfg.task == "drone":
        from apps.train_drone import drone_ppo
        from sim.drone.env import DroneEnvConfig, DroneRacingEnv

        return DroneRacingEnv(DroneEnvConfig(), cfg.num_envs, cfg.track, device), drone_ppo()
    from apps.train_quadruped import quadruped_ppo
    from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig

    return QuadrupedEnv(QuadrupedEnvConfig(), cfg.num_envs, device), quadruped_ppo()


def bench_pack(cfg: BenchRolloutConfig, device: str) -> dict[str, float]:
    """A pack of ``cfg.pack_runs`` runs of ``cfg.pack_methods`` (seeds 0..R-1), set up as ``apps.train_pack``
    sets up a grid's pack, after one warm-up iteration: ``pack_launches_per_step`` (its eager rollout),
    ``pack_collect_eager``
    and, on CUDA, ``pack_collect_graph`` [env-steps/s of all runs: the rollout's device work, best of
    ``cfg.iterations``], or ``pack_rollout_graph_error``."""
    from apps.train_pack import PackConfig, build_pack, run_config
    from tasks import get_task

    task = get_task(cfg.task)
    with tempfile.TemporaryDirectory() as out:
        names = dealt_runs(list(cfg.pack_methods), cfg.pack_runs)
        pack_cfg = PackConfig(
            task=cfg.task, runs=names, out=Path(out), iterations=1, device=device, progress=False
        )
        flags = ["--num-envs", str(cfg.num_envs), "--eval-every", "0", "--rollout-graph"]
        flags += ["--track", cfg.track] if cfg.task == "drone" else []
        cfgs = [run_config(task, pack_cfg, name, flags) for name in names]
        for c in cfgs:
            task.prepare(c, device)
        pack = build_pack(task, cfgs, device, progress=False)
        pack.learn()  # warm-up: compiles, sets up cuBLAS; the graph's warm-up rollout
        samples = pack.storage.num_steps * pack.env.num_envs

        def cleared(result):  # the runs' storages emptied after a rollout that filled them
            for runner in pack.runners:
                runner.storage.clear()
            return result

        def rate(fn) -> float:
            times = []
            for _ in range(cfg.iterations + 1):  # the first: a capture, or a graph's first launch
                t0 = time.perf_counter()
                fn()
                wp.synchronize_device(device)
                times.append(cleared(time.perf_counter() - t0))
            return samples / min(times[1:])

        launches = count_launches(pack.collect, device) / pack.storage.num_steps
        res = {
            "pack_runs": cfg.pack_runs,
            "pack_methods": " ".join(cfg.pack_methods),
            "pack_launches_per_step": launches,
            "pack_collect_eager": rate(pack.collect),
        }
        sites = cleared(host_sync_sites(pack.collect))
        res["pack_collect_eager_syncs"], res["pack_collect_eager_sync_sites"] = len(sites), sites[:5]
        if cfg.profile is not None:
            from apps.bench.profiling import profile_pack_collect, profile_pack_iteration

            phases = cleared(profile_pack_collect(pack, device, cfg.profile, "pack_collect"))
            phases.update(profile_pack_iteration(pack, device, cfg.profile, "pack_iteration"))
            res.update({f"pack_{k}": v for k, v in phases.items()})
        if pack.captured is not None:
            pack.captured.eager_since_key = EAGER_ROLLOUTS  # the eager rollouts above were its warm-up
            res["pack_collect_graph"] = rate(pack.captured.run)
            if pack.captured.failed is not None:
                res.pop("pack_collect_graph")
                res["pack_rollout_graph_error"] = pack.captured.failed[:500]
        pack.close()
    return res


def bench(cfg: BenchRolloutConfig, device: str) -> dict[str, float]:
    """The rollout's device work eagerly and replayed from one CUDA graph, from the same state: seconds and
    launches of each."""
    env, ppo = task_run(cfg, device)
    samples = ppo.num_steps_per_env * cfg.num_envs
    res: dict[str, float] = {
        "task": cfg.task,
        "num_envs": cfg.num_envs,
        "steps_per_rollout": ppo.num_steps_per_env,
    }
    with tempfile.TemporaryDirectory() as out:
        runner = OnPolicyRunner(
            env,
            ppo,
            RunnerConfig(iterations=10**6, eval_every=0, save_every=10**6, progress=False),
            Path(out),
        )
        runner.cfg.iterations = 1
        runner.learn()  # warm-up: compiles, sets up cuBLAS, captures the update graph on CUDA
        wp.synchronize_device(device)
        res["launches_per_step"] = launches_per_step(runner, device)
        res["iteration"] = iteration_rate(runner, device, cfg.iterations, samples)
        res.update(compare_rollouts(runner, device, samples))
        if runner.captured_rollout is not None:
            res["iteration_rollout_graph"] = iteration_rate(runner, device, cfg.iterations, samples)
        runner.close_logs()
    if cfg.pack_runs > 0:
        res.update(bench_pack(cfg, device))
    return res


def validate(cfg: BenchRolloutConfig) -> None:
    """A one-line ValueError for counts the bench cannot run, before anything compiles."""
    if cfg.num_envs <= 0 or cfg.iterations <= 0 or cfg.pack_runs < 0:
        raise ValueError(
            f"need num_envs, iterations >= 1 and pack_runs >= 0, got {cfg.num_envs}, "
            f"{cfg.iterations}, {cfg.pack_runs}"
        )
    check_methods(cfg.pack_methods)
    if cfg.profile is not None and cfg.pack_runs == 0:
        raise ValueError("--profile profiles the pack's rollout: it needs --pack-runs R")


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: the figures printed and written as JSON to --out."""
    cfg = cli(BenchRolloutConfig, argv)
    try:
        validate(cfg)
    except ValueError as e:
        sys.exit(f"error: {e}")
    device = resolve_device(cfg.device)
    name = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
    res = bench(cfg, device)
    print(f"device {device} ({name}); {cfg.task}, {cfg.num_envs} envs; env-steps/s")
    for k, v in res.items():
        print(f"  {k:34} {v:,.6g}" if isinstance(v, float) else f"  {k:34} {v}")
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.out, {"device": device, "name": name, "results": [res]})


if __name__ == "__main__":
    main()
