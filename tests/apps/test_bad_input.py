"""Physical and task parameters no robot has are one-line errors naming the field, before anything is built."""

import pytest

DRONE = [
    ("--env.quad.mass", "0", "env.quad.mass"),
    ("--env.quad.mass", "-1", "env.quad.mass"),
    ("--env.quad.motor-tau", "0", "env.quad.motor_tau"),
    ("--env.quad.policy-dt", "0", "env.quad.policy_dt"),
    ("--env.quad.policy-dt", "nan", "env.quad.policy_dt"),
    ("--env.quad.inertia", "0.0025 0 0.0043", "inertia"),
    ("--env.quad.motor-thrust-max", "1.0", "hover"),
    ("--env.episode-length-s", "0", "env.episode_length_s"),
    ("--env.laps", "0", "env.laps"),
    ("--env.start-pos-noise", "-0.1", "env.start_pos_noise"),
]
QUADRUPED = [
    ("--env.sim-dt", "0", "env.sim_dt"),
    ("--env.decimation", "0", "env.decimation"),
    ("--env.kp", "-1", "env.kp"),
    ("--env.terrain.tile-size", "8.05", "env.terrain.tile_size"),
    ("--env.friction-range", "1 0.5", "friction_range"),
    ("--env.rewards.torques", "nan", "env.rewards.torques"),
    ("--env.njmax", "0", "env.njmax"),
    ("--env.terrain.platform-size", "9", "platform_size"),
    ("--env.episode-length-s", "-1", "episode_length_s"),
    ("--env.impratio", "0", "env.impratio"),
    ("--env.terrain.border-size", "-1", "border_size"),
    ("--env.terrain.horizontal-scale", "0", "horizontal_scale"),
]


@pytest.mark.parametrize("flag, value, field", DRONE)
def test_bad_drone_parameter_is_a_one_line_error(flag, value, field, capsys):
    from apps.train_drone import main

    with pytest.raises(SystemExit, match=rf"^error: .*{field}"):
        main(["--device", "cpu", flag, *value.split()])


@pytest.mark.parametrize("flag, value, field", QUADRUPED)
def test_bad_quadruped_parameter_is_a_one_line_error(flag, value, field):
    from apps.train_quadruped import main

    with pytest.raises(SystemExit, match=rf"^error: .*{field}"):
        main(["--device", "cpu", flag, *value.split()])
