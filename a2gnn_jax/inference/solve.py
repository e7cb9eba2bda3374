"""One query's pose from its database images' match scores: the one solve path.

    sets = solve.match_sets(rows, scores, num_points, merge)
    solution = solve.solve(bearings, points_xyz, sets, ransac, refinement, acceptance)

The steps, the same for evaluate.py, localize and training validation:

1. merge: the k database images' points are united by 3D point id (`merged_points`, the
   reference's sorted `np.unique`) and their (n_i, M) score tables merged onto the union
   by the maximum (`merging.merged_entries`, the positive cells only). The match sets to
   solve (`match_sets`):
   merge "after" one set, every accepted cell of the merged table (the reference);
   "mutual" its mutual best cells; "best" the merged cells, their mutual best ones and
   each image's own (`merging.candidate_matches`);
2. PnP-RANSAC on each set (`pose.estimate_pose`, row-major order over (3D, 2D): the
   order the reference's RANSAC samples in); the set whose pose has the most inliers is
   kept (`pose.best_estimate`; the earlier one on ties). A set with no more matches
   than the first two sets' best inliers cannot be kept and is not solved, and a set
   solved before for the same query (`memo`: the second round of retrieval) takes the
   estimate found then: the same pick as solving every set;
3. acceptance (optional: `localize` reports a pose as a localisation only when the
   recipe accepts it; evaluate.py scores every pose, as the protocol does);
4. refinement (optional): the guided-matching refinement of the pose over all of the
   query's keypoints and the merged points (`refinement.refine_pose`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from typing import Optional, Sequence

import numpy as np

from a2gnn_jax.inference import merging
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.inference import refinement as refinement_lib
from a2gnn_jax.inference.recipe import InferenceRecipe


@dataclasses.dataclass(frozen=True)
class MatchSet:
    """One candidate set of matches on the merged points.

    Attributes:
      label: "" for the merged table's set; for merge "best" `merging.candidate_matches`'s
        label ("after", "mutual", "image 0", ...).
      images: positions of the database images the set's matches come from.
      point_rows, keypoints: (K,) int64, the matches (merged point row, query keypoint)
        in row-major order (`np.nonzero` of the (P, M) table; the order RANSAC sees).
    """

    label: str
    images: tuple[int, ...]
    point_rows: np.ndarray
    keypoints: np.ndarray

    @classmethod
    def of_cells(cls, label: str, images: Sequence[int], cells: np.ndarray) -> "MatchSet":
        """The set of a (P, M) bool table's True cells."""
        point_rows, keypoints = np.nonzero(np.asarray(cells, bool))
        return cls(label, tuple(images), point_rows.astype(np.int64),
                   keypoints.astype(np.int64))

    def __len__(self) -> int:
        return len(self.point_rows)


