"""Query pruning (`pruning`, NetworkMatcher's `prune_query`): the matchable share, the
kept keypoints and the mapping back against numpy loops; the pruned matcher against a
second pass built here in numpy on the keypoints numpy picks, in the plain and the
shared-query (top-k) layouts; no pruning when K covers the bucket;
bad K refused."""
import argparse

import jax
import numpy as np
import pytest

from a2gnn_jax import cli, evaluation
from a2gnn_jax.inference import pruning
from a2gnn_jax.network import model as model_lib
from helpers import CONFIGS, M_MAX, N_MAX, SIZES, make_sample, one_query_against_three, \
    pad_batch, random_params


def _random_plan(rng, mask3d, mask2d):
    """(B, N+1, M+1) non-negative plan, zero on padded rows and columns."""
    batch, n3d = mask3d.shape
    n2d = mask2d.shape[1]
    plan = rng.uniform(0.0, 1.0, (batch, n3d + 1, n2d + 1))
    rows = np.concatenate([mask3d, np.ones((batch, 1), bool)], axis=1)
    columns = np.concatenate([mask2d, np.ones((batch, 1), bool)], axis=1)
    return np.where(rows[:, :, None] & columns[:, None, :], plan, 0.0).astype(np.float32)


def _masks(valid2d, valid3d, m_max, n_max):
    return (np.arange(m_max)[None] < np.asarray(valid2d)[:, None],
            np.arange(n_max)[None] < np.asarray(valid3d)[:, None])


@pytest.mark.parametrize("valid2d, valid3d", [([7, 12], [9, 5]), ([12, 12], [10, 10])])
def test_matchable_share_is_the_columns_mass_outside_the_dustbin(valid2d, valid3d):
    rng = np.random.default_rng(0)
    mask2d, mask3d = _masks(valid2d, valid3d, 12, 10)
    plan = _random_plan(rng, mask3d, mask2d)
    share = np.asarray(pruning.matchable_share(plan, mask2d))
    for b in range(2):
        for m in range(12):
            if not mask2d[b, m]:
                assert share[b, m] == -1.0
                continue
            column = plan[b, :, m].astype(np.float64)
            assert share[b, m] == pytest.approx(column[:-1].sum() / column.sum(), rel=1e-5)


@pytest.mark.parametrize("keep", [10, 12, 16])
def test_most_matchable_keeps_the_largest_shares_valid_first(keep):
    rng = np.random.default_rng(1)
    valid2d = [14, 11, 16]
    mask2d, _ = _masks(valid2d, [1, 1, 1], 16, 1)
    share = np.where(mask2d, rng.permutation(48).reshape(3, 16) / 48.0, -1.0).astype(np.float32)
    indices, valid = map(np.asarray, pruning.most_matchable(share, mask2d, keep))
    assert indices.shape == valid.shape == (3, keep)
    for b, n_valid in enumerate(valid2d):
        top = np.argsort(-share[b], kind="stable")[:keep]
        real = np.sort(top[top < n_valid])
        padded = np.sort(top[top >= n_valid])
        np.testing.assert_array_equal(indices[b], np.concatenate([real, padded]))
        np.testing.assert_array_equal(valid[b], np.arange(keep) < len(real))
        assert len(real) == min(keep, n_valid)


def test_take_query_and_cells_to_query_against_loops():
    rng = np.random.default_rng(2)
    inputs = {"pts2d": rng.normal(size=(1, 9, 2)).astype(np.float32),       # shared query
              "color2d": rng.normal(size=(1, 9, 3)).astype(np.float32),
              "mask2d": np.ones((1, 9), bool),
              "pts3d": rng.normal(size=(2, 5, 2)).astype(np.float32)}
    indices = np.array([[0, 4, 7, 2], [8, 1, 3, 5]], np.int32)
    valid = np.array([[True, True, True, False], [True, True, False, False]])
    taken = pruning.take_query(inputs, indices, valid)
    for b in range(2):
        for k in range(4):
            np.testing.assert_array_equal(taken["pts2d"][b, k], inputs["pts2d"][0, indices[b, k]])
            np.testing.assert_array_equal(taken["color2d"][b, k],
                                          inputs["color2d"][0, indices[b, k]])
    np.testing.assert_array_equal(taken["mask2d"], valid)
    assert taken["pts3d"] is inputs["pts3d"]

    cells = rng.uniform(0.1, 1.0, (2, 5, 4)).astype(np.float32)
    full = np.asarray(pruning.cells_to_query(cells, indices, valid, 9))
    expected = np.zeros((2, 5, 9), np.float32)
    for b in range(2):
        for k in np.flatnonzero(valid[b]):
            expected[b, :, indices[b, k]] = cells[b, :, k]
    np.testing.assert_array_equal(full, expected)


# ----------------------------------------------------------------- the pruned matcher
KEEP = 10     # below the bucket M_MAX = 16: one sample of 12 keypoints is cut, one of 10 is not


