"""Camera pose from 2D-3D matches, on the host: the reference's PnP-RANSAC, or LO-RANSAC.

The reference (GoMatch's `estimate_pose`, used unchanged by A2-GNN) solves PnP on
bearing vectors, i.e. normalised image coordinates `(x/z, y/z)`, with an identity
camera matrix: OpenCV `solvePnPRansac` with the AP3P minimal solver, a reprojection
threshold of 0.001 in normalised units, 1000 iterations and confidence 0.99, then
`solvePnPRefineLM` on the RANSAC inliers. Fewer than 4 matches, a RANSAC failure or a
NaN translation count as a failed query. `RansacSettings` chooses the solver:
`PROTOCOL_RANSAC` is the above, `LO_RANSAC` COLMAP's LO-RANSAC (pycolmap, what hloc
localises with) with 10000 trials, which finds the pose where the matches are too few
percent inliers for 1000 samples of the protocol (docs/results.md, "The pose solver").
Where the matches are the union of several network passes (query rolls, pruning) the
right ones are diluted further (british_museum: 8 right of 174), and LO-RANSAC's default
budget is `UNITED_PASSES_TRIALS`, COLMAP's own default (docs/results.md, "The RANSAC
budget, and the seed of the draws").

OpenCV drops the GIL inside its solvers and seeds its RANSAC generator afresh on
every call, so `PoseSolverPool` can run many estimates on threads while the device
works on the next batch, with results identical to serial calls.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Optional, Sequence

import cv2
import numpy as np

MIN_MATCHES = 4
METHODS = ("ap3p", "colmap", "poselib")
COLMAP_MIN_TRIALS = 100
COLMAP_MIN_INLIER_RATIO = 0.01
COLMAP_SEED = 0     # COLMAP's RANSAC draws from a seeded generator: estimates repeat
COLMAP_VIRTUAL_FOCAL = 1000.0
# Trials of LO-RANSAC (colmap, poselib) on the united matches of several network passes:
# top-1 with rolls and pruning +3.7 points over the validation pairs, +3.0 on the training
# scenes against 10000 trials, mean of 5 RANSAC seeds; one pass and top-10 gain nothing.
UNITED_PASSES_TRIALS = 100000


@dataclasses.dataclass(frozen=True)
class RansacSettings:
    """How `estimate_pose` solves PnP-RANSAC.

    The default is the reference's protocol (OpenCV AP3P, 1000 iterations, confidence
    0.99, threshold 0.001 in normalised units, LM refinement on the inliers): the
    figures of the papers. `LO_RANSAC` is what hloc localises with: COLMAP's
    LO-RANSAC (P3P, local optimisation on the inliers, then a robust refinement) with
    10000 trials. A matcher's matches on a hard query can be under 10 % inliers, where
    1000 samples of 4 (AP3P) or 3 points (P3P) find an all-inlier one only by luck
    (docs/results.md).

    Attributes:
      method: "ap3p" (OpenCV), "colmap" (pycolmap's LO-RANSAC) or "poselib" (optional
        package).
      iterations: most RANSAC trials.
      threshold: inlier threshold in normalised image units (a reprojection of 1 px at
        a focal length of 1000 px is 0.001).
      confidence: RANSAC stops early once this confident of its best model.
      seed: the seed of COLMAP's and poselib's sampling (a run repeats; another seed
        shows how much a figure owes to the draw). OpenCV seeds its own generator on
        every call, so "ap3p" takes seed 0 only.
    """

    method: str = "ap3p"
    iterations: int = 1000
    threshold: float = 0.001
    confidence: float = 0.99
    seed: int = COLMAP_SEED

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"RansacSettings: method={self.method!r}: expected one of {METHODS}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"RansacSettings: iterations={self.iterations!r}: expected an "
                             "integer >= 1")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"RansacSettings: threshold={self.threshold!r}: expected > 0")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"RansacSettings: confidence={self.confidence!r}: expected a "
                             "value in (0, 1)")
        _check_seed(self.seed, self.method, "RansacSettings")

    @classmethod
    def for_method(cls, method: str, iterations: Optional[int] = None,
                   united_passes: bool = False) -> "RansacSettings":
        """The protocol's settings for "ap3p", `LO_RANSAC`'s for the others; `iterations`
        overrides the trial budget. `united_passes` (the matches unite several network
        passes: query rolls, pruning) raises the others' default budget to
        `UNITED_PASSES_TRIALS`; the protocol stays the protocol."""
        if method == "ap3p":
            base = PROTOCOL_RANSAC
        else:
            base = dataclasses.replace(LO_RANSAC, method=method)
            if united_passes:
                base = dataclasses.replace(base, iterations=UNITED_PASSES_TRIALS)
        return base if iterations is None else dataclasses.replace(base, iterations=iterations)

    def options(self) -> dict:
        """The keyword arguments of `estimate_pose`."""
        return dataclasses.asdict(self)

    def describe(self) -> str:
        """A short label: "" for the protocol, else e.g. "colmap 10000" ("colmap 10000
        seed 3" with another seed)."""
        if self == PROTOCOL_RANSAC:
            return ""
        label = f"{self.method} {self.iterations}"
        return label if self.seed == COLMAP_SEED else f"{label} seed {self.seed}"


def _check_seed(seed, method: str, where: str) -> None:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        raise ValueError(f"{where}: seed={seed!r}: expected an integer in [0, 2**31)")
    if method == "ap3p" and seed != COLMAP_SEED:
        raise ValueError(f"{where}: seed={seed!r}: OpenCV's AP3P RANSAC seeds its own generator "
                         "on every call; another seed needs method 'colmap' or 'poselib'")


PROTOCOL_RANSAC = RansacSettings()
LO_RANSAC = RansacSettings(method="colmap", iterations=10000, confidence=0.9999)


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """Result of one pose estimate.

    Attributes:
      success: whether a pose was found.
      R: (3, 3) float64 world-to-camera rotation, None on failure.
      t: (3,) float64 world-to-camera translation (`x_cam = R @ X + t`), None on failure.
      inliers: (n,) bool, the RANSAC inliers among the n input matches (all False on failure).
      reason: why the estimate failed; empty on success.
    """

    success: bool
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    inliers: np.ndarray
    reason: str = ""


def _failure(num_matches: int, reason: str) -> PoseEstimate:
    return PoseEstimate(False, None, None, np.zeros(num_matches, dtype=bool), reason)


def _check_inputs(pts2d_bvs: np.ndarray, pts3d_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts2d_bvs = np.asarray(pts2d_bvs)
    pts3d_world = np.asarray(pts3d_world)
    if pts2d_bvs.ndim != 2 or pts2d_bvs.shape[1] != 2:
        raise ValueError(f"estimate_pose: pts2d_bvs must have shape (n, 2), got {pts2d_bvs.shape}")
    if pts3d_world.ndim != 2 or pts3d_world.shape[1] != 3:
        raise ValueError(f"estimate_pose: pts3d_world must have shape (n, 3), got {pts3d_world.shape}")
    if len(pts2d_bvs) != len(pts3d_world):
        raise ValueError(
            f"estimate_pose: pts2d_bvs has {len(pts2d_bvs)} rows but pts3d_world has "
            f"{len(pts3d_world)}; they must be matched row by row"
        )
    # OpenCV wants contiguous float64; the reference casts the same way.
    return (np.ascontiguousarray(pts2d_bvs, dtype=np.float64),
            np.ascontiguousarray(pts3d_world, dtype=np.float64))


def _estimate_opencv(bvs: np.ndarray, xyz: np.ndarray, threshold: float, iterations: int,
                     confidence: float) -> PoseEstimate:
    n = len(bvs)
    identity = np.eye(3)
    try:
        found, rvec, tvec, inlier_ids = cv2.solvePnPRansac(
            xyz, bvs, cameraMatrix=identity, distCoeffs=None, iterationsCount=iterations,
            reprojectionError=threshold, confidence=confidence, flags=cv2.SOLVEPNP_AP3P)
    except cv2.error as error:
        return _failure(n, f"solvePnPRansac raised: {error.err}")
    if not found or inlier_ids is None:
        return _failure(n, "solvePnPRansac found no pose")
    # OpenCV can report success with a NaN translation (degenerate minimal samples).
    if np.any(np.isnan(tvec)):
        return _failure(n, "solvePnPRansac returned a NaN translation")
    inlier_ids = inlier_ids.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(xyz[inlier_ids], bvs[inlier_ids], cameraMatrix=identity,
                                      distCoeffs=None, rvec=rvec, tvec=tvec)
    inliers = np.zeros(n, dtype=bool)
    inliers[inlier_ids] = True
    return PoseEstimate(True, cv2.Rodrigues(rvec)[0], tvec.ravel().astype(np.float64), inliers)


def _estimate_poselib(bvs: np.ndarray, xyz: np.ndarray, threshold: float, iterations: int,
                      confidence: float, seed: int) -> PoseEstimate:
    try:
        import poselib
    except ImportError as error:
        raise ImportError(
            "estimate_pose(method='poselib') needs the optional `poselib` package, which is not "
            "installed; use method='ap3p' (the reference's OpenCV solver) or install poselib"
        ) from error
    # A unit pinhole camera makes poselib's pixel threshold a threshold in normalised units.
    camera = {"model": "PINHOLE", "width": 1, "height": 1, "params": [1.0, 1.0, 0.0, 0.0]}
    ransac_options = {"max_reproj_error": threshold, "max_iterations": iterations,
                      "success_prob": confidence, "seed": seed}
    pose, info = poselib.estimate_absolute_pose(list(bvs), list(xyz), camera, ransac_options, {})
    inliers = np.asarray(info["inliers"], dtype=bool)
    if inliers.sum() < MIN_MATCHES:
        return _failure(len(bvs), f"poselib found {int(inliers.sum())} inliers, fewer than "
                                  f"{MIN_MATCHES}")
    return PoseEstimate(True, np.asarray(pose.R, dtype=np.float64),
                        np.asarray(pose.t, dtype=np.float64), inliers)


def _estimate_colmap(bvs: np.ndarray, xyz: np.ndarray, threshold: float, iterations: int,
                     confidence: float, seed: int) -> PoseEstimate:
    import pycolmap
    # COLMAP's tolerances are in pixels (its refinement stops once the gradient is below
    # 1, which the ~1e-3 residuals of normalised units always are): solve in the pixels
    # of a virtual camera of focal COLMAP_VIRTUAL_FOCAL, the same problem scaled.
    focal = COLMAP_VIRTUAL_FOCAL
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(2 * focal),
                             height=int(2 * focal), params=[focal, 0.0, 0.0])
    bvs = bvs * focal
    threshold = threshold * focal
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = threshold
    options.ransac.max_num_trials = iterations
    options.ransac.min_num_trials = min(COLMAP_MIN_TRIALS, iterations)
    options.ransac.confidence = confidence
    # COLMAP caps the trials at the count that this inlier ratio asks for at the given
    # confidence (its default 0.1 caps a P3P RANSAC at ~14k trials at confidence 0.99);
    # 0.01 lifts the cap so that `iterations` is the budget.
    options.ransac.min_inlier_ratio = COLMAP_MIN_INLIER_RATIO
    options.ransac.random_seed = seed
    try:
        result = pycolmap.estimate_and_refine_absolute_pose(bvs, xyz, camera, options)
    except (RuntimeError, ValueError) as error:
        return _failure(len(bvs), f"COLMAP absolute pose raised: {error}")
    if result is None:
        return _failure(len(bvs), "COLMAP LO-RANSAC found no pose")
    inliers = np.asarray(result["inlier_mask"], dtype=bool)
    cam_from_world = np.asarray(result["cam_from_world"].matrix(), dtype=np.float64)
    return PoseEstimate(True, cam_from_world[:, :3].copy(), cam_from_world[:, 3].copy(),
                        inliers)


def estimate_pose(pts2d_bvs: np.ndarray, pts3d_world: np.ndarray, threshold: float = 0.001,
                  iterations: int = 1000, confidence: float = 0.99,
                  method: str = "ap3p", seed: int = COLMAP_SEED) -> PoseEstimate:
    """World-to-camera pose from n matched bearing vectors and 3D points.

    Args:
      pts2d_bvs: (n, 2) query keypoints as normalised image coordinates `(K^-1 [u, v, 1])[:2]`.
      pts3d_world: (n, 3) world coordinates of the matched 3D points, row i matched to row i.
        The reference orders the matches by 3D index (row-major over the assignment
        matrix); RANSAC's sampling depends on the order.
      threshold: RANSAC inlier threshold in normalised image units.
      iterations: RANSAC iterations.
      confidence: RANSAC confidence.
      method: "ap3p" (OpenCV, the reference's solver), "colmap" (pycolmap's LO-RANSAC
        and refinement; seeded, so estimates repeat) or "poselib" (optional package).
      seed: the seed of COLMAP's and poselib's sampling (0 only for "ap3p").

    Returns:
      PoseEstimate; `success` is False (with `reason`) for fewer than 4 matches or when
      the solver finds no pose.
    """
    if method not in METHODS:
        raise ValueError(f"estimate_pose: method must be one of {METHODS}, got {method!r}")
    _check_seed(seed, method, "estimate_pose")
    bvs, xyz = _check_inputs(pts2d_bvs, pts3d_world)
    if len(bvs) < MIN_MATCHES:
        return _failure(len(bvs), f"fewer than {MIN_MATCHES} matches ({len(bvs)})")
    if method == "poselib":
        return _estimate_poselib(bvs, xyz, threshold, iterations, confidence, seed)
    if method == "colmap":
        return _estimate_colmap(bvs, xyz, threshold, iterations, confidence, seed)
    return _estimate_opencv(bvs, xyz, threshold, iterations, confidence)


def most_inliers(estimates: Sequence[PoseEstimate]) -> int:
    """Index of the successful estimate with the most RANSAC inliers, the earliest on
    ties (candidates come in retrieval order); -1 when none succeeded."""
    best, best_count = -1, -1
    for index, estimate in enumerate(estimates):
        count = int(np.sum(estimate.inliers)) if estimate.success else -1
        if count > best_count:
            best, best_count = index, count
    return best if best_count >= 0 else -1


def best_estimate(estimates: Sequence[PoseEstimate]) -> tuple[int, PoseEstimate]:
    """`most_inliers`' pick and its estimate. When none succeeded: -1 and the first
    estimate, its reason saying that no candidate gave a pose (one estimate keeps its
    own reason)."""
    chosen = most_inliers(estimates)
    if chosen >= 0:
        return chosen, estimates[chosen]
    first = estimates[0]
    if len(estimates) > 1:
        first = dataclasses.replace(first, reason="no candidate match set gave a pose (the "
                                    f"first: {first.reason})")
    return -1, first


class PoseSolverPool:
    """Runs `estimate_pose` calls on a pool of threads.

    Use it to overlap host PnP with device work:

        with PoseSolverPool(num_threads=4) as pool:
            futures = [pool.submit(bvs, xyz) for bvs, xyz in matches_of_batch]
            ...  # launch the next batch on the device
            poses = [f.result() for f in futures]

    Keyword arguments given to the constructor (threshold, iterations, confidence,
    method, seed) are the defaults of every `submit`, which may override them.
    """

    def __init__(self, num_threads: int, **estimate_options):
        if num_threads < 1:
            raise ValueError(f"PoseSolverPool: num_threads must be >= 1, got {num_threads}")
        unknown = set(estimate_options) - {"threshold", "iterations", "confidence", "method",
                                           "seed"}
        if unknown:
            raise TypeError(f"PoseSolverPool: unknown estimate_pose options {sorted(unknown)}")
        self.num_threads = num_threads
        self._options = estimate_options
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=num_threads, thread_name_prefix="pose-solver")

    def submit(self, pts2d_bvs: np.ndarray, pts3d_world: np.ndarray,
               **estimate_options) -> concurrent.futures.Future:
        """Schedules `estimate_pose(pts2d_bvs, pts3d_world, ...)`; the Future yields a PoseEstimate.

        The arrays are copied, so the caller may reuse its buffers at once.
        """
        options = {**self._options, **estimate_options}
        return self._executor.submit(estimate_pose, np.array(pts2d_bvs), np.array(pts3d_world),
                                     **options)

    def close(self, wait: bool = True) -> None:
        """Stops the threads; with `wait`, after the submitted estimates finish."""
        self._executor.shutdown(wait=wait)

    def __enter__(self) -> "PoseSolverPool":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
