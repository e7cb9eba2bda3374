"""Intrinsics of a query photo whose camera is not given: the map's camera of its image
size, or the focal length estimated from its 2D-3D matches.

    camera, note = focal.map_camera_of_size(localization_map.cameras, width, height)
    estimate = focal.estimate_focal(pixels, xyz, width, height)

`map_camera_of_size`: the map's cameras of the query's image size (width, height), when
they agree on their focal length (within 1 %), are taken to be the query's camera (a map
built from the photos of one device); cameras of that size that disagree (a zoom lens,
several devices) give none.

`estimate_focal`: the focal length of a pinhole camera with its principal point at the
image centre and the pose, from matches of which many are wrong: COLMAP's LO-RANSAC with
the P4Pf minimal solver (pycolmap `estimate_and_refine_absolute_pose` with
`estimate_focal_length=True`; in pycolmap 4.2.1 the estimated focal is written into the
camera passed in, the returned dict holds the pose and the inliers only), then the
non-linear refinement of the pose and the focal on the inliers. 100000 trials find the
focal where about 10 % of 200 matches are right (tests/test_query_intrinsics.py); fewer
than `min_inliers` inliers, or a focal outside `[min_factor, max_factor] * max(w, h)`,
count as a failed estimate.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Optional

import numpy as np
import pycolmap

from a2gnn_jax.inference.refinement import GuidedRefinement

# Map cameras of one size whose focal lengths (fx and fy) differ by at most this fraction
# are one camera.
SAME_FOCAL_TOLERANCE = 0.01


def camera_focals(camera: pycolmap.Camera) -> tuple[float, float]:
    """(fx, fy) of a camera's pinhole K."""
    K = np.asarray(camera.calibration_matrix(), np.float64)
    return float(K[0, 0]), float(K[1, 1])


def map_camera_of_size(cameras: Mapping[str, pycolmap.Camera], width: int, height: int,
                       tolerance: float = SAME_FOCAL_TOLERANCE
                       ) -> tuple[Optional[pycolmap.Camera], str]:
    """The map's camera of an image size, when its cameras of that size agree.

    Args:
      cameras: image name -> camera (`LocalizationMap.cameras`).
      width, height: the query's image size in pixels.
      tolerance: the largest relative spread of their focal lengths (fx and fy of every
        camera of that size: max / min - 1) that still counts as one camera.
    Returns:
      (camera, label): the camera of the median focal among them (its distortion and
      principal point too) and e.g. "map camera 1024x683 (6 images)"; or (None, why not):
      "" when no map camera has that size, else e.g. "map cameras of 1024x683 disagree
      (f 800.0..900.0)".
    """
    of_size = sorted(((name, camera) for name, camera in cameras.items()
                      if (int(camera.width), int(camera.height)) == (int(width), int(height))),
                     key=lambda item: (camera_focals(item[1])[0], item[0]))
    if not of_size:
        return None, ""
    focals = np.asarray([camera_focals(camera) for _, camera in of_size])
    size = f"{int(width)}x{int(height)}"
    if not focals.min() > 0 or focals.max() / focals.min() - 1 > tolerance:
        return None, (f"map cameras of {size} disagree (f {focals.min():.1f}.."
                      f"{focals.max():.1f})")
    camera = of_size[len(of_size) // 2][1]
    count = f"{len(of_size)} image{'s' if len(of_size) > 1 else ''}"
    return camera, f"map camera {size} ({count})"


@dataclasses.dataclass(frozen=True)
class FocalEstimation:
    """How `estimate_focal` estimates a focal length.

    Attributes:
      max_error: the RANSAC inlier threshold as a fraction of the image's long side
        (0.004: 4 px at 1000 px; the pinhole model leaves a real lens's distortion in
        the residuals, a few pixels towards the corners).
      iterations: the most RANSAC trials (P4Pf samples 4 matches: at 10 % right ones,
        1 in 10000 samples is all right).
      confidence: RANSAC stops early once this confident of its best model.
      min_inliers: fewer inliers are a failed estimate (the focal is one more unknown
        than the pose, which chance inliers fit too). 8: on 103 leave-one-out queries of
        nine real scenes with the focal hidden, 4 more right poses than 12 and no more
        wrong ones (docs/localize-your-photos.md, "Photos of an unknown camera").
      min_factor, max_factor: the range of plausible focal lengths, times max(w, h)
        (0.2: a 136-degree field of view across the long side; 5: 11 degrees).
      support_radius_factors: once a pose is solved under the matches' estimate, the
        focal is estimated again on the pairs that pose explains (the guided matches of
        every keypoint and every database point, `refinement.guided_matches`), within
        each of these multiples of the RANSAC threshold in turn, the query solved again
        under each estimate (`localize.localization.localize_query`); by default the
        radii of the pose's guided refinement (`GuidedRefinement.radius_factors`: 4, 2,
        1). () estimates from the matches only. On 103
        leave-one-out photos of nine real scenes: AUC@5px 50.4 -> 54.7 (paired 95 %
        interval +0.9..+7.5), 59 -> 61 right poses, 18 -> 16 wrong
        (docs/localize-your-photos.md, "Photos of an unknown camera").
    """

    max_error: float = 0.004
    iterations: int = 100000
    confidence: float = 0.9999
    min_inliers: int = 8
    min_factor: float = 0.2
    max_factor: float = 5.0
    support_radius_factors: tuple[float, ...] = GuidedRefinement.radius_factors

    def __post_init__(self):
        if not (np.isfinite(self.max_error) and self.max_error > 0):
            raise ValueError(f"FocalEstimation: max_error={self.max_error!r}: expected > 0")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"FocalEstimation: iterations={self.iterations!r}: expected an "
                             "integer >= 1")
        if not 0 < self.confidence < 1:
            raise ValueError(f"FocalEstimation: confidence={self.confidence!r}: expected "
                             "in (0, 1)")
        factors = tuple(self.support_radius_factors)
        if not all(np.isfinite(factor) and factor > 0 for factor in factors):
            raise ValueError(f"FocalEstimation: support_radius_factors="
                             f"{self.support_radius_factors!r}: expected positive numbers")
        object.__setattr__(self, "support_radius_factors",
                           tuple(float(factor) for factor in factors))
        if not 0 < self.min_factor < self.max_factor:
            raise ValueError(f"FocalEstimation: min_factor={self.min_factor!r}, max_factor="
                             f"{self.max_factor!r}: expected 0 < min_factor < max_factor")


