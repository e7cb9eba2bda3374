"""One query from its image file to its pose (`localize_query`): the query prepared,
its database images retrieved and matched, the one solve path's call (`solve_query`:
`inference.solve`, steps 4 to 6 of the package docstring), on a map searched by the
coarse first stage the second round of retrieval from the first pose (`second_round`),
and, for a query of unknown focal, the focal estimated from its matches (step 2e); the
result is a `Localization`."""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable, Optional, Sequence

import numpy as np

from a2gnn_jax.inference import coarse
from a2gnn_jax.inference import merging
from a2gnn_jax.map.database import DatabaseImage, LocalizationMap
from a2gnn_jax.inference import focal as focal_lib
from a2gnn_jax.inference import refinement as refinement_lib
from a2gnn_jax.inference import solve
from a2gnn_jax.inference import uncertainty as uncertainty_lib
from a2gnn_jax.inference.second_round import RADIUS_FACTOR, PointIndex
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.localize.matching import Matcher
from a2gnn_jax.localize.query import (QueryFailure, QueryImage, prepare_query, query_name,
                                      unwritable_name_reason)
from a2gnn_jax.localize.retrieval import retrieve

DEFAULT_POSE_THREADS = 2   # merge "best" solves its k + 2 candidate sets side by side
LOCALIZE_MERGES = ("mutual", "after", merging.BEST)   # "before" is evaluation only


def solve_query(query: QueryImage, databases: Sequence[DatabaseImage],
                scores: Sequence[np.ndarray], recipe: InferenceRecipe,
                num_threads: int = DEFAULT_POSE_THREADS, memo: Optional[dict] = None
                ) -> tuple[solve.Solution, np.ndarray]:
    """The query's pose from its database images' accepted matches (`Matcher`'s
    scores): the one solve path (`inference.solve`: merge, PnP-RANSAC, the recipe's
    acceptance rule, refinement), evaluate.py's. `memo`: the query's earlier estimates
    (`solve.solve`), so the second round does not solve again what the first did.

    Returns the solution and the (P, 3) merged points its rows index.
    """
    if recipe.merge not in LOCALIZE_MERGES:
        raise ValueError(f"merge {recipe.merge!r}: localize merges the matches of its database "
                         f"images: expected one of {', '.join(LOCALIZE_MERGES)}")
    _, rows, xyz = solve.merged_points([image.point_ids for image in databases],
                                       [image.xyz for image in databases])
    sets = solve.match_sets(rows, scores, len(xyz), recipe.merge)
    solution = solve.solve(query.pts2d, xyz, sets, recipe.ransac(), solve.refinement_of(recipe),
                           acceptance=recipe, num_images=len(databases),
                           num_threads=num_threads, memo=memo)
    return solution, xyz


def second_round(query: QueryImage, localization_map: LocalizationMap, matcher: Matcher,
                 recipe: InferenceRecipe, point_index: PointIndex,
                 databases: Sequence[DatabaseImage], scores: Sequence[np.ndarray],
                 solution: solve.Solution, memo: Optional[dict] = None
                 ) -> Optional[tuple[list[DatabaseImage], list[np.ndarray], solve.Solution,
                                     np.ndarray]]:
    """The second round of retrieval (`inference.second_round`): the `recipe.topk`
    database images the first pose sees best (the refined pose, or RANSAC's when the
    acceptance rule refused it), matched (the first round's matches reused) and solved
    (with `memo`, the first round's estimates of the same match sets reused too).

    Returns (databases, scores, solution, merged points) of the second round when its
    pose is accepted, else None (the first round stands; also when the first round has
    no pose at all, or its pose sees no image the first round did not match).
    """
    if point_index.names != tuple(image.name for image in localization_map.database):
        raise ValueError("second round: the point index is not of this map's database images")
    if solution.success:
        R, t = solution.R, solution.t
    elif solution.estimate is not None and solution.estimate.success:
        R, t = solution.estimate.R, solution.estimate.t
    else:
        return None
    position = point_index.position
    seeds = [position[databases[i].name] for i in solution.images]
    ranked = point_index.rank(query.pts2d, R, t, seeds,
                              RADIUS_FACTOR * recipe.ransac_threshold, recipe.topk,
                              exclude={query.map_name} if query.map_name else None)
    chosen = [localization_map.database[i] for i in ranked]
    if {image.name for image in chosen} <= {image.name for image in databases}:
        return None          # nothing new to match: the same solve would follow
    matched = {image.name: image_scores for image, image_scores in zip(databases, scores)}
    missing = [image for image in chosen if image.name not in matched]
    if missing:
        matched.update(zip((image.name for image in missing), matcher(query, missing)))
    chosen_scores = [matched[image.name] for image in chosen]
    candidate, xyz = solve_query(query, chosen, chosen_scores, recipe, memo=memo)
    if not candidate.success:
        return None
    return chosen, chosen_scores, candidate, xyz


