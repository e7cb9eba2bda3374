"""`solve.solve` over several match sets: the sets it need not solve (too few matches
to beat an earlier set's inliers) and its memo of a query's earlier estimates, against
the brute force of solving every set (`pose.estimate_pose` on each, `best_estimate`).

The scene: a camera at a known pose, 60 map points it sees (keypoints at their
projections) and clutter keypoints; the sets are true pairs mixed with wrong ones.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.inference import solve
from helpers import axis_angle_rotation

RANSAC = pose_lib.RansacSettings(method="colmap", iterations=2000, threshold=0.002,
                                 confidence=0.9999, seed=0)


def scene(seed: int = 0):
    """(keypoints (M, 2), points (N, 3), true pairs (60, 2) of (point, keypoint))."""
    rng = np.random.default_rng(seed)
    R = axis_angle_rotation(rng.normal(size=3), 0.7)
    t = rng.normal(size=3)
    cam = np.column_stack([rng.uniform(-3, 3, 80), rng.uniform(-2, 2, 80),
                           rng.uniform(4, 10, 80)])
    world = (cam - t) @ R
    keypoints = np.concatenate([cam[:60, :2] / cam[:60, 2:],
                                rng.uniform(-0.7, 0.7, (40, 2))])
    return keypoints, world, np.column_stack([np.arange(60), np.arange(60)])


def match_set(label: str, pairs: np.ndarray, shape) -> solve.MatchSet:
    cells = np.zeros(shape, bool)
    cells[pairs[:, 0], pairs[:, 1]] = True
    return solve.MatchSet.of_cells(label, (0,), cells)


def wrong_pairs(rng, count: int) -> np.ndarray:
    return np.column_stack([rng.integers(60, 80, count), rng.integers(60, 100, count)])


@pytest.fixture(scope="module")
def sets():
    keypoints, world, truth = scene()
    rng = np.random.default_rng(1)
    shape = (len(world), len(keypoints))
    return keypoints, world, [
        match_set("after", np.concatenate([truth, wrong_pairs(rng, 30)]), shape),
        match_set("mutual", truth[:40], shape),
        match_set("image 0", truth[:20], shape),            # 20 matches <= 60 inliers
        match_set("image 1", np.concatenate([truth[10:55], wrong_pairs(rng, 30)]), shape),
        match_set("image 2", np.concatenate([truth[:60:2], wrong_pairs(rng, 30)]), shape),
    ]


def brute_force(keypoints, world, sets):
    estimates = []
    for match_set in sets:
        i3d, i2d = match_set.point_rows, match_set.keypoints
        estimates.append(pose_lib.estimate_pose(keypoints[i2d], world[i3d], **RANSAC.options()))
    return pose_lib.best_estimate(estimates)


def counting(monkeypatch) -> list:
    calls = []
    original = pose_lib.estimate_pose

    def counted(*args, **kwargs):
        calls.append(len(args[0]))
        return original(*args, **kwargs)

    monkeypatch.setattr(pose_lib, "estimate_pose", counted)
    return calls


@pytest.mark.parametrize("num_threads", [1, 2])
def test_the_sets_too_small_to_win_are_not_solved_and_the_pick_is_the_same(
        sets, monkeypatch, num_threads):
    keypoints, world, match_sets = sets
    chosen, expected = brute_force(keypoints, world, match_sets)
    assert chosen == 0 and int(expected.inliers.sum()) == 60
    calls = counting(monkeypatch) if num_threads == 1 else None
    solution = solve.solve(keypoints, world, match_sets, RANSAC, num_threads=num_threads)
    assert solution.chosen == chosen
    np.testing.assert_array_equal(solution.estimate.inliers, expected.inliers)
    np.testing.assert_array_equal(solution.R, expected.R)
    if calls is not None:
        # "image 0" (20 matches) and "image 2" (59: its wrong pairs repeat one) cannot
        # beat the 60 inliers of "after": not solved; "image 1" (75) is.
        counts = [len(s) for s in match_sets]
        assert counts[2:] == [20, 75, 59]
        assert sorted(calls) == sorted(counts[:2] + [75])


def test_a_later_set_with_more_matches_is_still_solved_and_can_win(monkeypatch):
    keypoints, world, truth = scene(3)
    rng = np.random.default_rng(4)
    shape = (len(world), len(keypoints))
    # The merged sets drown the truth in wrong pairs; one image's own set holds it.
    match_sets = [match_set("after", np.concatenate([truth[:8], wrong_pairs(rng, 200)]), shape),
                  match_set("mutual", np.concatenate([truth[:6], wrong_pairs(rng, 100)]), shape),
                  match_set("image 0", truth, shape)]
    chosen, expected = brute_force(keypoints, world, match_sets)
    assert chosen == 2
    solution = solve.solve(keypoints, world, match_sets, RANSAC)
    assert solution.chosen == 2 and solution.label == "image 0"
    np.testing.assert_array_equal(solution.estimate.inliers, expected.inliers)


def test_the_memo_gives_the_estimates_found_before_and_only_for_the_same_settings(
        sets, monkeypatch):
    keypoints, world, match_sets = sets
    memo: dict = {}
    first = solve.solve(keypoints, world, match_sets, RANSAC, memo=memo)
    calls = counting(monkeypatch)
    again = solve.solve(keypoints, world, match_sets, RANSAC, memo=memo)
    assert calls == []
    assert again.chosen == first.chosen
    np.testing.assert_array_equal(again.R, first.R)
    # A set of the first solve among new ones (the second round's case): only the new
    # ones are solved.
    shape = (len(world), len(keypoints))
    extra = match_set("image 3", np.column_stack([np.arange(5, 65) % 60, np.arange(5, 65) % 60])
                      [:50], shape)
    solve.solve(keypoints, world, match_sets[:2] + [extra] + match_sets[3:], RANSAC, memo=memo)
    assert calls == []          # 50 matches: not solved (60 inliers before it)
    other = dataclasses.replace(RANSAC, seed=1)
    solve.solve(keypoints, world, match_sets, other, memo=memo)
    assert len(calls) >= 2      # another seed: solved again
