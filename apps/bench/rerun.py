"""Cost of the Rerun training recording: ``python -m apps.bench.rerun [--task drone|quadruped] [--rerun-every 10]``.

Trains the task with the CL-Buffer and a recording, timing every ``on_iteration`` call of the recorder against
the iteration time (rollout + update). Prints the recorder's amortised share and the one-off cost of logging the
static scene (the quadruped's terrain mesh).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory

from buffer.isb import InitialStateBuffer
from learn.config import cli
from learn.io import write_json
from learn.runner import OnPolicyRunner, RunnerConfig
from sim.protocol import resolve_device
from tasks import get_task
from viz.training import TrainingRecorder


@dataclass(kw_only=True)
class BenchRerunConfig:
    """What the recording bench trains: the task, device, env count, iterations and how often the recorder
    logs."""

    task: str = "drone"
    """A task of the registry (tasks): drone | quadruped."""
    device: str = "cpu"
    num_envs: int = 100
    iterations: int = 30
    rerun_every: int = 10
    play_envs: int = 4
    """Then the cost of a play recording (``apps.play --rerun``: trajectories and these envs' bodies at every
    step) against the same episodes unrecorded; 0 skips it."""
    out: Path | None = None


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: the recorder's share of an iteration and the scene's one-off cost, printed and written
    to --out."""
    cfg = cli(BenchRerunConfig, argv)
    try:
        device = resolve_device(cfg.device)
        task = get_task(cfg.task)
        run = task.config(device=device, num_envs=cfg.num_envs, eval_every=0)  # the task's PPO and buffer
        run.isb.buffer, run.isb.isb_log_every = "cl", 0
        task.prepare(run, device)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    env, _ = task.make_envs([run], device, (0,), False)
    with TemporaryDirectory() as tmp:
        hooks = InitialStateBuffer(run.isb, env, None, gamma=run.ppo.gamma, lam=run.ppo.lam)
        runner = OnPolicyRunner(
            env,
            run.ppo,
            RunnerConfig(iterations=cfg.iterations, eval_every=0, save_every=10**9, progress=False),
            Path(tmp),
            hooks=hooks,
        )
        t0 = time.perf_counter()
        recorder = TrainingRecorder(
            Path(tmp) / "bench.rrd", env, hooks, runner.storage, every=cfg.rerun_every
        )
        scene_ms = 1e3 * (time.perf_counter() - t0)
        rec_s, it_s = [], []

        def timed(record):
            t0 = time.perf_counter()
            recorder.on_iteration(record)
            rec_s.append(time.perf_counter() - t0)
            it_s.append(record["time/rollout_s"] + record["time/update_s"])

        runner.learn(on_iteration=timed)
        recorder.close()
        size = (Path(tmp) / "bench.rrd").stat().st_size
        play = (
            play_cost(task, run, runner.policy, cfg.play_envs, device, Path(tmp)) if cfg.play_envs > 0 else {}
        )
    res = {
        "task": cfg.task,
        "device": device,
        "scene_ms": scene_ms,
        "rerun_every": cfg.rerun_every,
        "recorder_ms_per_iteration": 1e3 * sum(rec_s) / len(rec_s),
        "iteration_ms": 1e3 * sum(it_s) / len(it_s),
        "share": sum(rec_s) / sum(it_s),
        "rrd_bytes": size,
        **play,
    }
    print(json.dumps(res))
    if cfg.out is not None:
        write_json(cfg.out, res)


def play_cost(task, run, policy, envs: int, device: str, tmp: Path) -> dict:
    """Seconds of ``envs`` first episodes played without a recording and with ``apps.play``'s (its bodies on every
    env), from the same starts; the recording's share of the unrecorded time."""
    from apps.play import record_episodes
    from learn.evaluate import evaluate_first_episodes

    policy.eval()
    env = task.make_play_env(run, envs, device, 0)
    start = env.state_dict() if hasattr(env, "state_dict") else None
    t0 = time.perf_counter()
    evaluate_first_episodes(env, policy)
    plain = time.perf_counter() - t0
    if start is not None:
        env.load_state_dict(start)
    t0 = time.perf_counter()
    record_episodes(env, policy, tmp / "play.rrd", bodies=envs)
    recorded = time.perf_counter() - t0
    return {
        "play_envs": envs,
        "play_s": plain,
        "play_recorded_s": recorded,
        "play_share": recorded / plain - 1,
        "play_rrd_bytes": (tmp / "play.rrd").stat().st_size,
    }


if __name__ == "__main__":
    main()
