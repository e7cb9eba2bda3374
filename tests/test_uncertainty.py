"""The standard errors of a pose (`inference.uncertainty`) against the spread of the poses
COLMAP fits to noisy pixels (Monte Carlo), and against closed forms: errors that scale
with the pixel noise, a head-on plane that leaves the focal undetermined."""
from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from a2gnn_jax.inference import uncertainty
from a2gnn_jax.localize.command import report_uncertain
from a2gnn_jax.localize.localization import Localization

WIDTH, HEIGHT = 1000, 800


def scene(rng, n: int, depth=(3.0, 8.0), focal: float = 900.0, seed_rotation: int = 1):
    """Noise-free pixels (n, 2) and points (n, 3) of a camera of `focal` at pose (R, t)."""
    R = cv2.Rodrigues(np.random.default_rng(seed_rotation).normal(0, 0.3, 3))[0]
    t = np.array([0.3, -0.2, 1.0])
    K = np.array([[focal, 0, WIDTH / 2], [0, focal, HEIGHT / 2], [0, 0, 1]])
    pixels = rng.uniform([50, 50], [WIDTH - 50, HEIGHT - 50], (n, 2))
    z = rng.uniform(*depth, n)
    in_camera = np.column_stack([(pixels - K[:2, 2]) / focal * z[:, None], z])
    return pixels, (in_camera - t) @ R, K, R, t


def fitted_pose(pixels, xyz, K, focal_free: bool):
    """COLMAP's pose (and focal) fitted to the pixels: (centre, focal)."""
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=WIDTH, height=HEIGHT,
                             params=[K[0, 0], K[0, 2], K[1, 2]])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.estimate_focal_length = focal_free
    options.ransac.max_error = 8.0
    options.ransac.random_seed = 0
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = focal_free
    result = pycolmap.estimate_and_refine_absolute_pose(pixels, xyz, camera, options,
                                                        refinement)
    matrix = result["cam_from_world"].matrix()
    return -matrix[:, :3].T @ matrix[:, 3], float(camera.params[0])


@pytest.mark.parametrize("focal_free", [False, True])
def test_standard_errors_match_the_spread_of_fitted_poses(focal_free):
    """Over 150 draws of 0.7 px noise, the predicted centre error (worst direction) and
    relative focal error are within 25 % of the spread of COLMAP's fits."""
    rng = np.random.default_rng(3)
    pixels, xyz, K, R, t = scene(rng, 40)
    centres, focals, predicted = [], [], []
    for _ in range(150):
        noisy = pixels + rng.normal(0, 0.7, pixels.shape)
        centre, focal = fitted_pose(noisy, xyz, K, focal_free)
        centres.append(centre)
        focals.append(focal)
        predicted.append(uncertainty.pose_uncertainty(noisy, xyz, K, R, t,
                                                      focal_free=focal_free))
    spread = np.sqrt(np.max(np.linalg.eigvalsh(np.cov(np.asarray(centres).T))))
    centre_std = np.median([p.centre_std for p in predicted])
    assert centre_std == pytest.approx(spread, rel=0.25)
    if focal_free:
        focal_std = np.median([p.focal_std for p in predicted])
        assert focal_std == pytest.approx(np.std(np.log(focals)), rel=0.25)
    else:
        assert all(p.focal_std is None for p in predicted)


def test_errors_scale_with_the_pixel_noise():
    """At the true pose the residuals are the noise itself: twice the noise, twice the
    standard errors (the Jacobian depends on the pose and the points only)."""
    rng = np.random.default_rng(5)
    pixels, xyz, K, R, t = scene(rng, 60)
    noise = rng.normal(0, 0.5, pixels.shape)
    once = uncertainty.pose_uncertainty(pixels + noise, xyz, K, R, t, focal_free=True)
    twice = uncertainty.pose_uncertainty(pixels + 2 * noise, xyz, K, R, t, focal_free=True)
    assert twice.centre_std == pytest.approx(2 * once.centre_std, rel=1e-9)
    assert twice.focal_std == pytest.approx(2 * once.focal_std, rel=1e-9)
    assert twice.residual_px == pytest.approx(2 * once.residual_px, rel=1e-9)
    assert once.num_inliers == 60