@dataclasses.dataclass
class Localization:
    """The result of one query.

    Attributes:
      name: the query's name; success: a pose was found.
      R: (3, 3), t: (3,) world-to-camera pose, None on failure.
      num_inliers, num_matches: RANSAC inliers among the matches the pose was solved
        on (with merge "best" the chosen candidate set's).
      database: names of the database images the matches came from.
      intrinsics: where the query's K came from ("" when it failed before).
      reason: why it failed (empty on success).
      K: (3, 3) the query's intrinsics; match_pixels: (P, 2) its matched keypoints in
        pixels of K (undistorted); match_xyz: (P, 3) their 3D points; inlier_mask: (P,)
        RANSAC inliers. None when it failed before matching (for `--viz`).
      num_support: the pairs the refined pose explains (`refinement.support`), 0 when the
        pose was not refined.
      weights: the checkpoint whose matches it was solved on ("" until `localize` names
        it; the fallback's when `fall_back` took its pose).
      uncertainty: how well the pose's RANSAC inliers pin it down
        (`inference.uncertainty`: the centre's standard error, and the focal's when it
        was estimated); None without a pose (kept for a pose the recipe's
        `max_position_uncertainty` refused).
    """

    name: str
    success: bool
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    num_inliers: int = 0
    num_matches: int = 0
    database: tuple[str, ...] = ()
    intrinsics: str = ""
    reason: str = ""
    K: Optional[np.ndarray] = None
    match_pixels: Optional[np.ndarray] = None
    match_xyz: Optional[np.ndarray] = None
    inlier_mask: Optional[np.ndarray] = None
    num_support: int = 0
    weights: str = ""
    uncertainty: Optional[uncertainty_lib.PoseUncertainty] = None


def focal_of_matches(query: QueryImage, solution: solve.Solution, xyz: np.ndarray,
                     settings: focal_lib.FocalEstimation, seed: int
                     ) -> focal_lib.FocalEstimate:
    """The focal length the solution's matches give (`inference.focal.estimate_focal`:
    P4Pf LO-RANSAC on the kept set's matches, in pixels of the query's K)."""
    return focal_lib.estimate_focal(query.pixels(solution.keypoint_index),
                                    xyz[solution.point_rows], *query.image_size, settings,
                                    seed)


def focal_of_support(query: QueryImage, solution: solve.Solution, xyz: np.ndarray,
                     radius: float, settings: focal_lib.FocalEstimation, seed: int
                     ) -> focal_lib.FocalEstimate:
    """The focal length the pairs the solution's pose explains give: the guided matches
    of all of the query's keypoints and the (P, 3) merged points `xyz` within `radius`
    (normalised units; `inference.refinement.guided_matches`), `estimate_focal` on them.
    More pairs than the network accepted, over more of the image: the focal the
    matches leave loose is pinned down by the pose's support."""
    point_rows, keypoints = refinement_lib.guided_matches(query.pts2d, xyz, solution.R,
                                                          solution.t, radius)
    return focal_lib.estimate_focal(query.pixels(keypoints), xyz[point_rows],
                                    *query.image_size, settings, seed)


