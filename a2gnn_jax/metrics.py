"""Localisation metrics, computed as the reference (GoMatch's `utils/metrics.py`) does.

Per query: rotation error in degrees and translation error in model units between the
estimated and the ground-truth world-to-camera pose, and the mean pixel error of the
query's ground-truth-matched 3D points projected with the *estimated* pose. Over a
run: the AUC of the recall-vs-reprojection-error curve up to 1 / 5 / 10 px (failed
queries count as infinite error), the 25/50/75 % quantiles of the pose errors over
the successful queries, and the localisation recall at pose-error thresholds.

The reference computes the per-query errors in float32 with torch's CPU kernels.
Near zero the rotation error only takes the values `0.0198 * sqrt(k)` deg (float32
spacing just below 1), so the summation order of the trace decides the value; the
functions below follow torch's order so that they give the reference's numbers.

Per-query records (the input of `summarize` and `per_scene_medians`) are dicts:
  name (str): query image name.
  scene (str): scene id.
  success (bool): whether a pose was estimated.
  R_err (float): rotation error in degrees; None or NaN when not success.
  t_err (float): translation error in model units; None or NaN when not success.
  reproj_err_px (float): mean reprojection error of the GT-matched points with the
    estimated pose; inf when not success or when the query has no GT match.
  n2d, n3d (int): numbers of query keypoints and of candidate 3D points.
  n_gt (int): number of ground-truth matches.
  n_matches (int): number of estimated matches given to the pose solver.
  time_ms (dict str -> float, optional): wall time of each stage in milliseconds
    (e.g. {"match": 12.0, "pose": 3.1}).
"""
from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import numpy as np

from a2gnn_jax.network import geometry

AUC_THRESHOLDS_PX = (1, 5, 10)
QUANTILES = (0.25, 0.5, 0.75)
# (translation in model units (metres on MegaDepth), rotation in degrees)
RECALL_THRESHOLDS = ((0.05, 5), (0.25, 2), (0.5, 5), (1, 10))

_F32 = np.float32


