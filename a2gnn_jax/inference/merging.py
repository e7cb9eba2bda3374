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


def merged_scores(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray],
                  num_points: int) -> np.ndarray:
    """(num_points, M) float64: per merged cell, the maximum score over the images.

    Args:
      rows: per image, (n_i,) rows in the merged points (`union_of_points`).
      scores: per image, (n_i, M) scores, > 0 for an accepted cell, 0 (or below) else.
    """
    num_2d = scores[0].shape[1] if len(scores) else 0
    table = np.zeros((num_points, num_2d), np.float64)
    for image_rows, image_scores in zip(rows, scores):
        image_scores = np.maximum(np.asarray(image_scores, np.float64), 0.0)
        table[image_rows] = np.maximum(table[image_rows], image_scores)
    return table


def mutual_best(table: np.ndarray) -> np.ndarray:
    """(P, M) bool: the positive cells that hold the maximum of their row and of their
    column (the first index on ties, as numpy's argmax)."""
    table = np.asarray(table)
    keep = np.zeros(table.shape, bool)
    if table.size == 0:
        return keep
    best_column = table.argmax(axis=1)
    best_row = table.argmax(axis=0)
    rows = np.arange(table.shape[0])
    mutual = best_row[best_column] == rows
    chosen = rows[mutual & (table[rows, best_column] > 0)]
    keep[chosen, best_column[chosen]] = True
    return keep


def merged_matches(table: np.ndarray, merge: str) -> np.ndarray:
    """(P, M) bool matches of a merged score table under merge "after" or "mutual"."""
    if check_merge(merge) == "mutual":
        return mutual_best(table)
    if merge == "after":
        return table > 0
    if merge == BEST:
        raise ValueError("merge='best' solves several match tables (candidate_matches), "
                         "not one")
    raise ValueError("merge='before' has one table: its accepted cells are the matches")


def candidate_matches(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray],
                      num_points: int) -> list[tuple[str, tuple[int, ...], np.ndarray]]:
    """The match tables merge "best" solves, each on its own.

    Args:
      rows, scores: per image, its rows in the merged points and its (n_i, M) scores
        (> 0 where accepted), as `merged_scores` takes them.
    Returns:
      (label, images, (num_points, M) bool) triples: "after" (every accepted cell of the
      merged table) and "mutual" (its mutual best cells), drawn from all the images,
      then "image i", the i-th image's own cells (images (i,)); a table equal to an
      earlier one is left out (with one image the three are the same, so top-1 solves
      once).
    """
    table = merged_scores(rows, scores, num_points)
    every = tuple(range(len(rows)))
    tables = [("after", every, table > 0), ("mutual", every, mutual_best(table))]
    for index, (image_rows, image_scores) in enumerate(zip(rows, scores)):
        own = np.zeros(table.shape, bool)
        own[image_rows] = np.asarray(image_scores, np.float64) > 0
        tables.append((f"image {index}", (index,), own))
    unique: list[tuple[str, tuple[int, ...], np.ndarray]] = []
    for label, images, cells in tables:
        if not any(np.array_equal(cells, kept) for *_, kept in unique):
            unique.append((label, images, cells))
    return unique