def localize_query(path: str | pathlib.Path, localization_map: LocalizationMap,
                   matcher: Matcher, recipe: InferenceRecipe,
                   pairs: Optional[dict[str, list[str]]] = None,
                   focal: Optional[float] = None, seed: int = 0,
                   prior_poses: Optional[dict[str, tuple[np.ndarray, np.ndarray]]] = None,
                   estimate_focal: bool = True, map_camera_by_size: bool = True,
                   focal_estimation: focal_lib.FocalEstimation = focal_lib.FocalEstimation(),
                   coarse_index: Optional[coarse.CoarseIndex] = None,
                   point_index: Optional[PointIndex] = None) -> Localization:
    """Localises one image file against the map (steps in the package docstring).

    `matcher(query, databases)` gives the accepted matches' scores per database image
    (`Matcher`, built from the same recipe); `pairs` or `prior_poses` choose the
    database images (`retrieve`; at most `recipe.topk`), else `coarse_index` shortlists
    `recipe.coarse_shortlist` of them for the network to rank (None: all of them are
    matched) and, with `point_index` (`retrieval.second_round_index`), a second round
    matches the images the first pose sees best (`second_round`); `solve_query` merges, solves,
    accepts and refines under `recipe`. A RANSAC pose the recipe does not accept is
    reported as a failure, with its inliers.

    A query with no known focal (`QueryImage.prior_focal`; unless `estimate_focal` is
    False): its matches under the prior give a first estimate (`focal_of_matches`); the
    query is matched again under it (the network sees the right bearings), and those
    matches, more of them right, give the estimate the query is solved under; then, for
    each of `focal_estimation.support_radius_factors`, the pairs that pose explains
    give the focal again (`focal_of_support`) and the query is solved under it (the
    same matches, no third network pass) when that pose is accepted. A failed first
    estimate keeps the prior's pose (the label says why), a failed later one, or a
    support round whose pose is refused, the estimate before it.
    """
    path = pathlib.Path(path)
    unwritable = unwritable_name_reason(query_name(path, localization_map.image_root))
    if unwritable:
        return Localization(name=query_name(path, localization_map.image_root),
                            success=False, reason=unwritable)
    try:
        query = prepare_query(path, localization_map, focal, recipe.max_points, seed,
                              map_camera_by_size)
    except QueryFailure as failure:
        return Localization(name=query_name(path, localization_map.image_root),
                            success=False, reason=str(failure))
    def match_and_solve(query: QueryImage):
        databases, scores = retrieve(query, localization_map, pairs, recipe.topk, matcher,
                                     prior_poses, coarse_index, recipe.coarse_shortlist)
        memo: dict = {}
        solution, xyz = solve_query(query, databases, scores, recipe, memo=memo)
        if (point_index is not None and coarse_index is not None and pairs is None
                and prior_poses is None):
            second = second_round(query, localization_map, matcher, recipe, point_index,
                                  databases, scores, solution, memo)
            if second is not None:
                return second
        return databases, scores, solution, xyz

    seed_of_ransac = recipe.ransac().seed
    focal_estimated = False
    try:
        databases, scores, solution, xyz = match_and_solve(query)
        if query.prior_focal and estimate_focal:
            first = focal_of_matches(query, solution, xyz, focal_estimation, seed_of_ransac)
            if not first.success:
                query = dataclasses.replace(query, intrinsics=f"{query.intrinsics} (focal "
                                                              f"not estimated: {first.reason})")
            else:
                query = query.with_focal(first.focal, f"estimated (f={first.focal:.1f})")
                databases, scores, solution, xyz = match_and_solve(query)
                second = focal_of_matches(query, solution, xyz, focal_estimation,
                                          seed_of_ransac)
                if second.success:
                    query = query.with_focal(second.focal, f"estimated (f={second.focal:.1f})")
                    solution, xyz = solve_query(query, databases, scores, recipe)
                for factor in focal_estimation.support_radius_factors:
                    if not solution.success:
                        break
                    refined = focal_of_support(query, solution, xyz,
                                               factor * recipe.ransac_threshold,
                                               focal_estimation, seed_of_ransac)
                    if not refined.success:
                        break
                    candidate = query.with_focal(refined.focal,
                                                 f"estimated (f={refined.focal:.1f})")
                    solved, solved_xyz = solve_query(candidate, databases, scores, recipe)
                    if not solved.success:
                        break        # the pose under the focal before it stands
                    query, solution, xyz = candidate, solved, solved_xyz
                focal_estimated = True
    except QueryFailure as failure:
        return Localization(name=query.name, success=False, intrinsics=query.intrinsics,
                            reason=str(failure))
    estimate = solution.estimate
    keypoint_index = solution.keypoint_index
    result = Localization(name=query.name, success=solution.success,
                          num_matches=solution.num_matches,
                          database=tuple(databases[index].name for index in solution.images),
                          intrinsics=query.intrinsics, reason=solution.reason, K=query.K,
                          match_pixels=query.pixels(keypoint_index),
                          match_xyz=xyz[solution.point_rows], inlier_mask=estimate.inliers)
    if estimate.success:
        result.num_inliers = solution.num_inliers
    if solution.success:
        result.uncertainty = uncertainty_lib.pose_uncertainty(
            result.match_pixels, result.match_xyz, query.K, solution.R, solution.t,
            estimate.inliers, focal_free=focal_estimated)
        refusal = recipe.rejects_uncertain(result.uncertainty.relative_centre_std)
        if refusal:
            result.success, result.reason = False, refusal
        else:
            result.R, result.t = solution.R, solution.t
            result.num_support = solution.num_support or 0
    return result


def fall_back(result: Localization, fallback: Callable[[], Localization],
              recipe: InferenceRecipe) -> Localization:
    """`result`, or the query localised again by the fallback weights (`fallback()`,
    `localize_query` with their matcher) when `result`'s pose is refused and the
    fallback's has more RANSAC inliers (`solve.takes_fallback`). A query that failed
    before matching (no image, no keypoints: no K) is not tried again."""
    if result.success or result.K is None:
        return result
    other = fallback()
    if solve.takes_fallback(recipe, max(len(result.database), 1), True, result.num_inliers,
                            result.num_matches, other.num_inliers):
        return other
    return result
