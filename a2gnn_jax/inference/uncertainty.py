"""How well a pose's matches pin it down: the standard errors of the camera centre (and
of the focal length, when it was estimated) from the Gauss-Newton covariance of the
reprojection residuals.

    spread = uncertainty.pose_uncertainty(pixels, xyz, K, R, t, inliers, focal_free=True)
    spread.centre_std, spread.focal_std     # map units; relative (0.05: 5 % of f)
    spread.relative_centre_std              # centre_std / the distance to the points

The residuals of the inliers, r_i = project(K, R X_i + t) - x_i, are linearised about
the pose in the parameters theta = (omega, tau[, lambda]): R <- exp([omega]x) R,
t <- t + tau, f <- f exp(lambda) (fx and fy together, the principal point fixed). With
J the (2n, p) Jacobian and s^2 = sum r^2 / (2n - p) the residuals' variance, the
parameters' covariance is s^2 (J^T J)^-1 (least squares, independent Gaussian pixel
errors); the centre C = -R^T t moves by dC = -R^T [t]x omega - R^T tau, so its
covariance is J_C cov J_C^T, and `centre_std` is the square root of that (3, 3)
covariance's largest eigenvalue (the centre's worst direction: along the optical axis
for an estimated focal, whose error trades against the distance to the scene).

What the numbers do not hold: wrong matches that RANSAC counted as inliers, and errors
of the map itself. A pose whose focal was estimated from a near-planar scene seen
head-on is where they matter most: the focal and the distance then trade against each
other at almost no cost in reprojection error (`focal_std` of several percent, the
centre off by as much of its distance to the scene).
"""
from __future__ import annotations

import dataclasses

import numpy as np

# A pose whose centre's standard error exceeds this fraction of its distance to the scene
# is reported as uncertain (`localize` warns). On 103 leave-one-out photos of nine real
# scenes localised with their focal hidden (docs/localize-your-photos.md, "How sure a
# pose is"), 10 of the 77 poses exceed it and 8 of those are wrong, against 10 of the 67
# below it; with the focal known, 2 of 83 (both right).
UNCERTAIN_POSITION = 0.01


@dataclasses.dataclass(frozen=True)
class PoseUncertainty:
    """The result of `pose_uncertainty`.

    Attributes:
      centre_std: the camera centre's standard error along its worst direction, in map
        units (inf when the inliers do not determine the pose).
      focal_std: the focal length's relative standard error (None when it was fixed).
      num_inliers: the residuals it rests on.
      residual_px: their root mean square, in pixels.
      distance: the median depth of their points in the camera, in map units.
    """

    centre_std: float
    focal_std: float | None
    num_inliers: int
    residual_px: float
    distance: float = float("nan")

    @property
    def relative_centre_std(self) -> float:
        """`centre_std` as a fraction of `distance` (unit-free: 0.02, 2 % of the way to
        the scene)."""
        return self.centre_std / self.distance if self.distance > 0 else float("inf")


def _skew(vectors: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]x."""
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


def pose_uncertainty(pixels: np.ndarray, xyz: np.ndarray, K: np.ndarray, R: np.ndarray,
                     t: np.ndarray, inliers: np.ndarray | None = None,
                     focal_free: bool = False) -> PoseUncertainty:
    """The standard errors of a pose's centre (and focal) from its inliers (module doc).

    Args:
      pixels: (N, 2) keypoints in pixels of K (undistorted); xyz: (N, 3) their points.
      K: (3, 3) pinhole intrinsics; R: (3, 3), t: (3,) world-to-camera.
      inliers: (N,) bool, the residuals to use (None: all).
      focal_free: the focal was estimated with the pose (one more parameter).
    """
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    K, R, t = (np.asarray(a, np.float64) for a in (K, R, t))
    if len(pixels) != len(xyz):
        raise ValueError(f"pose_uncertainty: {len(pixels)} pixels against {len(xyz)} points")
    if inliers is not None:
        keep = np.asarray(inliers, bool).reshape(-1)
        if keep.shape != (len(pixels),):
            raise ValueError(f"pose_uncertainty: inliers of shape {keep.shape} for "
                             f"{len(pixels)} matches")
        pixels, xyz = pixels[keep], xyz[keep]
    params = 7 if focal_free else 6
    n = len(pixels)
    in_camera = xyz @ R.T + t                                  # (n, 3)
    depth = in_camera[:, 2]
    if 2 * n <= params or not np.all(depth > 0):
        return PoseUncertainty(np.inf, np.inf if focal_free else None, n, np.nan,
                               float(np.median(depth)) if n else np.nan)
    distance = float(np.median(depth))
    normalised = in_camera[:, :2] / depth[:, None]              # (n, 2)
    fx, fy = K[0, 0], K[1, 1]
    projected = normalised * [fx, fy] + K[:2, 2]
    residuals = projected - pixels
    # d(pixel)/d(point in camera): (n, 2, 3)
    d_point = np.zeros((n, 2, 3))
    d_point[:, 0, 0] = fx / depth
    d_point[:, 1, 1] = fy / depth
    d_point[:, :, 2] = -normalised * [fx, fy] / depth[:, None]
    rotated = xyz @ R.T                                         # R X, (n, 3)
    jacobian = np.concatenate([d_point @ -_skew(rotated),      # omega: d(RX) = omega x RX
                               d_point], axis=2)                # tau
    if focal_free:
        jacobian = np.concatenate([jacobian, (normalised * [fx, fy])[:, :, None]], axis=2)
    jacobian = jacobian.reshape(2 * n, params)
    variance = float(np.sum(residuals ** 2)) / (2 * n - params)
    normal = jacobian.T @ jacobian
    try:
        covariance = variance * np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return PoseUncertainty(np.inf, np.inf if focal_free else None, n,
                               float(np.sqrt(np.mean(residuals ** 2))), distance)
    centre_jacobian = np.concatenate([-R.T @ _skew(t), -R.T], axis=1)    # (3, 6)
    centre_covariance = centre_jacobian @ covariance[:6, :6] @ centre_jacobian.T
    largest = float(np.max(np.linalg.eigvalsh(centre_covariance)))
    focal_std = float(np.sqrt(max(covariance[6, 6], 0.0))) if focal_free else None
    return PoseUncertainty(float(np.sqrt(max(largest, 0.0))), focal_std, n,
                           float(np.sqrt(np.mean(residuals ** 2))), distance)