def rotation_error_deg(R_gt: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle of `R_gt^T R` in degrees, `acos(clip((tr(R_gt^T R) - 1) / 2))`, in float32.

    Args:
      R_gt, R: (..., 3, 3) rotations; both are cast to float32 as in the reference.

    Returns:
      (...) float32 degrees.
    """
    R_gt = np.asarray(R_gt, dtype=_F32)
    R = np.asarray(R, dtype=_F32)
    if R_gt.shape[-2:] != (3, 3) or R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation_error_deg: expected (..., 3, 3) rotations, got {R_gt.shape} and {R.shape}")
    # tr(R_gt^T R) = sum of the elementwise product. torch's vectorised CPU sum of 9
    # floats adds the leftover 9th element first, then the 8 vector lanes in order.
    products = (R_gt * R).reshape(R.shape[:-2] + (9,))
    trace = products[..., 8]
    for k in range(8):
        trace = trace + products[..., k]
    cosine = np.clip(_F32(0.5) * (trace - _F32(1)), _F32(-1), _F32(1))
    # torch's float32 acos is correctly rounded where numpy's float32 arccos is not always.
    angle = np.arccos(cosine.astype(np.float64)).astype(_F32)
    return angle * _F32(180.0) / _F32(math.pi)


def translation_error(t_gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Euclidean distance `|t - t_gt|` of world-to-camera translations, in float32.

    Args:
      t_gt, t: (..., 3) translations.

    Returns:
      (...) float32, in model units.
    """
    t_gt = np.asarray(t_gt, dtype=_F32)
    t = np.asarray(t, dtype=_F32)
    if t_gt.shape[-1:] != (3,) or t.shape[-1:] != (3,):
        raise ValueError(f"translation_error: expected (..., 3) translations, got {t_gt.shape} and {t.shape}")
    return _float32_norm(t - t_gt)


def _float32_norm(vectors: np.ndarray) -> np.ndarray:
    """(..., d) float32 -> (...) float32 Euclidean norms, rounded as torch's CPU `norm` does.

    torch squares the first component, then fuses each further multiply-add (one
    rounding per step); float64 arithmetic rounded to float32 emulates the fused steps.
    """
    squared = vectors[..., 0] * vectors[..., 0]
    for k in range(1, vectors.shape[-1]):
        component = vectors[..., k].astype(np.float64)
        squared = (squared.astype(np.float64) + component * component).astype(_F32)
    return np.sqrt(squared)


def mean_reprojection_error_px(pts2d_pix: np.ndarray, pts3d_world: np.ndarray, K: np.ndarray,
                               R: np.ndarray, t: np.ndarray) -> float:
    """Mean pixel distance between matched keypoints and their 3D points projected with (R, t).

    The reference evaluates it on the ground-truth matches with the *estimated* pose and
    the query's K (the pinhole intrinsics the sample was built with).

    Args:
      pts2d_pix: (m, 2) keypoints in pixels.
      pts3d_world: (m, 3) world points, row i matched to keypoint i.
      K: (3, 3) intrinsics; R: (3, 3), t: (3,) world-to-camera pose.

    Returns:
      The mean error in pixels (float32 arithmetic as the reference); inf when m = 0.
    """
    pts2d_pix = np.asarray(pts2d_pix)
    pts3d_world = np.asarray(pts3d_world)
    if pts2d_pix.ndim != 2 or pts2d_pix.shape[1] != 2:
        raise ValueError(f"mean_reprojection_error_px: pts2d_pix must be (m, 2), got {pts2d_pix.shape}")
    if pts3d_world.shape != (len(pts2d_pix), 3):
        raise ValueError(f"mean_reprojection_error_px: pts3d_world must be ({len(pts2d_pix)}, 3), "
                         f"got {pts3d_world.shape}")
    if len(pts2d_pix) == 0:
        return math.inf
    # Projection in float64, differences in float32 (the keypoints' dtype in the reference).
    # Points behind the camera are projected too (the reference does not drop them).
    projected = geometry.project_to_pixels(pts3d_world, np.asarray(K), np.asarray(R),
                                           np.asarray(t)).astype(_F32)
    distances = _float32_norm(pts2d_pix.astype(_F32) - projected)
    return float(np.mean(distances))


def reprojection_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS_PX) -> np.ndarray:
    """Area under the recall-vs-error curve up to each threshold, in percent.

    The curve joins (0, 0) and the points (e_i, i / N) of the sorted errors with straight
    lines and stays flat from the last error below the threshold to the threshold; an
    error equal to the threshold is not counted. The area is divided by the threshold.

    Args:
      errors: (N,) per-query errors; failed queries are inf.
      thresholds: positive thresholds, in the errors' unit.

    Returns:
      (len(thresholds),) float64 percent; zeros when N = 0.
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if np.isnan(errors).any():
        raise ValueError("reprojection_auc: errors contain NaN; give failed queries an error of inf")
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if (thresholds <= 0).any():
        raise ValueError(f"reprojection_auc: thresholds must be positive, got {thresholds.tolist()}")
    n = len(errors)
    if n == 0:
        return np.zeros(len(thresholds))
    curve_err = np.concatenate([[0.0], np.sort(errors)])
    curve_recall = np.arange(n + 1) / n
    aucs = []
    for threshold in thresholds:
        below = int(np.searchsorted(curve_err, threshold, side="left"))
        err = np.append(curve_err[:below], threshold)
        recall = np.append(curve_recall[:below], curve_recall[below - 1])
        aucs.append(np.trapezoid(recall, x=err) / threshold)
    return 100.0 * np.asarray(aucs)


def error_quantiles(errors: Sequence[float], quantiles: Sequence[float] = QUANTILES) -> list[Optional[float]]:
    """Quantiles (linear interpolation) of the finite errors, in float32 as the reference.

    Args:
      errors: (N,) errors; NaN / inf entries (failed queries) are left out.

    Returns:
      One float per quantile; None for each when no error is finite.
    """
    errors = np.asarray(errors, dtype=_F32).ravel()
    finite = errors[np.isfinite(errors)]
    if len(finite) == 0:
        return [None] * len(quantiles)
    return [float(q) for q in np.quantile(finite, np.asarray(quantiles, dtype=_F32))]


def recall_name(trans_threshold: float, rot_threshold: float) -> str:
    """Key of a recall threshold pair, e.g. (0.05, 5) -> "5cm_5deg", (1, 10) -> "1m_10deg"."""
    distance = f"{trans_threshold:g}m" if trans_threshold >= 1 else f"{trans_threshold * 100:g}cm"
    return f"{distance}_{rot_threshold:g}deg"


def localization_recall(rot_err: Sequence[float], trans_err: Sequence[float],
                        thresholds: Sequence[tuple[float, float]] = RECALL_THRESHOLDS,
                        n_queries: Optional[int] = None) -> dict[str, float]:
    """Percent of queries with `t_err < t_th` and `R_err < R_th` (strict), per threshold pair.

    Args:
      rot_err: (N,) degrees; trans_err: (N,) model units; NaN / inf for failed queries
        (which never count as localised).
      thresholds: (translation, rotation in degrees) pairs.
      n_queries: denominator; defaults to N. Queries without a record count as failures.

    Returns:
      {recall_name(t_th, R_th): percent}.
    """
    rot_err = np.asarray(rot_err, dtype=_F32).ravel()
    trans_err = np.asarray(trans_err, dtype=_F32).ravel()
    if rot_err.shape != trans_err.shape:
        raise ValueError(f"localization_recall: rot_err {rot_err.shape} and trans_err {trans_err.shape} differ")
    n_queries = len(rot_err) if n_queries is None else n_queries
    if n_queries < len(rot_err):
        raise ValueError(f"localization_recall: n_queries={n_queries} is below the {len(rot_err)} errors given")
    if n_queries == 0:
        return {recall_name(t_th, r_th): 0.0 for t_th, r_th in thresholds}
    # Comparisons with NaN are False, so failed queries are never localised.
    return {recall_name(t_th, r_th): 100.0 * float(np.sum((trans_err < t_th) & (rot_err < r_th))) / n_queries
            for t_th, r_th in thresholds}


def _field_float(record: Mapping, field: str) -> float:
    value = record.get(field)
    return math.nan if value is None else float(value)


def _checked_arrays(records: Sequence[Mapping]) -> dict[str, np.ndarray]:
    """Columns of the records, with failed queries as NaN pose errors and inf reprojection error."""
    required = ("success", "R_err", "t_err", "reproj_err_px", "n2d", "n3d", "n_gt", "n_matches")
    success, rot, trans, reproj = [], [], [], []
    for index, record in enumerate(records):
        missing = [field for field in required if field not in record]
        if missing:
            raise KeyError(f"per-query record {index} ({record.get('name', '?')!r}) lacks fields {missing}")
        ok = bool(record["success"])
        r, t = _field_float(record, "R_err"), _field_float(record, "t_err")
        if ok and not (math.isfinite(r) and math.isfinite(t)):
            raise ValueError(f"per-query record {index} ({record.get('name', '?')!r}): success is True "
                             f"but R_err={record['R_err']!r}, t_err={record['t_err']!r}")
        success.append(ok)
        rot.append(r if ok else math.nan)
        trans.append(t if ok else math.nan)
        reproj.append(float(record["reproj_err_px"]) if ok else math.inf)
    counts = {field: np.asarray([record[field] for record in records], dtype=np.float64)
              for field in ("n2d", "n3d", "n_gt", "n_matches")}
    return dict(success=np.asarray(success, dtype=bool), R_err=np.asarray(rot, dtype=_F32),
                t_err=np.asarray(trans, dtype=_F32), reproj_err_px=np.asarray(reproj), **counts)


def summarize(per_query_records: Sequence[Mapping], n_queries: Optional[int] = None,
              auc_thresholds: Sequence[float] = AUC_THRESHOLDS_PX,
              recall_thresholds: Sequence[tuple[float, float]] = RECALL_THRESHOLDS) -> dict:
    """The results.json run fields from the per-query records (fields: see the module doc).

    Args:
      per_query_records: one dict per evaluated query.
      n_queries: number of queries of the run; defaults to the number of records. Queries
        without a record (e.g. an empty sample) count as failed, with infinite error.

    Returns:
      dict with n_queries, failed (queries without a pose, missing ones included),
      auc_px {"1", "5", "10"} (percent), rot_err_deg_q and trans_err_q ([q25, q50, q75]
      over the successful queries, None when there are none), recall {"5cm_5deg",
      "25cm_2deg", "50cm_5deg", "1m_10deg"} (percent of n_queries), mean_n2d, mean_n3d,
      mean_gt_matches, mean_matches (over the records), and mean_time_ms {stage: ms}
      when the records carry `time_ms`.
    """
    columns = _checked_arrays(per_query_records)
    n_records = len(per_query_records)
    n_queries = n_records if n_queries is None else n_queries
    if n_queries < n_records:
        raise ValueError(f"summarize: n_queries={n_queries} is below the {n_records} records given")
    reproj = np.concatenate([columns["reproj_err_px"], np.full(n_queries - n_records, np.inf)])
    auc = reprojection_auc(reproj, auc_thresholds)

    def mean(field: str) -> Optional[float]:
        return float(np.mean(columns[field])) if n_records else None

    summary = {
        "n_queries": int(n_queries),
        "failed": int(n_queries - columns["success"].sum()),
        "auc_px": {f"{threshold:g}": float(value) for threshold, value in zip(auc_thresholds, auc)},
        "rot_err_deg_q": error_quantiles(columns["R_err"]),
        "trans_err_q": error_quantiles(columns["t_err"]),
        "recall": localization_recall(columns["R_err"], columns["t_err"], recall_thresholds, n_queries),
        "mean_n2d": mean("n2d"),
        "mean_n3d": mean("n3d"),
        "mean_gt_matches": mean("n_gt"),
        "mean_matches": mean("n_matches"),
    }
    timed = [record["time_ms"] for record in per_query_records if record.get("time_ms")]
    if timed:
        stages = sorted({stage for times in timed for stage in times})
        summary["mean_time_ms"] = {stage: float(np.mean([times[stage] for times in timed if stage in times]))
                                   for stage in stages}
    return summary


def per_scene_medians(per_query_records: Sequence[Mapping]) -> dict[str, dict]:
    """Per scene: query count, failures and the median pose errors of its successful queries.

    Returns:
      {scene: {"n_queries", "failed", "rot_err_deg_median", "trans_err_median"}}, the
      medians None when no query of the scene succeeded; scenes in first-seen order.
    """
    by_scene: dict[str, list[Mapping]] = {}
    for index, record in enumerate(per_query_records):
        if "scene" not in record:
            raise KeyError(f"per-query record {index} ({record.get('name', '?')!r}) lacks field 'scene'")
        by_scene.setdefault(str(record["scene"]), []).append(record)
    result = {}
    for scene, records in by_scene.items():
        columns = _checked_arrays(records)
        result[scene] = {
            "n_queries": len(records),
            "failed": int(len(records) - columns["success"].sum()),
            "rot_err_deg_median": error_quantiles(columns["R_err"], (0.5,))[0],
            "trans_err_median": error_quantiles(columns["t_err"], (0.5,))[0],
        }
    return result
