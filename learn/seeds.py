"""Where each random stream of a run starts, from the run's ``--seed``: one table instead of offsets written into
each module. The values are those the runs in docs/data were trained with; changing one changes every run."""

RANK_STRIDE = 1000
"""torchrun rank r trains its envs from seed + r * RANK_STRIDE: the ranks explore different episodes."""
EVAL_ENVS = 10_000
"""The validation envs draw from seed + EVAL_ENVS: other episodes than the training envs'."""
ISB_HOST = 7919
"""The ISB's CPU generator (selection, k-means seeding draws)."""
ISB_DEVICE = 104_729
"""The ISB's generator on the training device."""
PROJECTION = 15_485_863
"""The CL-Buffer's projection net's initial weights (not the global RNG's state)."""


def rank_seed(seed: int, rank: int) -> int:
    """The env seed of torchrun rank ``rank`` of a run seeded ``seed``."""
    return seed + RANK_STRIDE * rank


def eval_seed(seed: int) -> int:
    """The validation envs' seed of a run seeded ``seed``."""
    return seed + EVAL_ENVS