@dataclasses.dataclass(frozen=True)
class FocalEstimate:
    """The result of `estimate_focal`.

    Attributes:
      success: a plausible focal with enough inliers was found.
      focal: the focal length in pixels (None on failure).
      num_inliers, num_matches: RANSAC's inliers among the matches.
      reason: why it failed ("" on success).
    """

    success: bool
    focal: Optional[float]
    num_inliers: int
    num_matches: int
    reason: str = ""


def estimate_focal(pixels: np.ndarray, xyz: np.ndarray, width: int, height: int,
                   settings: FocalEstimation = FocalEstimation(), seed: int = 0
                   ) -> FocalEstimate:
    """The focal length of a query from its matches (module doc).

    Args:
      pixels: (N, 2) the query's matched keypoints in pixels (COLMAP's convention,
        undistorted); xyz: (N, 3) their 3D points, row by row.
      width, height: the image size; the principal point is (width / 2, height / 2).
      seed: the seed of RANSAC's draws (estimates repeat).
    """
    pixels = np.ascontiguousarray(pixels, np.float64)
    xyz = np.ascontiguousarray(xyz, np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2 or xyz.shape != (len(pixels), 3):
        raise ValueError(f"estimate_focal: expected (N, 2) pixels and (N, 3) points, got "
                         f"{pixels.shape} and {xyz.shape}")
    n, long_side = len(pixels), max(width, height)
    if n < settings.min_inliers:
        return FocalEstimate(False, None, 0, n, f"{n} matches, fewer than "
                                                f"{settings.min_inliers}")
    start = 1.2 * long_side
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(width), height=int(height),
                             params=[start, width / 2, height / 2])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.estimate_focal_length = True
    options.ransac.max_error = settings.max_error * long_side
    options.ransac.max_num_trials = settings.iterations
    options.ransac.min_num_trials = min(1000, settings.iterations)
    options.ransac.confidence = settings.confidence
    options.ransac.min_inlier_ratio = 0.001     # the trials are the budget, not a cap
    options.ransac.random_seed = seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = True
    try:
        result = pycolmap.estimate_and_refine_absolute_pose(pixels, xyz, camera, options,
                                                            refinement)
    except (RuntimeError, ValueError) as error:
        return FocalEstimate(False, None, 0, n, f"COLMAP P4Pf raised: {error}")
    if result is None:
        return FocalEstimate(False, None, 0, n, "COLMAP P4Pf found no pose")
    focal = float(camera.params[0])        # written into the camera by pycolmap
    inliers = int(np.sum(result["inlier_mask"]))
    if inliers < settings.min_inliers:
        return FocalEstimate(False, None, inliers, n, f"{inliers} inliers, fewer than "
                                                      f"{settings.min_inliers}")
    if not (np.isfinite(focal)
            and settings.min_factor * long_side <= focal <= settings.max_factor * long_side):
        return FocalEstimate(False, None, inliers, n,
                             f"focal {focal:.1f} px outside {settings.min_factor:g}.."
                             f"{settings.max_factor:g} x max(w,h)")
    return FocalEstimate(True, focal, inliers, n)
