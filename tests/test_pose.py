"""estimate_pose and PoseSolverPool on synthetic scenes with a known pose."""
from __future__ import annotations

import sys

import chex
import numpy as np
import pytest

from a2gnn_jax.inference.pose import (LO_RANSAC, PROTOCOL_RANSAC, UNITED_PASSES_TRIALS, PoseEstimate,
                            PoseSolverPool, RansacSettings, best_estimate, estimate_pose,
                            most_inliers)
from helpers import axis_angle_rotation

# The solvers every install has (poselib is optional and tested apart).
BUILT_IN_METHODS = ["ap3p", "colmap"]


def _scene(n: int, seed: int, outlier_fraction: float = 0.0):
    """n world points in front of a random camera, their exact bearing vectors, and an outlier mask."""
    rng = np.random.default_rng(seed)
    R = axis_angle_rotation(rng.normal(size=3), rng.uniform(0.1, 2.5))
    t = rng.normal(size=3)
    xyz_cam = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)])
    xyz_world = (xyz_cam - t) @ R  # inverse of x_cam = R X + t
    bvs = xyz_cam[:, :2] / xyz_cam[:, 2:]
    outliers = np.zeros(n, dtype=bool)
    outliers[: int(round(outlier_fraction * n))] = True
    rng.shuffle(outliers)
    # Outliers: bearings moved by 0.05..0.3 normalised units, far beyond the 0.001 threshold.
    shift = rng.uniform(0.05, 0.3, (n, 1)) * rng.choice([-1.0, 1.0], (n, 2))
    bvs = np.where(outliers[:, None], bvs + shift, bvs)
    return bvs, xyz_world, R, t, outliers


def _assert_found(estimate: PoseEstimate, R, t, outliers) -> None:
    """The estimate is the true pose, its inliers exactly the matches that are not outliers."""
    assert estimate.success, estimate.reason
    np.testing.assert_array_equal(estimate.inliers, ~outliers)
    np.testing.assert_allclose(estimate.R, R, atol=1e-6)
    np.testing.assert_allclose(estimate.t, t, atol=1e-6)


@pytest.mark.parametrize("method", BUILT_IN_METHODS)
@pytest.mark.parametrize("n", [5, 12, 200])
def test_exact_correspondences_recover_the_pose(n, method):
    bvs, xyz, R, t, _ = _scene(n, seed=n)
    estimate = estimate_pose(bvs, xyz, method=method)
    assert estimate.success, estimate.reason
    chex.assert_shape(estimate.R, (3, 3))
    chex.assert_shape(estimate.t, (3,))
    chex.assert_shape(estimate.inliers, (n,))
    np.testing.assert_allclose(estimate.R, R, atol=1e-6)
    np.testing.assert_allclose(estimate.t, t, atol=1e-6)
    assert estimate.inliers.all()
    assert estimate.reason == ""


@pytest.mark.parametrize("method", BUILT_IN_METHODS)
@pytest.mark.parametrize("n,outlier_fraction", [(60, 0.3), (300, 0.6)])
def test_outliers_are_rejected(n, outlier_fraction, method):
    bvs, xyz, R, t, outliers = _scene(n, seed=7, outlier_fraction=outlier_fraction)
    estimate = estimate_pose(bvs, xyz, method=method)
    _assert_found(estimate, R, t, outliers)


def test_float32_inputs_match_float64_inputs():
    bvs, xyz, _, _, _ = _scene(80, seed=3, outlier_fraction=0.2)
    bvs32, xyz32 = bvs.astype(np.float32), xyz.astype(np.float32)
    from_float32 = estimate_pose(bvs32, xyz32)
    from_float64 = estimate_pose(bvs32.astype(np.float64), xyz32.astype(np.float64))
    np.testing.assert_array_equal(from_float32.R, from_float64.R)
    np.testing.assert_array_equal(from_float32.inliers, from_float64.inliers)


@pytest.mark.parametrize("method", BUILT_IN_METHODS)
@pytest.mark.parametrize("n", [0, 1, 3])
def test_fewer_than_four_matches_fail(n, method):
    bvs, xyz, _, _, _ = _scene(max(n, 1), seed=1)
    estimate = estimate_pose(bvs[:n], xyz[:n], method=method)
    assert not estimate.success
    assert estimate.R is None and estimate.t is None
    chex.assert_shape(estimate.inliers, (n,))
    assert not estimate.inliers.any()
    assert "fewer than 4" in estimate.reason


@pytest.mark.parametrize("method", BUILT_IN_METHODS)
def test_pure_noise_fails_or_keeps_few_inliers(method):
    rng = np.random.default_rng(0)
    bvs = rng.uniform(-1, 1, (40, 2))
    xyz = rng.uniform(-5, 5, (40, 3)) + np.array([0, 0, 10])
    estimate = estimate_pose(bvs, xyz, method=method)
    # With a 0.001 threshold random data cannot support a pose beyond a minimal sample.
    assert (not estimate.success and estimate.reason) or estimate.inliers.sum() <= 5


