"""Mutual assignment and pair slots: against the reference fixtures and a numpy
brute force of the reference rule written here (fallback, ties, padding).

Compilation dominates the run time, so the tests call module-level jitted
wrappers on a few shared padded shapes; padding the smaller cases also
exercises the masks.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import matching
from conftest import require_shared
from helpers import pad_dustbin_matrix

mutual_assignment = jax.jit(matching.mutual_assignment, static_argnames=("fallback_max",))
scatter_pair_values = jax.jit(matching.scatter_pair_values, static_argnames=("n3d", "n2d"))

# Cases are named "<2D points>x<3D points>". The default ones are padded to the
# largest (257 3D x 300 2D points, which therefore runs unpadded); the 1024x1024
# case shows nothing the 300x257 one does not, at many times the cost.
FIXTURE_N3D, FIXTURE_N2D = 257, 300
CASES = ([("parity", c, 12) for c in ["10x12", "37x45", "128x128", "300x257"]]
         + [pytest.param("parity", "1024x1024", 12, marks=pytest.mark.slow)]
         + [("parity_gomatch", c, 4) for c in ["10x12", "37x45", "128x128", "300x257"]])

# Shared shape of the synthetic batches (two samples of at most 40 x 33 points).
SMALL_N3D, SMALL_N2D = 44, 36


def brute_force_assignment(scores: np.ndarray, fallback_max: int) -> np.ndarray:
    """The reference rule on one unpadded (n3d+1, n2d+1) matrix, by explicit loops."""
    n3d, n2d = scores.shape[0] - 1, scores.shape[1] - 1
    inner = scores[:n3d, :n2d]
    row_pairs = {(i, int(np.argmax(inner[i]))) for i in range(n3d)}
    col_pairs = {(int(np.argmax(inner[:, j])), j) for j in range(n2d)}
    mutual = row_pairs & col_pairs
    chosen = mutual if len(mutual) > fallback_max else row_pairs | col_pairs
    mask = np.zeros(scores.shape, bool)
    for i, j in chosen:
        mask[i, j] = True
    for i in range(n3d):
        mask[i, n2d] = mask[i, :n2d].sum() != 1
    for j in range(n2d):
        mask[n3d, j] = mask[:n3d, j].sum() != 1
    return mask


def masks(sizes3d, sizes2d, n3d_max, n2d_max):
    return (jnp.asarray(np.arange(n3d_max)[None] < np.asarray(sizes3d)[:, None]),
            jnp.asarray(np.arange(n2d_max)[None] < np.asarray(sizes2d)[:, None]))


def valid_pairs(assignment, b):
    valid = np.asarray(assignment.pair_valid)[b]
    return list(zip(np.asarray(assignment.pair_i3d)[b][valid].tolist(),
                    np.asarray(assignment.pair_i2d)[b][valid].tolist()))


@pytest.mark.parametrize("fixture,case,fallback_max", CASES)
def test_mutual_mask_and_pairs_match_fixture(fixture, case, fallback_max):
    data = np.load(require_shared(fixture) / f"case_{case}.npz")
    n3d, n2d = data["ot_scores"].shape[0] - 1, data["ot_scores"].shape[1] - 1
    n3d_max, n2d_max = max(n3d, FIXTURE_N3D), max(n2d, FIXTURE_N2D)
    # Padded cells score above every real one: only the masks keep them out.
    scores = pad_dustbin_matrix(data["ot_scores"], n3d_max, n2d_max, 9.0)
    assignment = jax.device_get(mutual_assignment(
        jnp.asarray(scores)[None], *masks([n3d], [n2d], n3d_max, n2d_max),
        fallback_max=fallback_max))
    chex.assert_shape(assignment.mutual_mask, (1, n3d_max + 1, n2d_max + 1))
    chex.assert_shape([assignment.pair_i3d, assignment.pair_i2d, assignment.pair_valid],
                      (1, n3d_max + n2d_max))
    np.testing.assert_array_equal(
        assignment.mutual_mask[0], pad_dustbin_matrix(data["mutual_mask"], n3d_max, n2d_max,
                                                      False))
    reference_pairs = set(zip(data["cls_i3d"].tolist(), data["cls_i2d"].tolist()))
    pairs = valid_pairs(assignment, 0)
    assert len(pairs) == len(set(pairs)) == len(reference_pairs)
    assert set(pairs) == reference_pairs

    # match_probs: the classifier probability of each pair at its cell, -1 elsewhere.
    prob_of = dict(zip(zip(data["cls_i3d"].tolist(), data["cls_i2d"].tolist()),
                       data["cls_probs"].tolist()))
    slot_probs = np.array([[prob_of.get(pair, 5.0) for pair in zip(
        assignment.pair_i3d[0].tolist(), assignment.pair_i2d[0].tolist())]], np.float32)
    match_probs = scatter_pair_values(jnp.asarray(slot_probs), assignment,
                                      n3d=n3d_max, n2d=n2d_max)
    np.testing.assert_array_equal(
        np.asarray(match_probs)[0],
        pad_dustbin_matrix(data["match_probs"], n3d_max, n2d_max, -1.0))


@pytest.mark.parametrize("n3d,n2d,fallback_max", [(6, 5, 12), (7, 9, 4), (12, 10, 0), (40, 33, 12)])
def test_matches_brute_force_with_ties_and_padding(n3d, n2d, fallback_max):
    """Quantised scores force ties (first index wins); small sizes force the fallback."""
    rng = np.random.default_rng(n3d * n2d + fallback_max)
    scores = np.round(rng.uniform(size=(n3d + 1, n2d + 1)) * 4).astype(np.float32) / 4
    other = rng.uniform(size=(4, 3)).astype(np.float32)
    batch = np.stack([pad_dustbin_matrix(scores, SMALL_N3D, SMALL_N2D, 9.0),
                      pad_dustbin_matrix(other, SMALL_N3D, SMALL_N2D, 9.0)])
    mask3d, mask2d = masks([n3d, 3], [n2d, 2], SMALL_N3D, SMALL_N2D)
    assignment = jax.device_get(mutual_assignment(jnp.asarray(batch), mask3d, mask2d,
                                                  fallback_max=fallback_max))

    for b, single in enumerate([scores, other]):
        expected = pad_dustbin_matrix(brute_force_assignment(single, fallback_max),
                                      SMALL_N3D, SMALL_N2D, False)
        np.testing.assert_array_equal(assignment.mutual_mask[b], expected)
        inner = assignment.mutual_mask[b][:SMALL_N3D, :SMALL_N2D]
        pairs = valid_pairs(assignment, b)
        assert len(pairs) == len(set(pairs)) == inner.sum()
        assert all(inner[i, j] for i, j in pairs)


def test_fallback_is_the_union_and_slots_follow_the_layout():
    # Rows 0, 1 both prefer column 0; column 1 prefers row 1: one mutual pair (0, 0).
    scores = np.array([[0.9, 0.1, 0.0],
                       [0.5, 0.4, 0.0],
                       [0.0, 0.0, 0.0]], np.float32)[None]
    mask3d, mask2d = masks([2], [2], 2, 2)
    strict = jax.device_get(mutual_assignment(jnp.asarray(scores), mask3d, mask2d,
                                              fallback_max=0))
    assert int(strict.n_mutual[0]) == 1 and not bool(strict.fallback[0])
    assert valid_pairs(strict, 0) == [(0, 0)]
    union = jax.device_get(mutual_assignment(jnp.asarray(scores), mask3d, mask2d,
                                             fallback_max=1))
    assert bool(union.fallback[0])
    # Slots: row 0 -> (0, 0), row 1 -> (1, 0), column 0 -> (0, 0) already a row
    # slot (invalid), column 1 -> (1, 1).
    np.testing.assert_array_equal(union.pair_i3d[0], [0, 1, 0, 1])
    np.testing.assert_array_equal(union.pair_i2d[0], [0, 0, 0, 1])
    np.testing.assert_array_equal(union.pair_valid[0], [True, True, False, True])
    # Column 0 holds two entries, row 1 two entries: both dustbins true (1 - 2 != 0).
    np.testing.assert_array_equal(union.mutual_mask[0], [[True, False, False],
                                                         [True, True, True],
                                                         [True, False, False]])


def test_all_padding_sample_has_no_pairs():
    scores = jnp.zeros((2, SMALL_N3D + 1, SMALL_N2D + 1))
    assignment = mutual_assignment(scores, *masks([0, 0], [0, 0], SMALL_N3D, SMALL_N2D),
                                   fallback_max=12)
    assert not np.any(np.asarray(assignment.mutual_mask))
    assert not np.any(np.asarray(assignment.pair_valid))
    probs = scatter_pair_values(jnp.ones((2, SMALL_N3D + SMALL_N2D)), assignment,
                                n3d=SMALL_N3D, n2d=SMALL_N2D)
    assert np.all(np.asarray(probs) == -1.0)


def test_scatter_pair_values_writes_only_valid_slots():
    rng = np.random.default_rng(0)
    scores = rng.uniform(size=(2, SMALL_N3D + 1, SMALL_N2D + 1)).astype(np.float32)
    mask3d, mask2d = masks([9, 4], [7, 6], SMALL_N3D, SMALL_N2D)
    assignment = jax.device_get(mutual_assignment(jnp.asarray(scores), mask3d, mask2d,
                                                  fallback_max=12))
    values = rng.uniform(size=(2, SMALL_N3D + SMALL_N2D)).astype(np.float32)
    out = np.asarray(scatter_pair_values(jnp.asarray(values), assignment,
                                         n3d=SMALL_N3D, n2d=SMALL_N2D))
    chex.assert_shape(out, (2, SMALL_N3D + 1, SMALL_N2D + 1))
    for b in range(2):
        assert assignment.pair_valid[b].any()
        expected = np.full((SMALL_N3D + 1, SMALL_N2D + 1), -1.0, np.float32)
        for s in np.flatnonzero(assignment.pair_valid[b]):
            expected[assignment.pair_i3d[b, s], assignment.pair_i2d[b, s]] = values[b, s]
        np.testing.assert_array_equal(out[b], expected)
        assert np.all(out[b, -1, :] == -1.0) and np.all(out[b, :, -1] == -1.0)
