"""Guided-matching pose refinement against brute force and scenes with a known pose."""
from __future__ import annotations

import argparse

import chex
import numpy as np
import pytest

from a2gnn_jax import cli
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.pose import LO_RANSAC, PROTOCOL_RANSAC, PoseEstimate, estimate_pose
from a2gnn_jax.inference.refinement import (GuidedRefinement, guided_matches, refine_pose, support)
from helpers import axis_angle_rotation


def _scene(num_points: int, seen_share: float, num_clutter: int, noise: float, seed: int):
    """A camera at a known pose and a database image's points in front of it. A share of
    the points has a keypoint at its projection (+ Gaussian noise, normalised units); the
    other keypoints are clutter with no point. Returns (keypoints (M, 2), points (N, 3),
    R, t, true pairs (point, keypoint))."""
    rng = np.random.default_rng(seed)
    R = axis_angle_rotation(rng.normal(size=3), rng.uniform(0.1, 2.5))
    t = rng.normal(size=3)
    xyz_cam = np.column_stack([rng.uniform(-3, 3, num_points), rng.uniform(-2, 2, num_points),
                               rng.uniform(4, 10, num_points)])
    world = (xyz_cam - t) @ R
    seen = np.flatnonzero(rng.uniform(size=num_points) < seen_share)
    projected = xyz_cam[seen, :2] / xyz_cam[seen, 2:]
    keypoints = np.concatenate([projected + rng.normal(scale=noise, size=projected.shape),
                                rng.uniform([-0.75, -0.5], [0.75, 0.5], (num_clutter, 2))])
    order = rng.permutation(len(keypoints))
    keypoints = keypoints[order]
    position = np.argsort(order)                  # keypoint index of each original row
    pairs = np.column_stack([seen, position[:len(seen)]])
    return keypoints, world, R, t, pairs


