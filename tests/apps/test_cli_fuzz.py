"""Fuzzed command lines (hypothesis): random bad values, mixed with random other flags, for every CLI. Each must end
with a non-zero exit and one ``error:`` line -- never a traceback -- and leave an existing run directory untouched.
Only values rejected before any env is built are drawn, so no example compiles or trains."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apps.train_drone import DroneTrainConfig
from learn.config import save_config

NON_NUMBERS = st.sampled_from(["", "abc", "1e", "--", "0x", "None", "[]", "1,2", "ünï"])
NEGATIVE = st.integers(max_value=-1).map(str) | st.floats(max_value=-1e-6, allow_nan=False).map(repr)
NOT_POSITIVE = st.integers(max_value=0).map(str) | NEGATIVE | st.sampled_from(["nan", "-inf", "inf"])
# flag -> values that must be rejected (for both training apps unless the flag is task-specific)
# (--num-envs: the quadruped's is optional, where "None" means its default -- a valid value)
BAD_TRAIN = {
    "--num-envs": NOT_POSITIVE | NON_NUMBERS.filter(lambda s: s != "None"),
    "--iterations": NOT_POSITIVE | NON_NUMBERS,
    "--save-every": st.integers(max_value=0).map(str),
    "--eval-every": st.integers(max_value=-1).map(str),
    "--isb-prob": st.floats(min_value=1.0001, allow_nan=False, allow_infinity=False).map(repr) | NEGATIVE,
    "--isb-size": st.integers(max_value=0).map(str),
    "--buffer": st.sampled_from(["", "cl2", "CL", "0"]),
    "--ppo.learning-rate": NOT_POSITIVE,
    "--ppo.gamma": st.sampled_from(["0", "1.5", "-0.1", "nan"]),
    "--ppo.num-minibatches": st.integers(max_value=0).map(str),
    "--ppo.init-std": NOT_POSITIVE,
    "--device": st.sampled_from(["gpu", "cuda:7", "tpu", ""]),
    "--seed": NEGATIVE | NON_NUMBERS,
}
BAD_TASK = {
    "drone": {
        "--env.quad.mass": NOT_POSITIVE,
        "--env.quad.motor-tau": NOT_POSITIVE,
        "--env.laps": NOT_POSITIVE,
        "--track": st.sampled_from(["", "nowhere", "SPLIT_S"]),
    },
    "quadruped": {
        "--env.sim-dt": NOT_POSITIVE,
        "--env.decimation": NOT_POSITIVE,
        "--env.spawn": NON_NUMBERS,
        "--env.actuator": st.sampled_from(["lstm", "PD", ""]),
        "--env.terrain.num-rows": NOT_POSITIVE,
    },
}
# harmless flags with valid values, mixed in at random (they must not rescue a bad command line)
HARMLESS = [
    ["--seed", "3"],
    ["--no-progress"],
    ["--eval-every", "0"],
    ["--isb-prob", "0.5"],
    ["--ppo.entropy-coef", "0.0"],
    ["--device", "cpu"],
]
GOOD = st.sampled_from(HARMLESS)


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_one_line_error(main, argv):
    """main(argv) exits with one error line; reaching the work after validation (where train() turns to Warp)
    fails the test at once instead of training."""
    from unittest import mock

    reached = AssertionError(f"accepted and started training: {argv}")
    with mock.patch("apps.common.quiet_warp", side_effect=reached), pytest.raises(SystemExit) as e:
        main(argv)
    message = e.value.code
    assert isinstance(message, str) and message.startswith("error: ") and "\n" not in message.strip(), (
        argv,
        message,
    )


@st.composite
def train_argv(draw, task):
    bad = {**BAD_TRAIN, **BAD_TASK[task]}
    flags = draw(st.lists(st.sampled_from(sorted(bad)), min_size=1, max_size=3, unique=True))
    argv = [tok for f in flags for tok in (f, draw(bad[f]))]
    for good in draw(st.lists(GOOD, max_size=2)):
        if good[0] not in flags:
            argv += good
    return draw(st.permutations([argv[i : i + 2] for i in range(0, len(argv), 2)]))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A drone run directory as training leaves it (config + metrics; no checkpoint: nothing may touch it)."""
    d = tmp_path_factory.mktemp("run")
    save_config(DroneTrainConfig(out=d), d / "config.json")
    (d / "metrics.jsonl").write_text('{"iteration": 1}\n')
    return d


FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("task", ["drone", "quadruped"])
@FAST
@given(data=st.data())
def test_fuzzed_training_command_lines(task, data, run_dir):
    from apps.train_drone import main as drone
    from apps.train_quadruped import main as quadruped

    before = snapshot(run_dir)
    pairs = data.draw(train_argv(task))
    argv = [tok for pair in pairs for tok in pair]
    if data.draw(st.booleans()):
        argv += ["--out", str(run_dir)]
    assert_one_line_error(drone if task == "drone" else quadruped, argv)
    assert snapshot(run_dir) == before


@FAST
@given(
    flag=st.sampled_from(["--episodes", "--seed"]),
    value=NON_NUMBERS | st.integers(max_value=0).map(str),
    where=st.sampled_from(["run", "missing"]),
)
def test_fuzzed_play_and_export(flag, value, where, run_dir, tmp_path_factory):
    from apps.export import main as export
    from apps.play import main as play

    before = snapshot(run_dir)
    target = str(run_dir if where == "run" else run_dir / "nowhere")
    if flag == "--episodes" or where == "missing":
        assert_one_line_error(play, [target, flag, value])
    assert_one_line_error(export, [str(run_dir / "nowhere")])
    assert_one_line_error(export, [target, "--bogus", value])
    assert snapshot(run_dir) == before


@FAST
@given(
    flag=st.sampled_from(["--task", "--methods", "--seeds", "--parallel", "--iterations"]),
    value=st.sampled_from(["", "abc", "-1", "0", "cl+nope", "bogus"]),
)
def test_fuzzed_experiment(flag, value, tmp_path_factory):
    from apps.experiment import main as experiment

    if flag == "--seeds" and value == "0":
        value = "abc"
    out = tmp_path_factory.mktemp("grid")
    argv = [flag, value, "--out", str(out), "--dry-run"]
    if flag == "--methods" and value == "":
        argv = ["--methods", "cl+nope", "--out", str(out), "--dry-run"]
    assert_one_line_error(experiment, argv)
    assert not any(out.iterdir())