def test_a_plane_seen_head_on_leaves_the_focal_undetermined():
    """Points on one plane facing the camera: focal and distance trade against each
    other, so the focal's error is many times that of a scene with depth (3-8)."""
    rng = np.random.default_rng(9)
    noise = rng.normal(0, 0.5, (80, 2))
    deep = scene(rng, 80, depth=(3.0, 8.0), seed_rotation=0)
    flat = scene(rng, 80, depth=(5.0, 5.0001), seed_rotation=0)
    with_depth = uncertainty.pose_uncertainty(deep[0] + noise, *deep[1:], focal_free=True)
    head_on = uncertainty.pose_uncertainty(flat[0] + noise, *flat[1:], focal_free=True)
    assert head_on.focal_std > 10 * with_depth.focal_std
    assert head_on.centre_std > 10 * with_depth.centre_std
    known = uncertainty.pose_uncertainty(flat[0] + noise, *flat[1:], focal_free=False)
    assert known.centre_std < head_on.centre_std / 5        # a known focal fixes it


def test_inliers_select_the_residuals():
    rng = np.random.default_rng(2)
    pixels, xyz, K, R, t = scene(rng, 50)
    noisy = pixels + rng.normal(0, 0.5, pixels.shape)
    wrong = np.r_[noisy, rng.uniform(0, WIDTH, (20, 2))]
    mask = np.r_[np.ones(50, bool), np.zeros(20, bool)]
    selected = uncertainty.pose_uncertainty(wrong, np.r_[xyz, xyz[:20]], K, R, t, mask)
    assert selected == uncertainty.pose_uncertainty(noisy, xyz, K, R, t)


@pytest.mark.parametrize("case", ["too few", "behind"])
def test_undetermined_poses_are_infinite(case):
    rng = np.random.default_rng(4)
    pixels, xyz, K, R, t = scene(rng, 3 if case == "too few" else 20)
    if case == "behind":
        t = t - [0, 0, 20.0]
    result = uncertainty.pose_uncertainty(pixels, xyz, K, R, t, focal_free=True)
    assert result.centre_std == np.inf and result.focal_std == np.inf


@pytest.mark.parametrize("pixels,xyz,inliers,fragment", [
    (np.zeros((5, 2)), np.zeros((4, 3)), None, "5 pixels against 4 points"),
    (np.zeros((5, 2)), np.zeros((5, 3)), np.ones(4, bool), "inliers of shape (4,)"),
])
def test_mismatched_inputs_raise(pixels, xyz, inliers, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        uncertainty.pose_uncertainty(pixels, xyz, np.eye(3), np.eye(3), np.zeros(3), inliers)


def test_localize_warns_of_the_poses_it_cannot_pin_down(capsys):
    """`localize` names the localised queries whose centre is uncertain by more than
    UNCERTAIN_POSITION of their distance, and suggests a focal when it was estimated."""
    limit = uncertainty.UNCERTAIN_POSITION
    sure = uncertainty.PoseUncertainty(0.5 * limit * 10, None, 50, 1.0, distance=10.0)
    unsure = uncertainty.PoseUncertainty(2 * limit * 10, 0.04, 50, 1.0, distance=10.0)
    results = [Localization("sure.jpg", True, uncertainty=sure),
               Localization("unsure.jpg", True, uncertainty=unsure),
               Localization("failed.jpg", False, uncertainty=unsure)]
    assert [r.name for r in report_uncertain(results)] == ["unsure.jpg"]
    printed = capsys.readouterr().out
    assert "unsure.jpg" in printed and "sure.jpg:" not in printed.replace("unsure.jpg", "")
    assert "2.0% of its distance" in printed and "+-4.0%" in printed and "--focal" in printed
    assert report_uncertain(results[:1]) == [] and capsys.readouterr().out == ""
