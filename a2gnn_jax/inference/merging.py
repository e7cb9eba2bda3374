"""Merging the matches of one query against its k database images (top-k retrieval).

Each database image is matched on its own; an image's accepted cells keep their score
(> 0), the rest score 0. The k score tables are merged into one over the union of the
images' 3D points by point id (sorted ids for k > 1, as the reference's `np.unique`; the
image's own order for k = 1), each cell taking the maximum over the images. Then:

- merge "after" (the reference's evaluation): every cell with a positive merged score is
  a match. A keypoint may then be matched to a different 3D point by each image: with
  k = 10 the wrongly retrieved images' confident mistakes outnumber the right matches,
  too many for the protocol's RANSAC (AP3P, 1000 trials; LO-RANSAC finds the pose
  among them: measured on the validation scenes, docs/results.md);
- merge "mutual" (ours): only the cells that are the best of their row and of their
  column in the merged table are matches: one 3D point per keypoint and one keypoint per
  3D point, the one-to-one rule that each image's mutual assignment already follows on
  its own, applied across the images.

Merge "before" (points merged before one matching) happens when the samples are built
(`data.samples.build_sample`); its one table's accepted cells are the matches.

Merge "best" (ours) solves several match sets and keeps one pose: the merged table's
accepted cells ("after"), its mutual best cells ("mutual") and each image's own accepted
cells ("image i") each give a pose, and the pose with the most RANSAC inliers is the
query's (`candidate_matches`, `pose.most_inliers`; hloc's covisibility clustering
solves per cluster and keeps the most inliers the same way). A wrongly retrieved image
then cannot drown the right one's matches, and the right images' matches still add up.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

MERGES = ("after", "mutual", "before", "best")
BEST = "best"


def check_merge(merge: str, where: str = "merge") -> str:
    if merge not in MERGES:
        raise ValueError(f"{where}={merge!r}: expected one of {', '.join(MERGES)}")
    return merge


def union_of_points(point_ids: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The merged points of k images and where each image's points sit among them.

    Args:
      point_ids: per image, (n_i,) int64 point ids.
    Returns:
      ids (P,): the image's own ids for k = 1, else the sorted union;
      rows: per image, (n_i,) int64 row of each of its points in `ids`.
    """
    if len(point_ids) == 1:
        ids = np.asarray(point_ids[0], np.int64)
        return ids, [np.arange(len(ids))]
    ids = np.unique(np.concatenate([np.asarray(image_ids, np.int64) for image_ids in point_ids]))
    return ids, [np.searchsorted(ids, image_ids) for image_ids in point_ids]


def merged_entries(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The merged table's positive cells, sparse: per cell the maximum score over the
    images.

    Args:
      rows: per image, (n_i,) rows in the merged points (`union_of_points`).
      scores: per image, (n_i, M) scores, > 0 for an accepted cell, 0 (or below) else (a
        bool table counts as score 1).
    Returns:
      (K,) int64 point rows, (K,) int64 keypoints and (K,) float64 scores of the cells
      with a positive merged score, in row-major order (the order of `np.nonzero` on
      the dense (P, M) table, the order RANSAC sees).
    """
    num_2d = np.shape(scores[0])[1] if len(scores) else 0
    keys, values = [np.zeros(0, np.int64)], [np.zeros(0, np.float64)]
    for image_rows, image_scores in zip(rows, scores):
        image_scores = np.asarray(image_scores)
        local, keypoints = np.nonzero(image_scores > 0)
        keys.append(np.asarray(image_rows, np.int64)[local] * num_2d + keypoints)
        values.append(image_scores[local, keypoints].astype(np.float64))
    keys, values = np.concatenate(keys), np.concatenate(values)
    order = np.lexsort((-values, keys))          # by cell, its highest score first
    keys, values = keys[order], values[order]
    first = np.ones(len(keys), bool)
    first[1:] = keys[1:] != keys[:-1]
    keys, values = keys[first], values[first]
    return keys // max(num_2d, 1), keys % max(num_2d, 1), values


def mutual_best_of(point_rows: np.ndarray, keypoints: np.ndarray, values: np.ndarray
                   ) -> np.ndarray:
    """(K,) bool: the cells (positive scores, each cell once) that hold the maximum of
    their row and of their column, the first index on ties (numpy's argmax over the
    dense table's row, column)."""
    keep_row = np.zeros(len(values), bool)
    keep_column = np.zeros(len(values), bool)
    for keep, group, other in ((keep_row, point_rows, keypoints),
                               (keep_column, keypoints, point_rows)):
        order = np.lexsort((other, -values, group))     # by group, best score, first index
        leaders = np.ones(len(order), bool)
        leaders[1:] = group[order][1:] != group[order][:-1]
        keep[order[leaders]] = True
    return keep_row & keep_column


def merged_matches(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray], merge: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(point rows, keypoints) of the merged table's matches under merge "after" or
    "mutual", row-major (`merged_entries`)."""
    if check_merge(merge) == BEST:
        raise ValueError("merge='best' solves several match tables (candidate_matches), "
                         "not one")
    if merge == "before":
        raise ValueError("merge='before' has one table: its accepted cells are the matches")
    point_rows, keypoints, values = merged_entries(rows, scores)
    if merge == "mutual":
        chosen = mutual_best_of(point_rows, keypoints, values)
        return point_rows[chosen], keypoints[chosen]
    return point_rows, keypoints


def candidate_matches(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray]
                      ) -> list[tuple[str, tuple[int, ...], np.ndarray, np.ndarray]]:
    """The match sets merge "best" solves, each on its own.

    Args:
      rows, scores: per image, its rows in the merged points and its (n_i, M) scores
        (> 0 where accepted), as `merged_entries` takes them.
    Returns:
      (label, images, point rows, keypoints) of each set, its matches row-major:
      "after" (every accepted cell of the merged table) and "mutual" (its mutual best
      cells), drawn from all the images, then "image i", the i-th image's own cells
      (images (i,)); a set equal to an earlier one is left out (with one image the three
      are the same, so top-1 solves once).
    """
    point_rows, keypoints, values = merged_entries(rows, scores)
    every = tuple(range(len(rows)))
    mutual = mutual_best_of(point_rows, keypoints, values)
    sets = [("after", every, point_rows, keypoints),
            ("mutual", every, point_rows[mutual], keypoints[mutual])]
    for index, (image_rows, image_scores) in enumerate(zip(rows, scores)):
        own_rows, own_keypoints, _ = merged_entries([image_rows], [image_scores])
        sets.append((f"image {index}", (index,), own_rows, own_keypoints))
    unique: list[tuple[str, tuple[int, ...], np.ndarray, np.ndarray]] = []
    for label, images, set_rows, set_keypoints in sets:
        if not any(np.array_equal(set_rows, kept_rows)
                   and np.array_equal(set_keypoints, kept_keypoints)
                   for *_, kept_rows, kept_keypoints in unique):
            unique.append((label, images, set_rows, set_keypoints))
    return unique