def _numpy_pruned_reference(config, params, single, batch):
    """The pruned matcher's cells and scores, built here: pass 1, numpy's pick of the KEEP
    keypoints with the largest share of their plan column outside the dustbin, a plain
    pass on a batch holding only them (garbage padding), mapped back by a loop."""
    module = model_lib.A2GNN(config)
    keys = model_lib.required_keys(config)
    plan = np.asarray(jax.jit(lambda p, b: module.apply({"params": p}, b)["scores"])(
        params, {key: batch[key] for key in keys}), np.float64)
    cells1, scores1 = single.match(batch)
    count = len(batch["mask2d"])
    sub = {key: np.array(batch[key]) for key in batch}
    sub["pts2d"] = np.full((count, KEEP, 2), 7.0, np.float32)
    sub["color2d"] = np.full((count, KEEP, 3), 0.5, np.float32)
    sub["mask2d"] = np.zeros((count, KEEP), bool)
    kept = []
    for b in range(count):
        n_valid = int(batch["mask2d"][b].sum())
        share = plan[b, :-1, :n_valid].sum(0) / plan[b, :, :n_valid].sum(0)
        chosen = np.sort(np.argsort(-share, kind="stable")[:KEEP])
        kept.append(chosen)
        sub["pts2d"][b, :len(chosen)] = batch["pts2d"][b, chosen]
        sub["color2d"][b, :len(chosen)] = batch["color2d"][b, chosen]
        sub["mask2d"][b, :len(chosen)] = True
    cells2, scores2 = single.match(sub)
    cells, scores = cells1.copy(), scores1.copy()
    for b, chosen in enumerate(kept):
        for k, m in enumerate(chosen):
            cells[b, :, m] |= cells2[b, :, k]
            scores[b, :, m] = np.maximum(scores[b, :, m], scores2[b, :, k])
    return cells, scores, cells1


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def network(request):
    config = CONFIGS[request.param]
    params = random_params(config)
    return config, params, evaluation.NetworkMatcher(params, config, "single", threshold=0.0)


def test_pruned_matcher_unites_a_second_pass_on_the_kept_keypoints(network):
    config, params, single = network
    rng = np.random.default_rng(4)
    batch = pad_batch([make_sample(rng, n2d, n3d) for n2d, n3d in SIZES], M_MAX, N_MAX)
    pruned = evaluation.NetworkMatcher(params, config, "pruned", threshold=0.0,
                                       prune_query=KEEP)
    expected_cells, expected_scores, plain_cells = _numpy_pruned_reference(
        config, params, single, batch)
    cells, scores = pruned.match(batch)
    np.testing.assert_array_equal(cells, expected_cells)
    np.testing.assert_allclose(scores, expected_scores, atol=1e-5, rtol=1e-5)
    assert cells.sum() > plain_cells.sum()         # the second pass found other pairs
    assert not cells[:, :, SIZES[0][0]:].any() and not cells[1, :, SIZES[1][0]:].any()


def test_pruning_in_the_shared_query_layout():
    """One query against three database images (the matcher runs the query side once,
    then prunes per image): each image's cells as the numpy reference's. A2-GNN only:
    the pruning does not depend on the model kind (both are checked above), the layout
    for both in test_matcher_rolls.py."""
    config = CONFIGS["a2gnn"]
    params = random_params(config)
    single = evaluation.NetworkMatcher(params, config, "single", threshold=0.0)
    repeated, _ = one_query_against_three(7, 12)
    for key in ("pts2d", "color2d", "mask2d"):      # the same padding too, as evaluation's
        repeated[key][:] = repeated[key][:1]
    pruned = evaluation.NetworkMatcher(params, config, "pruned", threshold=0.0,
                                       prune_query=KEEP)
    assert np.shape(pruned.inputs(repeated)["pts2d"])[0] == 1      # the shared layout
    expected_cells, expected_scores, plain_cells = _numpy_pruned_reference(
        config, params, single, repeated)
    cells, scores = pruned.match(repeated)
    real = np.asarray(repeated["sample_valid"], bool)
    np.testing.assert_array_equal(cells[real], expected_cells[real])
    np.testing.assert_allclose(scores[real], expected_scores[real], atol=1e-5, rtol=1e-5)
    assert cells[real].sum() > plain_cells[real].sum()


def test_a_keep_covering_the_bucket_is_the_plain_pass(network):
    config, params, single = network
    rng = np.random.default_rng(5)
    batch = pad_batch([make_sample(rng, n2d, n3d) for n2d, n3d in SIZES], M_MAX, N_MAX)
    wide = evaluation.NetworkMatcher(params, config, "wide", threshold=0.0, prune_query=M_MAX)
    np.testing.assert_array_equal(wide.match(batch)[0], single.match(batch)[0])


@pytest.mark.parametrize("keep", [5, -1, 2.5, True, 9])
def test_bad_keep_is_refused(network, keep):
    config, params, _ = network
    with pytest.raises(ValueError, match="query pruning keep"):
        evaluation.NetworkMatcher(params, config, "x", prune_query=keep)


def test_cli_refuses_a_keep_below_the_models_minimum():
    parser = argparse.ArgumentParser()
    cli.add_prune_query_argument(parser)
    assert parser.parse_args(["--prune-query", "256"]).prune_query == 256
    assert parser.parse_args([]).prune_query == 0
    with pytest.raises(SystemExit):
        parser.parse_args(["--prune-query", "4"])
