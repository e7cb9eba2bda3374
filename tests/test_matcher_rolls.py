"""NetworkMatcher's query rolls (test-time augmentation): the union over the angles
against single passes on keypoints rotated here in closed form, the rotation's
direction, the plain pass for one angle 0, and refused angle lists. Both model kinds,
the plain and the shared-query (top-k) layouts."""
import numpy as np
import pytest

from a2gnn_jax import evaluation
from helpers import CONFIGS, SIZES, M_MAX, N_MAX, make_sample, one_query_against_three, \
    pad_batch, random_params


def _rotated(batch: dict, angle_deg: float) -> dict:
    """The batch with its query keypoints rotated counter-clockwise by the angle."""
    a = np.radians(angle_deg)
    x, y = batch["pts2d"][..., 0], batch["pts2d"][..., 1]
    rotated = np.stack([np.cos(a) * x - np.sin(a) * y, np.sin(a) * x + np.cos(a) * y], -1)
    return {**batch, "pts2d": rotated.astype(np.float32)}


def _batches(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    plain = pad_batch([make_sample(rng, n2d, n3d) for n2d, n3d in SIZES], M_MAX, N_MAX)
    return {"plain": plain, "shared_query": one_query_against_three(seed, 12)[0]}


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def network(request):
    """(config, params, the single-pass matcher: compiled once per shape, shared)."""
    config = CONFIGS[request.param]
    params = random_params(config)
    return config, params, evaluation.NetworkMatcher(params, config, "single", threshold=0.0)


@pytest.mark.parametrize("layout", ["plain", "shared_query"])
def test_union_of_the_rolled_passes(network, layout):
    config, params, single = network
    rolls = (-20.0, 0.0, 20.0)
    batch = _batches(4)[layout]
    rolled = evaluation.NetworkMatcher(params, config, "rolled", threshold=0.0,
                                       query_rolls_deg=rolls)
    passes = [single.match(_rotated(batch, angle)) for angle in rolls]
    expected_cells = np.logical_or.reduce([cells for cells, _ in passes])
    expected_scores = np.max([scores for _, scores in passes], axis=0)
    cells, scores = rolled.match(batch)
    np.testing.assert_array_equal(cells, expected_cells)
    np.testing.assert_allclose(scores, expected_scores, atol=1e-5, rtol=1e-5)
    # The passes disagree (the network is not roll-invariant), so the union adds cells.
    assert cells.sum() > max(cells_k.sum() for cells_k, _ in passes)


def test_a_roll_undoes_the_opposite_rotation(network):
    """Rolled by -30 deg, a query whose keypoints were turned by +30 deg is the original."""
    config, params, single = network
    batch = _batches(5)["plain"]
    back = evaluation.NetworkMatcher(params, config, "back", threshold=0.0,
                                     query_rolls_deg=(-30.0,))
    expected, _ = single.match(batch)
    cells, _ = back.match(_rotated(batch, 30.0))
    assert expected.any()
    np.testing.assert_array_equal(cells, expected)


def test_one_roll_of_zero_is_the_plain_pass(network):
    config, params, plain = network
    batch = _batches(6)["plain"]
    zero = evaluation.NetworkMatcher(params, config, "zero", threshold=0.0, query_rolls_deg=[0])
    np.testing.assert_array_equal(zero.match(batch)[0], plain.match(batch)[0])
    assert zero.query_rolls_deg == (0.0,) and plain.query_rolls_deg == ()


@pytest.mark.parametrize("rolls", [(0.0, 0.0), (float("nan"),), (5.0, float("inf"))])
def test_bad_roll_lists_are_refused(network, rolls):
    config, params, _ = network
    with pytest.raises(ValueError, match="query rolls"):
        evaluation.NetworkMatcher(params, config, "x", query_rolls_deg=rolls)

