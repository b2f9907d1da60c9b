"""k-means started from given centres (``init``, the ISB's ``kmeans_warm_start``): it starts there, through the
graph steps as eagerly, side by side as alone, and refuses centres of another shape."""

import pytest
import torch

from apps.bench.kmeans import blobs
from buffer.kmeans import CHECK_EVERY, KMeansGraphs, KMeansRequest, kmeans, kmeans_many


@pytest.fixture(scope="module")
def points():
    return blobs(2000, 8, 16, 0, "cpu")


def test_from_its_own_converged_centres_it_stops_after_the_first_check(points):
    """Seeded, the clustering takes several checks to converge; started from that result's centres it stops at
    the first check (``CHECK_EVERY`` iterations) with the same centres, to the tolerance's scale."""
    cold = kmeans(points, 16, torch.Generator().manual_seed(1), spherical=True)
    assert cold.iterations >= 3 * CHECK_EVERY
    warm = kmeans(points, 16, torch.Generator().manual_seed(1), spherical=True, init=cold.centers)
    assert warm.iterations == CHECK_EVERY
    torch.testing.assert_close(warm.centers, cold.centers, rtol=0, atol=1e-2)
    assert warm.inertia <= cold.inertia * (1 + 1e-4)


def test_a_warm_start_through_the_graph_steps_and_side_by_side_gives_its_numbers_alone(points):
    init = torch.nn.functional.normalize(points[:16] + 0.1, dim=1)
    alone = kmeans(points, 16, torch.Generator().manual_seed(2), spherical=True, init=init)
    graphs = KMeansGraphs(capture=False)
    for _ in range(
        2
    ):  # the problem's first fit, then one its graphs hold ready (side by side in kmeans_many)
        req = KMeansRequest(
            points, 16, torch.Generator().manual_seed(2), spherical=True, graphs=graphs, init=init
        )
        (got,) = kmeans_many([req])
        assert got.iterations == alone.iterations
        torch.testing.assert_close(got.centers, alone.centers, rtol=0, atol=0)
        torch.testing.assert_close(got.labels, alone.labels, rtol=0, atol=0)
    seeded = kmeans(points, 16, torch.Generator().manual_seed(2), spherical=True, graphs=graphs)
    assert not torch.equal(
        seeded.centers, alone.centers
    )  # a seeded problem of the same size is another problem


@pytest.mark.parametrize(
    ("init", "n_init", "message"),
    [
        (torch.zeros(15, 8), 1, r"init must be \(16, 8\) with n_init 1, got \(15, 8\)"),
        (torch.ones(16, 8), 2, r"init must be \(16, 8\) with n_init 1"),
        (torch.full((16, 8), float("nan")), 1, "initial centres contain NaN"),
    ],
)
def test_bad_initial_centres_are_one_line_errors(points, init, n_init, message):
    with pytest.raises(ValueError, match=message):
        kmeans(points, 16, torch.Generator().manual_seed(0), spherical=True, n_init=n_init, init=init)