def merged_points(point_ids: Sequence[np.ndarray], xyz: Sequence[np.ndarray]
                  ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The union of the images' 3D points by id (`merging.union_of_points`).

    Args:
      point_ids: per image its (n_i,) point ids; xyz: per image its (n_i, 3) points.
    Returns:
      ids (P,) sorted, each image's (n_i,) rows in the union, and (P, 3) float32 points.
    """
    ids, rows = merging.union_of_points(list(point_ids))
    points = np.zeros((len(ids), 3), np.float32)
    for image_xyz, image_rows in zip(xyz, rows):
        points[image_rows] = image_xyz
    return ids, rows, points


def match_sets(rows: Sequence[np.ndarray], scores: Sequence[np.ndarray], num_points: int,
               merge: str) -> list[MatchSet]:
    """The match sets a merge solves (module doc, step 1).

    Args:
      rows: per image its rows in the merged points (`merged_points`), below
        `num_points`.
      scores: per image its (n_i, M) scores, > 0 where the image accepted the cell (a
        bool array counts as score 1).
      merge: "after", "mutual" or "best" ("before" merges points before the network:
        its one sample's accepted cells are the set, `MatchSet.of_cells("", (0,), cells)`).
    """
    merging.check_merge(merge)
    if any(len(image_rows) and int(np.max(image_rows)) >= num_points for image_rows in rows):
        raise ValueError(f"match_sets: a row is beyond the {num_points} merged points")
    if merge == "before":
        raise ValueError("match_sets: merge 'before' has one sample; its accepted cells are "
                         "the match set")
    if merge == merging.BEST:
        return [MatchSet(label, tuple(images), point_rows, keypoints)
                for label, images, point_rows, keypoints
                in merging.candidate_matches(rows, scores)]
    return [MatchSet("", tuple(range(len(rows))), *merging.merged_matches(rows, scores, merge))]


@dataclasses.dataclass
class Solution:
    """A query's pose after the solve path.

    Attributes:
      estimate: RANSAC's estimate on the kept set (`pose.PoseEstimate`).
      chosen: the position of the kept set in the sets solved; -1 when none gave a pose.
      label, images: the kept set's (the first set's when none gave a pose).
      point_rows, keypoint_index: (P,) int64 matches of the kept set, row-major.
      success: a pose was found (and accepted, when an acceptance rule was given).
      reason: why not ("" on success).
      R, t: (3, 3), (3,) the final world-to-camera pose (refined when refined), None on
        failure.
      num_support: the pairs the refined pose explains (`refinement.support`); None when
        the pose was not refined.
      pnp_ms, refinement_ms: host times of the two steps (refinement_ms None when none).
    """

    estimate: pose_lib.PoseEstimate
    chosen: int
    label: str
    images: tuple[int, ...]
    point_rows: np.ndarray
    keypoint_index: np.ndarray
    success: bool
    reason: str
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    num_support: Optional[int] = None
    pnp_ms: float = 0.0
    refinement_ms: Optional[float] = None

    @property
    def num_inliers(self) -> int:
        return int(self.estimate.inliers.sum())

    @property
    def num_matches(self) -> int:
        return len(self.keypoint_index)


def solve(bearings: np.ndarray, points_xyz: np.ndarray, sets: Sequence[MatchSet],
          ransac: pose_lib.RansacSettings,
          refinement: Optional[refinement_lib.GuidedRefinement] = None,
          acceptance: Optional[InferenceRecipe] = None, num_images: int = 1,
          num_threads: int = 1, memo: Optional[dict] = None) -> Solution:
    """Solves the sets, keeps the best, accepts and refines (module doc, steps 2-4).

    Args:
      bearings: (M, 2) the query's bearing vectors (all of its keypoints).
      points_xyz: (P, 3) the merged points.
      sets: the match sets (`match_sets`), at least one.
      ransac: the PnP-RANSAC; refinement: the guided refinement, None for none.
      acceptance: a recipe whose acceptance rule (`InferenceRecipe.rejects`) a pose must
        pass before it is refined and reported; None: every RANSAC pose is the answer.
      num_images: the database images matched (the acceptance rule asks more inliers of
        a merge over several).
      num_threads: threads solving the sets side by side (the solvers release the GIL;
        estimates as serial ones).
      memo: estimates of earlier solves of the same query (`_estimates`), filled here;
        a set solved before on the same matches (a database image matched in both
        rounds of retrieval) is not solved again. None: no memo.
    """
    if not sets:
        raise ValueError("solve: no match set")
    start = time.perf_counter()
    pairs = [(match_set.point_rows, match_set.keypoints) for match_set in sets]
    estimates = _estimates(bearings, points_xyz, pairs, ransac, num_threads, memo)
    chosen, estimate = pose_lib.best_estimate(estimates)
    pnp_ms = 1000.0 * (time.perf_counter() - start)
    kept = sets[max(chosen, 0)]
    i3d, i2d = pairs[max(chosen, 0)]
    solution = Solution(estimate=estimate, chosen=chosen, label=kept.label,
                        images=kept.images if chosen >= 0 else sets[0].images,
                        point_rows=i3d.astype(np.int64), keypoint_index=i2d.astype(np.int64),
                        success=estimate.success, reason=estimate.reason, pnp_ms=pnp_ms)
    if solution.success and acceptance is not None:
        solution.reason = acceptance.rejects(solution.num_inliers, solution.num_matches,
                                             num_images)
        solution.success = not solution.reason
    if not solution.success:
        return solution
    solution.R, solution.t = estimate.R, estimate.t
    if refinement is not None:
        start = time.perf_counter()
        refined = refinement_lib.refine_pose(bearings, points_xyz, estimate, ransac, refinement)
        solution.refinement_ms = 1000.0 * (time.perf_counter() - start)
        solution.R, solution.t, solution.num_support = refined.R, refined.t, refined.support_after
    return solution


def _estimates(bearings: np.ndarray, points_xyz: np.ndarray,
               pairs: Sequence[tuple[np.ndarray, np.ndarray]], ransac: pose_lib.RansacSettings,
               num_threads: int, memo: Optional[dict]) -> list[pose_lib.PoseEstimate]:
    """Each set's PnP-RANSAC estimate, in order, or a stand-in for the sets that cannot
    be kept, with the same pick (`pose.best_estimate`) as solving every one.

    The first two sets (merge "best"'s "after" and "mutual") are solved first; a later
    set with no more matches than their best estimate's inliers cannot have more
    inliers than it (and a tie keeps the earlier set), so it is not solved: its stand-in
    is a failure saying so. A set whose matches (and RANSAC settings) are in `memo`
    takes the estimate found then: RANSAC is seeded, so it would find the same again.
    """
    options = ransac.options()

    def key(i3d, i2d):
        digest = hashlib.blake2b(digest_size=16)
        for array in (bearings[i2d], points_xyz[i3d]):
            digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest(), tuple(sorted(options.items()))

    def run(indices) -> dict[int, pose_lib.PoseEstimate]:
        found, todo = {}, []
        keys = {index: key(*pairs[index]) for index in indices} if memo is not None else {}
        for index in indices:
            cached = memo.get(keys[index]) if memo is not None else None
            if cached is not None:
                found[index] = cached
            else:
                todo.append(index)
        if num_threads > 1 and len(todo) > 1:
            with pose_lib.PoseSolverPool(num_threads, **options) as pool:
                futures = {index: pool.submit(bearings[pairs[index][1]],
                                              points_xyz[pairs[index][0]]) for index in todo}
                found.update({index: future.result() for index, future in futures.items()})
        else:
            found.update({index: pose_lib.estimate_pose(bearings[pairs[index][1]],
                                                        points_xyz[pairs[index][0]], **options)
                          for index in todo})
        if memo is not None:
            memo.update({keys[index]: found[index] for index in todo})
        return found

    first = min(2, len(pairs))
    estimates = run(range(first))
    best = max((int(estimate.inliers.sum()) for estimate in estimates.values()
                if estimate.success), default=-1)
    rest = []
    for index in range(first, len(pairs)):
        count = len(pairs[index][0])
        if count <= best:
            estimates[index] = pose_lib.PoseEstimate(
                False, None, None, np.zeros(count, bool),
                f"not solved: {count} matches, no more than an earlier set's {best} inliers")
        else:
            rest.append(index)
    estimates.update(run(rest))
    return [estimates[index] for index in range(len(pairs))]


def refinement_of(recipe: InferenceRecipe) -> Optional[refinement_lib.GuidedRefinement]:
    """The recipe's guided refinement (None when it does not refine)."""
    return refinement_lib.GuidedRefinement() if recipe.refines else None


def takes_fallback(recipe: InferenceRecipe, num_images: int, refused: bool,
                   primary_inliers: int, primary_matches: int, fallback_inliers: int) -> bool:
    """Whether a query's pose from the fallback weights replaces the one from the first
    weights (`localize --fallback-checkpoint`; the map's fine-tuned weights fall back on
    the weights they started from): when the first pose is refused (no pose, or one the
    recipe's acceptance rule refuses, `InferenceRecipe.rejects`) and the fallback's has
    more RANSAC inliers. `refused`: the first pose is already known to be refused (it
    failed, or `localize` refused it); else the acceptance rule decides (evaluate.py,
    which scores every pose).
    """
    refused = refused or bool(recipe.rejects(primary_inliers, primary_matches, num_images))
    return refused and fallback_inliers > primary_inliers
