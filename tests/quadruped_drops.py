"""What the quadruped's contact-option tests share: two robots on a flat field, one dropped upright in its default
pose and one on its back, stepped with zero actions."""

import numpy as np
import torch


def still_env(**options):
    """Two ANYmal on one flat tile, no noise, pushes or randomisation, with the ``QuadrupedEnvConfig`` options
    given (the contact options under test)."""
    from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig
    from sim.quadruped.terrain import TerrainConfig

    still = {"spawn": "validation", "noise_level": 0.0, "push_interval_s": 0.0, "friction_range": (1.0, 1.0)}
    still |= {"added_mass_range": (0.0, 0.0), "random_initial_episode_length": False}
    field = TerrainConfig(num_rows=1, types=("flat",), border_size=2.0)
    return QuadrupedEnv(QuadrupedEnvConfig(**still, **options, terrain=field), 2, "cpu", seed=0)


def drop_upright_and_on_its_back(env, steps: int = 40) -> tuple[np.ndarray, bool]:
    """Robot 0 dropped upright from 0.62 m, robot 1 on its back from 0.25 m, then ``steps`` policy steps of zero
    actions, robot 0's episode never ending. Returns robot 0's base height after each step [m] and whether robot
    1's episode ended on a fall."""
    from sim.quadruped import kernels as K
    from sim.quadruped.env import DEFAULT_JOINT_ANGLES

    c = env.terrain.tile_center(0, 0)
    states = env.capture()
    states[:, : K.S_TASK] = 0.0
    states[:, 0:3] = torch.tensor([c[0], c[1], c[2] + 0.62])
    states[:, 6] = 1.0  # upright: (x, y, z, w) = (0, 0, 0, 1)
    states[1, 0:3] = torch.tensor([c[0], c[1], c[2] + 0.25])
    states[1, 3:7] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # on its back: 180 degrees about x
    states[:, 7:19] = torch.tensor(DEFAULT_JOINT_ANGLES)
    env.restore(states, torch.ones(2, dtype=torch.bool))
    heights, fell = [], False
    for _ in range(steps):
        env.step(torch.zeros(2, K.NUM_JOINTS))
        assert not bool(env.dones[0])
        heights.append(float(env.capture()[0, 2]))
        fell |= bool(env.dones[1]) and int(env.outcome[1]) == K.OUTCOME_FALL
    return np.array(heights), fell