@pytest.mark.parametrize("bvs_shape,xyz_shape,message", [
    ((10, 3), (10, 3), "pts2d_bvs must have shape"),
    ((10, 2), (10, 2), "pts3d_world must have shape"),
    ((10, 2), (9, 3), "matched row by row"),
])
def test_bad_shapes_raise(bvs_shape, xyz_shape, message):
    with pytest.raises(ValueError, match=message):
        estimate_pose(np.zeros(bvs_shape), np.zeros(xyz_shape))


def test_unknown_method_raises():
    bvs, xyz, _, _, _ = _scene(10, seed=0)
    with pytest.raises(ValueError, match="method must be one of"):
        estimate_pose(bvs, xyz, method="epnp")


def test_poselib_missing_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "poselib", None)  # makes `import poselib` fail
    bvs, xyz, _, _, _ = _scene(10, seed=0)
    with pytest.raises(ImportError, match="optional `poselib` package"):
        estimate_pose(bvs, xyz, method="poselib")


def test_poselib_recovers_the_pose():
    pytest.importorskip("poselib")
    bvs, xyz, R, t, outliers = _scene(100, seed=5, outlier_fraction=0.3)
    estimate = estimate_pose(bvs, xyz, method="poselib")
    _assert_found(estimate, R, t, outliers)


@pytest.mark.parametrize("num_inliers", [8, 10])
def test_lo_ransac_finds_the_pose_among_few_inliers(num_inliers):
    # 8-10 inliers among 100 matches: what a matcher gives on a hard query. A 4-point
    # sample is all inliers with probability (k/100)^4, so the protocol's 1000 AP3P
    # trials find one with probability 1 - (1 - 0.1^4)^1000 = 10 % at best; COLMAP's
    # 3-point samples over 10000 trials with probability > 99 %.
    bvs, xyz, R, t, outliers = _scene(100, seed=num_inliers,
                                      outlier_fraction=1 - num_inliers / 100)
    estimate = estimate_pose(bvs, xyz, **LO_RANSAC.options())
    _assert_found(estimate, R, t, outliers)


def test_colmap_estimates_repeat():
    # COLMAP's generator is seeded: the same matches give the same pose (a run repeats).
    bvs, xyz, _, _, _ = _scene(120, seed=4, outlier_fraction=0.85)
    first, second = (estimate_pose(bvs, xyz, **LO_RANSAC.options()) for _ in range(2))
    assert first.success == second.success
    np.testing.assert_array_equal(first.inliers, second.inliers)
    if first.success:
        np.testing.assert_array_equal(first.R, second.R)
        np.testing.assert_array_equal(first.t, second.t)


@pytest.mark.parametrize("method", ["colmap", "poselib"])
def test_the_seed_changes_the_draw_and_repeats(method):
    # 15 right matches of 120 and 100 trials: whether and which pose RANSAC finds turns
    # on its draws, so seeds 0..5 do not all agree; each seed gives its own estimate again.
    if method == "poselib":
        pytest.importorskip("poselib")
    bvs, xyz, _, _, _ = _scene(120, seed=4, outlier_fraction=0.875)

    def draw(seed):
        estimate = estimate_pose(bvs, xyz, method=method, iterations=100, confidence=0.9999,
                                 seed=seed)
        return estimate.success, tuple(np.flatnonzero(estimate.inliers))

    draws = [draw(seed) for seed in range(6)]
    assert len(set(draws)) > 1
    assert draws == [draw(seed) for seed in range(6)]
    with pytest.raises(ValueError, match="seed=7"):
        estimate_pose(bvs, xyz, seed=7)


def test_ransac_settings():
    assert PROTOCOL_RANSAC == RansacSettings("ap3p", 1000, 0.001, 0.99)
    assert PROTOCOL_RANSAC.describe() == ""
    assert LO_RANSAC.describe() == "colmap 10000"
    assert RansacSettings.for_method("ap3p") == PROTOCOL_RANSAC
    assert RansacSettings.for_method("colmap") == LO_RANSAC
    assert RansacSettings.for_method("poselib", 500) == RansacSettings(
        "poselib", 500, LO_RANSAC.threshold, LO_RANSAC.confidence)
    assert RansacSettings.for_method("ap3p", 5000).describe() == "ap3p 5000"
    # Matches united from several passes: LO-RANSAC's budget is COLMAP's default of
    # 100000 trials unless set; the protocol stays the protocol.
    assert RansacSettings.for_method("colmap", united_passes=True) == RansacSettings(
        "colmap", UNITED_PASSES_TRIALS, LO_RANSAC.threshold, LO_RANSAC.confidence)
    assert UNITED_PASSES_TRIALS == 100000
    assert RansacSettings.for_method("poselib", united_passes=True).iterations == 100000
    assert RansacSettings.for_method("colmap", 500, united_passes=True).iterations == 500
    assert RansacSettings.for_method("ap3p", united_passes=True) == PROTOCOL_RANSAC
    assert PROTOCOL_RANSAC.options() == {"method": "ap3p", "iterations": 1000,
                                         "threshold": 0.001, "confidence": 0.99, "seed": 0}
    assert RansacSettings("colmap", 10000, seed=3).describe() == "colmap 10000 seed 3"