def _rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (np.trace(R_a.T @ R_b) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def _brute_force_mutual(keypoints, world, R, t, radius):
    """Dense distance table, points behind the camera removed, mutual minima within radius."""
    camera = world @ R.T + t
    pairs = set()
    distance = np.full((len(world), len(keypoints)), np.inf)
    for i, point in enumerate(camera):
        if point[2] > 1e-6:
            distance[i] = np.linalg.norm(keypoints - point[:2] / point[2], axis=1)
    for i in range(len(world)):
        j = int(np.argmin(distance[i]))
        if distance[i, j] < radius and int(np.argmin(distance[:, j])) == i:
            pairs.add((i, j))
    return pairs


@pytest.mark.parametrize("num_points, num_clutter, radius", [(10, 5, 0.01), (80, 120, 0.004),
                                                             (300, 500, 0.002)])
def test_guided_matches_are_the_brute_force_mutual_neighbours(num_points, num_clutter, radius):
    keypoints, world, R, t, _ = _scene(num_points, 0.6, num_clutter, 0.001, seed=num_points)
    # Move a fifth of the points behind the camera: they must take no part.
    behind = np.arange(0, num_points, 5)
    world_cam = world @ R.T + t
    world_cam[behind, 2] *= -1
    world = (world_cam - t) @ R
    point_index, keypoint_index = guided_matches(keypoints, world, R, t, radius)
    chex.assert_equal_shape([point_index, keypoint_index])
    assert point_index.dtype == np.int64 and keypoint_index.dtype == np.int64
    assert np.all(np.diff(point_index) > 0)                       # ordered by point
    assert not np.isin(point_index, behind).any()
    expected = _brute_force_mutual(keypoints, world, R, t, radius)
    assert set(zip(point_index.tolist(), keypoint_index.tolist())) == expected
    assert support(keypoints, world, R, t, radius) == len(expected)


@pytest.mark.parametrize("radius", [0.0, -0.01, float("inf")])
def test_a_radius_must_be_positive_and_finite(radius):
    keypoints, world, R, t, _ = _scene(20, 1.0, 0, 0.0, seed=5)
    with pytest.raises(ValueError, match="radius"):
        guided_matches(keypoints, world, R, t, radius)


def test_no_point_in_front_gives_no_match():
    keypoints, world, R, t, _ = _scene(20, 1.0, 0, 0.0, seed=3)
    point_index, keypoint_index = guided_matches(keypoints, world, R, -t - 100.0 * R[2], 0.01)
    assert len(point_index) == len(keypoint_index) == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("method", ["colmap", "ap3p"])
def test_refinement_brings_a_near_pose_to_the_true_pairs_accuracy(seed, method):
    """A pose 0.3 deg and a few centimetres off (several threshold widths in the image)
    ends as close to the truth as the pose solved on the true pairs themselves."""
    keypoints, world, R, t, pairs = _scene(400, 0.5, 300, 0.0003, seed=seed)
    rng = np.random.default_rng(100 + seed)
    R_start = axis_angle_rotation(rng.normal(size=3), np.radians(0.3)) @ R
    t_start = t + rng.normal(scale=0.02, size=3)
    start = PoseEstimate(True, R_start, t_start, np.ones(10, bool))
    ransac = LO_RANSAC if method == "colmap" else PROTOCOL_RANSAC
    refined = refine_pose(keypoints, world, start, ransac)
    on_true_pairs = estimate_pose(keypoints[pairs[:, 1]], world[pairs[:, 0]], **ransac.options())
    assert on_true_pairs.success
    start_error = _rotation_error_deg(R, R_start)
    refined_error = _rotation_error_deg(R, refined.R)
    oracle_error = _rotation_error_deg(R, on_true_pairs.R)
    assert refined.rounds_kept >= 1
    assert refined_error < start_error / 5
    assert refined_error <= 2 * oracle_error + 0.005
    assert np.linalg.norm(refined.t - t) < np.linalg.norm(t_start - t) / 5
    # The refined pose explains nearly every true pair; the start explained few.
    assert refined.support_after >= 0.9 * len(pairs) > refined.support_before
    chex.assert_shape([refined.R, refined.t], [(3, 3), (3,)])


def test_a_wrong_pose_is_kept_when_no_round_explains_more():
    keypoints, world, R, t, _ = _scene(200, 0.5, 200, 0.0003, seed=7)
    R_wrong = axis_angle_rotation(np.array([0.0, 1.0, 0.0]), np.radians(40)) @ R
    start = PoseEstimate(True, R_wrong, t, np.ones(10, bool))
    refined = refine_pose(keypoints, world, start, LO_RANSAC)
    assert refined.support_after >= refined.support_before
    assert _rotation_error_deg(R, refined.R) > 10        # no rescue from far away
    if refined.rounds_kept == 0:
        np.testing.assert_array_equal(refined.R, R_wrong)


def test_a_failed_estimate_is_not_refined():
    keypoints, world, _, _, _ = _scene(20, 1.0, 0, 0.0, seed=4)
    failed = PoseEstimate(False, None, None, np.zeros(5, bool), "no pose")
    assert refine_pose(keypoints, world, failed, LO_RANSAC) is None


@pytest.mark.parametrize("bad, field", [(dict(radius_factors=()), "radius_factors"),
                                        (dict(radius_factors=(4.0, -1.0)), "radius_factors"),
                                        (dict(radius_factors=(float("nan"),)), "radius_factors"),
                                        (dict(iterations=0), "iterations"),
                                        (dict(iterations=2.5), "iterations")])
def test_settings_are_checked(bad, field):
    with pytest.raises(ValueError, match=field):
        GuidedRefinement(**bad)


@pytest.mark.parametrize("argv, refined", [([], False), (["--pose-solver", "colmap"], True),
                                           (["--pose-solver", "colmap", "--no-refine-pose"], False),
                                           (["--refine-pose"], True)])
def test_evaluate_refines_with_lo_ransac_unless_told(argv, refined):
    """evaluate.py's recipe (`reference`: AP3P, the protocol, unrefined) and its flags."""
    parser = argparse.ArgumentParser()
    cli.add_recipe_arguments(parser, default_recipe="reference")
    settings = solve.refinement_of(cli.recipe_from_args(parser, parser.parse_args(argv)))
    assert (settings == GuidedRefinement()) if refined else settings is None


@pytest.mark.parametrize("argv, refined", [([], True), (["--no-refine-pose"], False),
                                           (["--pose-solver", "ap3p"], False)])
def test_localize_refines_its_poses_by_default(argv, refined):
    from a2gnn_jax import localize
    args = localize.parse_args(
        ["--map", "m", "--queries", "q.jpg", "--checkpoint", "c", "--out", "p.txt", *argv])
    settings = solve.refinement_of(args.inference)
    assert (settings == GuidedRefinement()) if refined else settings is None
