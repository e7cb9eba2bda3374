"""Mutual assignment and pair slots: against the reference fixtures and a numpy
brute force of the reference rule written here (fallback, ties, padding)."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax import matching
from conftest import require_shared
from helpers import pad_dustbin_matrix

CASES = ([("parity", c, 12) for c in ["10x12", "37x45", "128x128", "300x257", "1024x1024"]]
         + [("parity_gomatch", c, 4) for c in ["10x12", "37x45", "128x128", "300x257"]])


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
    valid = np.asarray(assignment.pair_valid[b])
    return list(zip(np.asarray(assignment.pair_i3d[b])[valid].tolist(),
                    np.asarray(assignment.pair_i2d[b])[valid].tolist()))


@pytest.mark.parametrize("fixture,case,fallback_max", CASES)
def test_mutual_mask_and_pairs_match_fixture(fixture, case, fallback_max):
    data = np.load(require_shared(fixture) / f"case_{case}.npz")
    scores = jnp.asarray(data["ot_scores"])[None]
    n3d, n2d = scores.shape[1] - 1, scores.shape[2] - 1
    assignment = matching.mutual_assignment(scores, *masks([n3d], [n2d], n3d, n2d),
                                            fallback_max)
    chex.assert_shape(assignment.mutual_mask, (1, n3d + 1, n2d + 1))
    chex.assert_shape([assignment.pair_i3d, assignment.pair_i2d, assignment.pair_valid],
                      (1, n3d + n2d))
    np.testing.assert_array_equal(assignment.mutual_mask[0], data["mutual_mask"])
    reference_pairs = set(zip(data["cls_i3d"].tolist(), data["cls_i2d"].tolist()))
    pairs = valid_pairs(assignment, 0)
    assert len(pairs) == len(set(pairs)) == len(reference_pairs)
    assert set(pairs) == reference_pairs

    # match_probs: the classifier probability of each pair at its cell, -1 elsewhere.
    prob_of = dict(zip(zip(data["cls_i3d"].tolist(), data["cls_i2d"].tolist()),
                       data["cls_probs"].tolist()))
    slot_probs = np.array([[prob_of.get(pair, 5.0) for pair in zip(
        np.asarray(assignment.pair_i3d[0]).tolist(),
        np.asarray(assignment.pair_i2d[0]).tolist())]], np.float32)
    match_probs = matching.scatter_pair_values(jnp.asarray(slot_probs), assignment, n3d, n2d)
    np.testing.assert_array_equal(match_probs[0], data["match_probs"])


@pytest.mark.parametrize("n3d,n2d,fallback_max", [(6, 5, 12), (7, 9, 4), (12, 10, 0), (40, 33, 12)])
def test_matches_brute_force_with_ties_and_padding(n3d, n2d, fallback_max):
    """Quantised scores force ties (first index wins); small sizes force the fallback."""
    rng = np.random.default_rng(n3d * n2d + fallback_max)
    scores = np.round(rng.uniform(size=(n3d + 1, n2d + 1)) * 4).astype(np.float32) / 4
    other = rng.uniform(size=(4, 3)).astype(np.float32)
    n3d_max, n2d_max = n3d + 4, n2d + 3
    batch = np.stack([pad_dustbin_matrix(scores, n3d_max, n2d_max, 9.0),
                      pad_dustbin_matrix(other, n3d_max, n2d_max, 9.0)])
    mask3d, mask2d = masks([n3d, 3], [n2d, 2], n3d_max, n2d_max)
    assignment = jax.jit(matching.mutual_assignment, static_argnums=3)(
        jnp.asarray(batch), mask3d, mask2d, fallback_max)

    for b, (single, m3, m2) in enumerate([(scores, n3d, n2d), (other, 3, 2)]):
        expected = pad_dustbin_matrix(brute_force_assignment(single, fallback_max),
                                      n3d_max, n2d_max, False)
        np.testing.assert_array_equal(assignment.mutual_mask[b], expected)
        inner = np.asarray(assignment.mutual_mask[b])[:n3d_max, :n2d_max]
        pairs = valid_pairs(assignment, b)
        assert len(pairs) == len(set(pairs)) == inner.sum()
        assert all(inner[i, j] for i, j in pairs)


def test_fallback_is_the_union_and_slots_follow_the_layout():
    # Rows 0, 1 both prefer column 0; column 1 prefers row 1: one mutual pair (0, 0).
    scores = np.array([[0.9, 0.1, 0.0],
                       [0.5, 0.4, 0.0],
                       [0.0, 0.0, 0.0]], np.float32)[None]
    mask3d, mask2d = masks([2], [2], 2, 2)
    strict = matching.mutual_assignment(jnp.asarray(scores), mask3d, mask2d, fallback_max=0)
    assert int(strict.n_mutual[0]) == 1 and not bool(strict.fallback[0])
    assert valid_pairs(strict, 0) == [(0, 0)]
    union = matching.mutual_assignment(jnp.asarray(scores), mask3d, mask2d, fallback_max=1)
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
    scores = jnp.zeros((1, 5, 4))
    assignment = matching.mutual_assignment(scores, *masks([0], [0], 4, 3), fallback_max=12)
    assert not np.any(assignment.mutual_mask)
    assert not np.any(assignment.pair_valid)
    probs = matching.scatter_pair_values(jnp.ones((1, 7)), assignment, 4, 3)
    assert np.all(np.asarray(probs) == -1.0)


def test_scatter_pair_values_writes_only_valid_slots():
    rng = np.random.default_rng(0)
    n3d, n2d = 9, 7
    scores = rng.uniform(size=(2, n3d + 1, n2d + 1)).astype(np.float32)
    mask3d, mask2d = masks([9, 4], [7, 6], n3d, n2d)
    assignment = matching.mutual_assignment(jnp.asarray(scores), mask3d, mask2d, 12)
    values = rng.uniform(size=(2, n3d + n2d)).astype(np.float32)
    out = np.asarray(matching.scatter_pair_values(jnp.asarray(values), assignment, n3d, n2d))
    chex.assert_shape(out, (2, n3d + 1, n2d + 1))
    for b in range(2):
        expected = np.full((n3d + 1, n2d + 1), -1.0, np.float32)
        for s in np.flatnonzero(np.asarray(assignment.pair_valid[b])):
            expected[assignment.pair_i3d[b, s], assignment.pair_i2d[b, s]] = values[b, s]
        np.testing.assert_array_equal(out[b], expected)
        assert np.all(out[b, -1, :] == -1.0) and np.all(out[b, :, -1] == -1.0)
