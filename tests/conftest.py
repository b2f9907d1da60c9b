import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("WARP_LOG_LEVEL", "warning")

import pytest
import torch
import warp as wp

wp.config.quiet = True
wp.init()


@pytest.fixture
def side_by_side_calls(monkeypatch) -> list[int]:
    """How many problems each of ``buffer.kmeans.kmeans_many``'s side-by-side fits held (calls with none left out;
    every ``_fit`` of one problem alone is a ``_fit_side_by_side`` too, and is not counted)."""
    import buffer.kmeans as km

    calls, fit = [], km._fit_side_by_side

    def spy(problems, *args):
        if problems and sys._getframe(1).f_code.co_name == "kmeans_many":
            calls.append(len(problems))
        return fit(problems, *args)

    monkeypatch.setattr(km, "_fit_side_by_side", spy)
    return calls


@pytest.fixture(
    params=[
        "cpu",
        pytest.param(
            "cuda",
            marks=[
                pytest.mark.gpu,
                pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
            ],
        ),
    ]
)
def device(request) -> str:
    """The device of a device-parametrised test (Newton's style): the CPU in every tier; CUDA, where the graph
    paths record and replay, under ``pytest -m gpu`` on a GPU machine."""
    return request.param
