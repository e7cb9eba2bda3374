"""Pose refinement by guided matching: once RANSAC has a pose, match again by geometry.

A pose solved on the network's matches rests on the few right ones among them (the
validation queries' united passes: 8-40 right of ~170). Once that pose is near the true
one, every 3D point of the database image(s) that the query saw projects close to its
keypoint, so the pose itself finds many more pairs than the network accepted: the
mutual nearest neighbours between the projected points and the keypoints, within a
radius. Solving again on those pairs, with a radius that shrinks to the RANSAC
threshold, brings the pose to the accuracy of the ground-truth matches (which are
defined the same way, from the true pose). This is the guided matching of SfM and of
Active Search, here with bearing vectors and no descriptor.

A refined pose replaces the first only when it explains at least as many points: its
support, the mutual pairs within the RANSAC threshold over all of the image's points
and keypoints, not only the matches. A wrong first pose finds few pairs and stays as it
was (the refinement cannot rescue it; docs/results.md, "Pose refinement by guided matching").
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from a2gnn_jax.network import geometry
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.data.samples import mutual_nearest_neighbors

MIN_DEPTH = 1e-6       # points at or behind the camera centre take no part


@dataclasses.dataclass(frozen=True)
class GuidedRefinement:
    """How `refine_pose` refines a pose.

    Attributes:
      radius_factors: the guided-matching radius of each round, in units of the RANSAC
        threshold (4, 2, 1: a basin of 4 px at a focal length of 1000 px, ending at the
        threshold itself). Each round solves again on its pairs.
      iterations: RANSAC trials of each round (its pairs are mostly right, so RANSAC stops
        early at its confidence).
    """

    radius_factors: tuple[float, ...] = (4.0, 2.0, 1.0)
    iterations: int = 1000

    def __post_init__(self):
        factors = tuple(self.radius_factors)
        if not factors or not all(np.isfinite(f) and f > 0 for f in factors):
            raise ValueError(f"GuidedRefinement: radius_factors={self.radius_factors!r}: "
                             "expected one or more positive numbers")
        object.__setattr__(self, "radius_factors", tuple(float(f) for f in factors))
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"GuidedRefinement: iterations={self.iterations!r}: expected an "
                             "integer >= 1")

    def options(self) -> dict:
        """A JSON-able description (results.json)."""
        return {"radius_factors": list(self.radius_factors), "iterations": self.iterations}


@dataclasses.dataclass(frozen=True)
class RefinedPose:
    """The result of `refine_pose`.

    Attributes:
      R: (3, 3), t: (3,) the world-to-camera pose (the first one when no round improved it).
      support_before, support_after: mutual pairs within the RANSAC threshold under the
        first and the returned pose (`support`).
      rounds_kept: how many rounds replaced the pose.
    """

    R: np.ndarray
    t: np.ndarray
    support_before: int
    support_after: int
    rounds_kept: int


def guided_matches(bearing_vectors: np.ndarray, points_world: np.ndarray, R: np.ndarray,
                   t: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (3D point, keypoint) that are each other's nearest neighbour in the image
    under the pose, closer than `radius` (`samples.mutual_nearest_neighbors`, the rule of
    the ground truth's pairs under the true pose).

    Args:
      bearing_vectors: (M, 2) keypoints as normalised image coordinates.
      points_world: (N, 3) world points; those behind the camera take no part.
      R: (3, 3), t: (3,) world-to-camera pose.
      radius: > 0, in normalised image units.

    Returns:
      (point_index (P,), keypoint_index (P,)) int64, ordered by point index (the row-major
      order RANSAC sees elsewhere).
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"guided_matches: radius={radius!r}: expected a positive number")
    projected, depth = geometry.bearing_vectors_of_world_points(
        np.asarray(points_world, np.float64), np.asarray(R, np.float64),
        np.asarray(t, np.float64))
    visible = np.flatnonzero(depth > MIN_DEPTH)
    rows, keypoint_index = mutual_nearest_neighbors(
        projected[visible], np.asarray(bearing_vectors, np.float64), threshold=radius)
    return visible[rows].astype(np.int64), keypoint_index


def support(bearing_vectors: np.ndarray, points_world: np.ndarray, R: np.ndarray,
            t: np.ndarray, threshold: float) -> int:
    """How many points the pose explains: its guided matches within `threshold`."""
    return len(guided_matches(bearing_vectors, points_world, R, t, threshold)[0])


def refine_pose(bearing_vectors: np.ndarray, points_world: np.ndarray,
                estimate: pose_lib.PoseEstimate, ransac: pose_lib.RansacSettings,
                refinement: GuidedRefinement = GuidedRefinement()) -> Optional[RefinedPose]:
    """Refines a successful estimate by guided matching (module docstring).

    Args:
      bearing_vectors: (M, 2) all of the query's keypoints, normalised coordinates.
      points_world: (N, 3) all of the database image(s)' points.
      estimate: the pose RANSAC found on the network's matches.
      ransac: the solver of each round (its method, threshold, confidence and seed;
        `refinement.iterations` trials).
      refinement: the rounds.

    Returns:
      RefinedPose, or None when `estimate` has no pose.
    """
    if not estimate.success:
        return None
    R, t = estimate.R, estimate.t
    threshold = ransac.threshold
    best = support(bearing_vectors, points_world, R, t, threshold)
    first, kept = best, 0
    round_ransac = dataclasses.replace(ransac, iterations=refinement.iterations)
    for factor in refinement.radius_factors:
        point_index, keypoint_index = guided_matches(bearing_vectors, points_world, R, t,
                                                     factor * threshold)
        if len(point_index) < pose_lib.MIN_MATCHES:
            break
        candidate = pose_lib.estimate_pose(np.asarray(bearing_vectors)[keypoint_index],
                                           np.asarray(points_world)[point_index],
                                           **round_ransac.options())
        if not candidate.success:
            break
        count = support(bearing_vectors, points_world, candidate.R, candidate.t, threshold)
        if count >= best:
            R, t, best, kept = candidate.R, candidate.t, count, kept + 1
    return RefinedPose(R=np.asarray(R, np.float64), t=np.asarray(t, np.float64),
                       support_before=first, support_after=best, rounds_kept=kept)
