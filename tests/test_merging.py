"""merging: the union of points, the max-merged table and its mutual best cells against
loops written out here, and a hand case where the mutual rule drops a wrongly retrieved
image's mistakes."""
from __future__ import annotations

import numpy as np
import pytest

from a2gnn_jax.inference import merging


def _brute_mutual(table: np.ndarray) -> np.ndarray:
    keep = np.zeros(table.shape, bool)
    for i in range(table.shape[0]):
        for j in range(table.shape[1]):
            if table[i, j] <= 0:
                continue
            # first index on ties, as argmax
            row_best = int(np.flatnonzero(table[i] == table[i].max())[0])
            column_best = int(np.flatnonzero(table[:, j] == table[:, j].max())[0])
            keep[i, j] = row_best == j and column_best == i
    return keep


@pytest.mark.parametrize("shape, seed", [((7, 5), 0), ((1, 9), 1), ((12, 1), 2), ((30, 40), 3)])
def test_mutual_best_of_is_the_brute_force_rule(shape, seed):
    rng = np.random.default_rng(seed)
    # Few distinct values so that ties occur, a third of the cells not accepted.
    table = rng.choice([0.0, 0.0, 0.3, 0.5, 0.5, 0.9], size=shape)
    point_rows, keypoints = np.nonzero(table > 0)
    order = rng.permutation(len(point_rows))     # the cells in any order
    point_rows, keypoints = point_rows[order], keypoints[order]
    chosen = merging.mutual_best_of(point_rows, keypoints, table[point_rows, keypoints])
    kept = np.zeros(table.shape, bool)
    kept[point_rows[chosen], keypoints[chosen]] = True
    np.testing.assert_array_equal(kept, _brute_mutual(table))


def test_mutual_best_of_no_cells():
    none = np.zeros(0, np.int64)
    assert merging.mutual_best_of(none, none, np.zeros(0)).shape == (0,)


@pytest.mark.parametrize("num_images", [1, 2, 4])
def test_union_and_max_merge_against_a_dense_table(num_images):
    rng = np.random.default_rng(num_images)
    ids = [rng.choice(20, rng.integers(2, 10), replace=False) for _ in range(num_images)]
    scores = [rng.choice([0.0, -1.0, 0.2, 0.8], size=(len(image_ids), 6)) for image_ids in ids]
    union, rows = merging.union_of_points(ids)
    if num_images == 1:
        np.testing.assert_array_equal(union, ids[0])          # its own order
    else:
        np.testing.assert_array_equal(union, np.unique(np.concatenate(ids)))
    for image_ids, image_rows in zip(ids, rows):
        np.testing.assert_array_equal(union[image_rows], image_ids)
    dense = np.zeros((20, 6))
    for image_ids, image_scores in zip(ids, scores):
        for row, point_id in enumerate(image_ids):
            dense[point_id] = np.maximum(dense[point_id], np.maximum(image_scores[row], 0))
    point_rows, keypoints, values = merging.merged_entries(rows, scores)
    expected_rows, expected_keypoints = np.nonzero(dense[union] > 0)     # row-major
    np.testing.assert_array_equal(point_rows, expected_rows)
    np.testing.assert_array_equal(keypoints, expected_keypoints)
    np.testing.assert_array_equal(values, dense[union][expected_rows, expected_keypoints])
    after = merging.merged_matches(rows, scores, "after")
    np.testing.assert_array_equal(np.stack(after), np.stack([expected_rows, expected_keypoints]))
    mutual_rows, mutual_keypoints = merging.merged_matches(rows, scores, "mutual")
    np.testing.assert_array_equal(np.stack([mutual_rows, mutual_keypoints]),
                                  np.stack(np.nonzero(_brute_mutual(dense[union]))))


def test_mutual_keeps_one_match_per_keypoint_and_point():
    # Image 0 (right) matches point 10 <-> keypoint 0 at 0.9 and 11 <-> 1 at 0.8; image 1
    # (wrongly retrieved) matches point 20 <-> keypoint 0 at 0.6 and point 11 <-> 2 at 0.7.
    union, rows = merging.union_of_points([np.array([10, 11]), np.array([20, 11])])
    np.testing.assert_array_equal(union, [10, 11, 20])
    scores = [np.array([[0.9, 0.0, 0.0], [0.0, 0.8, 0.0]]),
              np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.7]])]
    assert list(zip(*merging.merged_matches(rows, scores, "after"))) == [
        (0, 0), (1, 1), (1, 2), (2, 0)]
    assert list(zip(*merging.merged_matches(rows, scores, "mutual"))) == [(0, 0), (1, 1)]


def test_unknown_merge_is_refused():
    with pytest.raises(ValueError, match="merge='sideways'"):
        merging.check_merge("sideways")
    rows, scores = [np.arange(2)], [np.ones((2, 2))]
    with pytest.raises(ValueError, match="before"):
        merging.merged_matches(rows, scores, "before")
    # "best" solves several tables apart (candidate_matches), not one merged table.
    assert merging.check_merge("best") == merging.BEST
    with pytest.raises(ValueError, match="candidate_matches"):
        merging.merged_matches(rows, scores, "best")


def test_candidate_matches_of_merge_best():
    # The two images of the test above: the merged cells, their mutual best cells, then
    # each image's own, on the merged rows.
    union, rows = merging.union_of_points([np.array([10, 11]), np.array([20, 11])])
    scores = [np.array([[0.9, 0.0, 0.0], [0.0, 0.8, 0.0]]),
              np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.7]])]
    candidates = merging.candidate_matches(rows, scores)
    # Image 0's own cells are the mutual best ones: the repeat is left out.
    assert [label for label, *_ in candidates] == ["after", "mutual", "image 1"]
    assert [images for _, images, *_ in candidates] == [(0, 1), (0, 1), (1,)]
    cells = {label: list(zip(point_rows, keypoints))            # row-major, as given
             for label, _, point_rows, keypoints in candidates}
    assert cells["after"] == [(0, 0), (1, 1), (1, 2), (2, 0)]
    assert cells["mutual"] == [(0, 0), (1, 1)]
    assert cells["image 1"] == [(1, 2), (2, 0)]


@pytest.mark.parametrize("num_2d", [1, 4])
def test_candidate_matches_of_one_image_is_one_set(num_2d):
    rng = np.random.default_rng(num_2d)
    scores = [np.where(np.eye(3, num_2d, dtype=bool), rng.uniform(0.5, 1, (3, num_2d)), 0.0)]
    candidates = merging.candidate_matches([np.arange(3)], scores)
    assert len(candidates) == 1 and candidates[0][0] == "after"
    np.testing.assert_array_equal(np.stack(candidates[0][2:]), np.stack(np.nonzero(scores[0] > 0)))