@pytest.mark.parametrize("fields,message", [
    ({"method": "epnp"}, "method='epnp'"),
    ({"iterations": 0}, "iterations=0"),
    ({"iterations": 10.5}, "iterations=10.5"),
    ({"threshold": 0.0}, "threshold=0.0"),
    ({"threshold": float("nan")}, "threshold=nan"),
    ({"confidence": 1.0}, "confidence=1.0"),
    ({"method": "colmap", "seed": -1}, "seed=-1"),
    ({"method": "colmap", "seed": 1.5}, "seed=1.5"),
    ({"seed": 2}, "AP3P RANSAC seeds its own generator"),
])
def test_ransac_settings_reject_bad_values(fields, message):
    with pytest.raises(ValueError, match=message):
        RansacSettings(**fields)


@pytest.mark.parametrize("method", BUILT_IN_METHODS)
@pytest.mark.parametrize("num_threads", [1, 3])
def test_pool_matches_serial_estimates(num_threads, method):
    scenes = [_scene(n, seed=n, outlier_fraction=0.4) for n in (3, 30, 80, 150, 40, 60)]
    serial = [estimate_pose(bvs, xyz, method=method) for bvs, xyz, *_ in scenes]
    with PoseSolverPool(num_threads, method=method) as pool:
        futures = [pool.submit(bvs, xyz) for bvs, xyz, *_ in scenes]
        pooled = [future.result() for future in futures]
    for expected, got in zip(serial, pooled):
        assert isinstance(got, PoseEstimate)
        assert got.success == expected.success and got.reason == expected.reason
        np.testing.assert_array_equal(got.inliers, expected.inliers)
        if expected.success:
            np.testing.assert_array_equal(got.R, expected.R)
            np.testing.assert_array_equal(got.t, expected.t)


def test_pool_options_and_overrides():
    bvs, xyz, _, _, outliers = _scene(50, seed=11, outlier_fraction=0.3)
    with PoseSolverPool(2, threshold=1.0) as pool:
        loose = pool.submit(bvs, xyz).result()
        strict = pool.submit(bvs, xyz, threshold=0.001).result()
    # A threshold of 1 normalised unit accepts every outlier (shifted by at most 0.43).
    assert loose.inliers.all()
    np.testing.assert_array_equal(strict.inliers, ~outliers)


def test_pool_copies_inputs_at_submit():
    bvs, xyz, R, _, _ = _scene(40, seed=2)
    with PoseSolverPool(1) as pool:
        future = pool.submit(bvs, xyz)
        bvs[:] = 0.0
        xyz[:] = 0.0
        np.testing.assert_allclose(future.result().R, R, atol=1e-6)


def test_pool_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_threads"):
        PoseSolverPool(0)
    with pytest.raises(TypeError, match="unknown estimate_pose options"):
        PoseSolverPool(1, iterationsCount=10)


def _estimate(success: bool, num_inliers: int, num_matches: int = 20) -> PoseEstimate:
    inliers = np.zeros(num_matches, bool)
    inliers[:num_inliers] = True
    if not success:
        return PoseEstimate(False, None, None, np.zeros(num_matches, bool), "none")
    return PoseEstimate(True, np.eye(3), np.zeros(3), inliers)


@pytest.mark.parametrize("candidates, expected", [
    ([(True, 5), (True, 9), (True, 7)], 1),
    ([(True, 9), (True, 9)], 0),                 # ties: the best-retrieved image
    ([(False, 0), (True, 4)], 1),
    ([(False, 0), (False, 0)], -1),
    ([(True, 0), (False, 0)], 0),                # a pose with no inlier still beats no pose
    ([], -1),
])
def test_most_inliers_picks_the_successful_estimate_with_most_inliers(candidates, expected):
    assert most_inliers([_estimate(*candidate) for candidate in candidates]) == expected


def test_most_inliers_prefers_the_image_whose_matches_hold_the_pose():
    bvs, xyz, R, t, _ = _scene(40, seed=3)
    rng = np.random.default_rng(3)
    wrong = estimate_pose(bvs, xyz[rng.permutation(40)], **LO_RANSAC.options())
    right = estimate_pose(bvs, xyz, **LO_RANSAC.options())
    assert most_inliers([wrong, right]) == 1 and most_inliers([right, wrong]) == 0


def test_best_estimate_returns_the_pick_or_says_none_gave_a_pose():
    chosen, estimate = best_estimate([_estimate(True, 3), _estimate(True, 6)])
    assert chosen == 1 and estimate.inliers.sum() == 6
    chosen, estimate = best_estimate([_estimate(False, 0), _estimate(False, 0)])
    assert chosen == -1 and not estimate.success
    assert estimate.reason == "no candidate match set gave a pose (the first: none)"
    chosen, estimate = best_estimate([_estimate(False, 0)])       # one set: its own reason
    assert chosen == -1 and estimate.reason == "none"
