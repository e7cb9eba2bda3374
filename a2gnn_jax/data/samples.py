"""From a `Scene` and a query id to `Sample`s: one code path for every data source.

The steps and their order follow the reference loader (a2gnn/data/datasets.py and
data_processing.py of YejunZhang/a2-gnn), so that with the same settings and the same
random generator state a sample is the one the reference yields:

1. take the query's first `topk` retrieved database images (or `topk` of them at random);
2. collect the 3D points tied to each database image, as bearing vectors in that image's
   camera; with merge="after" each image keeps its own points (subsampled to the maximum
   on its own), with merge="before" and `topk` > 1 points seen by several images are merged
   by id (sorted by id, the first image in top-k order wins);
3. evaluation (`outlier_rate=(0, 1)`): subsample the merged points to the maximum;
   fewer than the minimum is an unusable sample;
4. ground truth: mutual nearest neighbours, in normalised image coordinates and closer than
   `inls2d_thres`, between the query keypoints and the projections with the query's pose of
   the points in front of the query camera; every other keypoint / point is an outlier;
5. training (any other `outlier_rate`): draw inliers and 2D / 3D outliers to the exact
   outlier rate and the point bounds, then shuffle the 3D order, then the 2D order.

Random draws go through the `rng` argument only. A `np.random.Generator` is the normal
choice; a legacy `np.random.RandomState` seeded like the reference's global generator makes
the same draws as the reference, in the same order.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence, Union

import numpy as np
from scipy.spatial import cKDTree

from a2gnn_jax.network import geometry
from a2gnn_jax.data.records import BadSampleError, ImageRecord, Sample, Scene

RandomGenerator = Union[np.random.Generator, np.random.RandomState]

EVAL_OUTLIER_RATE = (0.0, 1.0)
TRAIN_OUTLIER_RATE = (0.5, 0.5)
TRAIN_NPTS = (100, 1024)
EVAL_NPTS = (10, 1024)


# ----------------------------------------------------------------------------- geometry
def usable_projections(K: np.ndarray, R: np.ndarray, t: np.ndarray, xyz: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (pixels (N, 2), usable (N,) bool: in front (z >= 0, as the
    reference), finite)."""
    pixels, depth = geometry.pixels_and_depth(xyz, K, R, t)
    return pixels, (depth >= 0) & np.all(np.isfinite(pixels), axis=1)


def mutual_nearest_neighbors(points_a: np.ndarray, points_b: np.ndarray,
                             threshold: Optional[float] = None
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours (Euclidean) between (A, 2) and (B, 2) point sets.

    Returns `(index_a, index_b)` int64, sorted by index_a; with a threshold only pairs
    strictly closer than it are kept (a threshold of 0 or None means none, as the
    reference). The same k-d tree as the reference decides ties between equal distances.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(points_a) == 0 or len(points_b) == 0:
        return empty, empty
    dist_ab, nn_ab = cKDTree(points_b).query(points_a)
    _, nn_ba = cKDTree(points_a).query(points_b)
    index_a = np.arange(len(points_a))
    # A point without a neighbour (distances overflowing to inf) gets the index len(tree).
    found = nn_ab < len(points_b)
    mutual = found & (nn_ba[np.where(found, nn_ab, 0)] == index_a)
    if threshold:
        mutual &= dist_ab < threshold
    return index_a[mutual].astype(np.int64), nn_ab[mutual].astype(np.int64)


def align_database_points(keypoints: np.ndarray, K: np.ndarray, R: np.ndarray,
                          t: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ties observed 3D points to detected keypoints of a database image.

    Mutual nearest neighbours in pixels, without a distance threshold, between the
    keypoints (n, 2) and the pixel projections of the points (m, 3) in front of the camera.

    Returns:
      keypoint_index: (a,) int64 increasing index into `keypoints`.
      point_index: (a,) int64 index into `xyz` of the point tied to each.
    """
    pixels, usable = usable_projections(K, R, t, xyz)
    usable_rows = np.flatnonzero(usable)
    keypoint_index, usable_index = mutual_nearest_neighbors(keypoints, pixels[usable_rows])
    return keypoint_index, usable_rows[usable_index].astype(np.int64)


def ground_truth_matches(pixels: np.ndarray, xyz: np.ndarray, K: np.ndarray,
                         R: np.ndarray, t: np.ndarray, threshold: float = 0.001
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth 2D-3D matches of a query (reference `compute_gt_2d3d_match`).

    Mutual nearest neighbours in normalised coordinates, closer than `threshold`, between
    keypoints (M, 2) in pixels and the query-pose projections of the points (N, 3) in front
    of the query camera. The projections go to pixels and back through K as the reference.

    Returns `(index_2d, index_3d)` int64, sorted by the 2D index.
    """
    projected, usable = usable_projections(K, R, t, xyz)
    usable_rows = np.flatnonzero(usable)
    keypoints_normalized = geometry.bearing_vectors_from_pixels(pixels, K)
    projected_normalized = geometry.bearing_vectors_from_pixels(projected[usable_rows], K)
    index_2d, usable_index = mutual_nearest_neighbors(
        keypoints_normalized, projected_normalized, threshold=threshold)
    return index_2d, usable_rows[usable_index].astype(np.int64)


def assignment_matrix(index_2d: np.ndarray, index_3d: np.ndarray, num_2d: int, num_3d: int
                      ) -> np.ndarray:
    """(N + 1, M + 1) bool: the matches, unmatched 3D rows -> dustbin column, unmatched
    2D columns -> dustbin row, corner false."""
    matches = np.zeros((num_3d + 1, num_2d + 1), dtype=bool)
    matches[index_3d, index_2d] = True
    matches[:-1, -1] = ~matches[:-1, :-1].any(axis=1)
    matches[-1, :-1] = ~matches[:-1, :-1].any(axis=0)
    return matches


# ------------------------------------------------------------------- outlier-rate control
def outlier_controlled_counts(num_inliers: int, num_outliers_2d: int, num_outliers_3d: int,
                              outlier_rate: Union[float, Sequence[float]],
                              npts: Union[int, Sequence[int]]) -> tuple[int, int, int]:
    """How many inliers, 2D outliers and 3D outliers to keep (reference
    `enforce_outlier_rate_and_npts`); all zero when the sample would fall under the minimum.

    With a fixed rate r (the default 0.5) both sides get exactly r outliers: the inliers
    are cut to what the outliers allow, outliers capped to what the inliers allow, and the
    three numbers rescaled together (int truncation) under the maximum.
    """
    rate_min, rate_max = ((outlier_rate, outlier_rate) if np.isscalar(outlier_rate)
                          else tuple(outlier_rate))
    npts_min, npts_max = (0, npts) if np.isscalar(npts) else tuple(npts)
    ni, no2d, no3d = num_inliers, num_outliers_2d, num_outliers_3d
    if ni + no2d == 0 or ni + no3d == 0:
        return 0, 0, 0
    if min(no2d / (ni + no2d), no3d / (ni + no3d)) < rate_min:
        ni = int(min(no2d, no3d) * (1 - rate_min) / rate_min)
    if 0 <= rate_max < 1:
        max_outliers = int(ni * rate_max / (1 - rate_max))
    else:
        max_outliers = max(no2d, no3d)
    no2d = min(no2d, max_outliers)
    no3d = min(no3d, max_outliers)
    if npts_max > 0 and max(no2d, no3d) + ni > npts_max:
        scale = npts_max / (ni + max(no2d, no3d))
        ni, no2d, no3d = int(scale * ni), int(scale * no2d), int(scale * no3d)
    if min(no2d, no3d) + ni < npts_min:
        return 0, 0, 0
    return ni, no2d, no3d


def subsample_to_outlier_rate(index_2d: np.ndarray, index_3d: np.ndarray,
                              outliers_2d: np.ndarray, outliers_3d: np.ndarray,
                              outlier_rate, npts, rng: RandomGenerator, shuffle: bool = True
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draws the training subset (reference `subsample_points_indices`).

    Draw order (it fixes the random stream): inliers, 2D outliers, 3D outliers, then the
    3D permutation, then the 2D permutation.

    Returns:
      keep_2d: (m,) indices of the kept keypoints, in sample order.
      keep_3d: (n,) indices of the kept points, in sample order.
      match_of_2d: (m,) int64 sample-order 3D index matched to each kept keypoint, or -1.
    """
    ni, no2d, no3d = outlier_controlled_counts(
        len(index_2d), len(outliers_2d), len(outliers_3d), outlier_rate, npts)
    inliers = rng.choice(len(index_2d), ni, replace=False)
    picked_outliers_2d = rng.choice(len(outliers_2d), no2d, replace=False)
    picked_outliers_3d = rng.choice(len(outliers_3d), no3d, replace=False)
    keep_2d = np.concatenate([index_2d[inliers], outliers_2d[picked_outliers_2d]])
    keep_3d = np.concatenate([index_3d[inliers], outliers_3d[picked_outliers_3d]])
    match_of_2d = np.concatenate([np.arange(ni), np.full(no2d, -1)]).astype(np.int64)
    if shuffle:
        order_3d = rng.permutation(np.arange(len(keep_3d)))
        keep_3d = keep_3d[order_3d]
        match_of_2d[:ni] = np.argsort(order_3d)[match_of_2d[:ni]]
        order_2d = rng.permutation(np.arange(len(keep_2d)))
        keep_2d = keep_2d[order_2d]
        match_of_2d = match_of_2d[order_2d]
    return keep_2d, keep_3d, match_of_2d


# ------------------------------------------------------------------------ sample building
def _colors_to_unit_range(rgb: np.ndarray) -> np.ndarray:
    return ((rgb / 255) * 2 - 1).astype(np.float32)


def _retrieved_images(scene: Scene, query: ImageRecord, topk: int, random_topk: bool,
                      rng: RandomGenerator) -> list[ImageRecord]:
    where = f"scene {scene.name} query {query.image_id} ({query.name})"
    if query.topk is None or len(query.topk) == 0:
        raise BadSampleError(f"{where}: field topk is {query.topk!r}: no database image")
    count = min(topk, len(query.topk))
    chosen = (rng.choice(query.topk, count, replace=False) if random_topk
              else query.topk[:count])
    images = []
    for image_id in chosen:
        image_id = image_id.item() if isinstance(image_id, np.generic) else image_id
        if image_id not in scene.images:
            raise BadSampleError(f"{where}: topk names image {image_id!r}, not in the scene")
        database = scene.images[image_id]
        if database.point_ids is None:
            raise BadSampleError(f"{where}: database image {image_id!r} ({database.name}) "
                                 "has point_ids=None (unknown 3D points)")
        images.append(database)
    return images


def from_retrieval_rank(scene: Scene, query_id, rank: int) -> Scene:
    """The scene with the query's retrieval list starting at its `rank`-th image (1 = the
    list as retrieved), so that top-1 samples match the query against that image alone.

    More (query, database image) pairs from a scene with few images: a scene of ten
    photos gives ten top-1 queries, and thirty pairs at ranks 1..3. Only the query's
    record is copied; the rest of the scene is shared.

    Raises:
      BadSampleError: the query has fewer than `rank` retrieved images.
    """
    if rank < 1:
        raise ValueError(f"retrieval rank {rank}: expected >= 1")
    if rank == 1:
        return scene
    if query_id not in scene.images:
        raise BadSampleError(f"scene {scene.name}: query id {query_id!r} is not an image")
    query = scene.images[query_id]
    retrieved = 0 if query.topk is None else len(query.topk)
    if retrieved < rank:
        raise BadSampleError(f"scene {scene.name} query {query_id!r} ({query.name}): field "
                             f"topk holds {retrieved} image(s), no retrieval rank {rank}")
    images = dict(scene.images)
    images[query_id] = dataclasses.replace(query, topk=query.topk[rank - 1:])
    return dataclasses.replace(scene, images=images)


class _DatabasePoints:
    """The 3D side before ground truth: unmerged per-image points and their merge."""

    def __init__(self, scene: Scene, databases: list[ImageRecord], topk: int,
                 per_image_npts: Optional[tuple[int, int]], rng: RandomGenerator):
        ids, bearings, source = [], [], []
        for position, database in enumerate(databases):
            point_ids = np.asarray(database.point_ids)
            if len(point_ids) == 0:
                continue
            if per_image_npts is not None:
                if len(point_ids) < per_image_npts[0]:
                    continue
                if len(point_ids) > per_image_npts[1]:
                    point_ids = rng.choice(point_ids, per_image_npts[1], replace=False)
            xyz = scene.point_xyz[scene.point_rows(point_ids)]
            bearings.append(geometry.bearing_vectors_of_world_points(
                xyz, database.R, database.t)[0])
            ids.append(point_ids)
            source.append(np.full(len(point_ids), position, dtype=np.int32))
        if not ids:
            raise BadSampleError(
                f"scene {scene.name}: none of the retrieved images "
                f"{[d.image_id for d in databases]} has usable 3D points")
        self.ids = np.concatenate(ids).astype(np.int64)
        self.bearings = np.concatenate(bearings)
        self.source = np.concatenate(source)
        rows = scene.point_rows(self.ids)
        self.xyz = scene.point_xyz[rows]
        self.rgb = scene.point_rgb[rows]
        # The reference merges by id whenever more than one view was asked for.
        if topk == 1:
            self.first = self.inverse = np.arange(len(self.ids))
        else:
            _, self.first, self.inverse = np.unique(
                self.ids, return_index=True, return_inverse=True)

    def merged(self, subset: Optional[np.ndarray] = None) -> dict:
        rows = self.first if subset is None else self.first[subset]
        return dict(ids=self.ids[rows], bearings=self.bearings[rows], xyz=self.xyz[rows],
                    rgb=self.rgb[rows], source=self.source[rows])


def _make_sample(scene: Scene, query: ImageRecord, keypoints: np.ndarray,
                 keypoint_rgb: np.ndarray, points: dict, matches: np.ndarray) -> Sample:
    return Sample(
        name=f"{scene.name}/{query.name}",
        pts2d=geometry.bearing_vectors_from_pixels(keypoints, query.K).astype(np.float32),
        pts2d_pix=keypoints.astype(np.float32),
        color2d=_colors_to_unit_range(keypoint_rgb),
        pts3d=points["bearings"].astype(np.float32),
        pts3d_world=points["xyz"].astype(np.float32),
        color3d=_colors_to_unit_range(points["rgb"]),
        matches_bin=matches,
        K=np.asarray(query.K, np.float32),
        R=np.asarray(query.R, np.float32),
        t=np.asarray(query.t, np.float32),
        db_index=points["source"].astype(np.int32),
        point_ids=points["ids"].astype(np.int64),
        image_size=(int(query.width), int(query.height)),
    )


def _take(points: dict, rows: np.ndarray) -> dict:
    return {key: value[rows] for key, value in points.items()}


def build_sample(scene: Scene, query_id, topk: int = 1, merge: str = "before",
                 npts: Sequence[int] = EVAL_NPTS,
                 outlier_rate: Union[float, Sequence[float]] = EVAL_OUTLIER_RATE,
                 inls2d_thres: float = 0.001, rng: Optional[RandomGenerator] = None,
                 shuffle: Optional[bool] = None, random_topk: bool = False
                 ) -> Union[Sample, list[Sample]]:
    """The sample(s) of one query.

    Args:
      scene: the scene; its database images must have `point_ids`.
      query_id: key of the query in `scene.images`.
      topk: how many retrieved database images to use.
      merge: "before": one Sample with the points of all `topk` images merged by id;
        "after": a list with one Sample per database image (each matched on its own; the
        caller merges the matches by point id). Its ground truth is the merged one
        restricted to that image's points, so stacking the samples' rows by point id gives
        back the ground truth of the merged points exactly as the reference scores it.
      npts: (min, max) points per side. Evaluation: more 3D points than max are subsampled
        at random, fewer than min is unusable (as the reference; the 2D side, which the
        reference never has above 1024, is subsampled the same way, keeping its order).
        Training: the bounds of the outlier-rate control.
      outlier_rate: (0, 1) = evaluation, keep every point; else (min, max) or a float rate
        enforced on both sides (training).
      inls2d_thres: ground-truth threshold in normalised coordinates.
      rng: random generator (a seeded default one when None).
      shuffle: None = as the reference (training shuffles, evaluation keeps the keypoint
        order); True / False forces it. Shuffling permutes the 3D side, then the 2D side.
      random_topk: draw the `topk` images at random among the retrieved ones.

    Raises:
      BadSampleError: naming the query and the reason, for a sample that cannot be built
        (no retrieved image with points, fewer points than `npts[0]`, ...).
    """
    if merge not in ("before", "after"):
        raise ValueError(f"merge={merge!r}: expected 'before' or 'after'")
    rng = np.random.default_rng(0) if rng is None else rng
    npts = (int(npts[0]), int(npts[1]))
    training = not (np.ndim(outlier_rate) == 1 and tuple(float(r) for r in outlier_rate)
                    == EVAL_OUTLIER_RATE)
    if training and merge == "after":
        raise ValueError("outlier-rate control (training) needs merge='before'; the "
                         "reference has no per-image training samples")
    shuffle = training if shuffle is None else shuffle
    if query_id not in scene.images:
        raise BadSampleError(f"scene {scene.name}: query id {query_id!r} is not an image")
    query = scene.images[query_id]
    where = f"scene {scene.name} query {query_id!r} ({query.name})"
    keypoints = np.asarray(query.keypoints, np.float64)
    keypoint_rgb = np.asarray(query.colors)

    databases = _retrieved_images(scene, query, topk, random_topk, rng)
    database_points = _DatabasePoints(scene, databases, topk,
                                      npts if merge == "after" else None, rng)

    if training:
        points = database_points.merged()
        index_2d, index_3d = ground_truth_matches(keypoints, points["xyz"], query.K,
                                                  query.R, query.t, inls2d_thres)
        outliers_2d = np.flatnonzero(~np.isin(np.arange(len(keypoints)), index_2d))
        outliers_3d = np.flatnonzero(~np.isin(np.arange(len(points["ids"])), index_3d))
        keep_2d, keep_3d, match_of_2d = subsample_to_outlier_rate(
            index_2d, index_3d, outliers_2d, outliers_3d, outlier_rate, npts, rng, shuffle)
        if len(keep_2d) == 0:
            raise BadSampleError(
                f"{where}: {len(index_2d)} inliers, {len(outliers_2d)} 2D / "
                f"{len(outliers_3d)} 3D outliers cannot give outlier_rate={outlier_rate} "
                f"with at least npts[0]={npts[0]} points")
        matched = match_of_2d >= 0
        matches = assignment_matrix(np.flatnonzero(matched), match_of_2d[matched],
                                    len(keep_2d), len(keep_3d))
        return _make_sample(scene, query, keypoints[keep_2d], keypoint_rgb[keep_2d],
                            _take(points, keep_3d), matches)

    if merge == "before":
        num_merged = len(database_points.first)
        subset = None
        if num_merged > npts[1]:
            subset = rng.choice(num_merged, npts[1], replace=False)
        elif num_merged < npts[0]:
            raise BadSampleError(f"{where}: {num_merged} 3D points, fewer than "
                                 f"npts[0]={npts[0]}")
        points = database_points.merged(subset)
    else:
        points = database_points.merged()
    keep_2d = np.arange(len(keypoints))
    if len(keypoints) > npts[1]:
        keep_2d = np.sort(rng.choice(len(keypoints), npts[1], replace=False))
    if len(keep_2d) < npts[0]:
        raise BadSampleError(f"{where}: {len(keep_2d)} keypoints, fewer than "
                             f"npts[0]={npts[0]}")
    keypoints, keypoint_rgb = keypoints[keep_2d], keypoint_rgb[keep_2d]
    index_2d, index_3d = ground_truth_matches(keypoints, points["xyz"], query.K, query.R,
                                              query.t, inls2d_thres)
    if merge == "before":
        order_2d, order_3d = np.arange(len(keypoints)), np.arange(len(points["ids"]))
        if shuffle:
            order_3d = rng.permutation(len(order_3d))
            order_2d = rng.permutation(len(order_2d))
        merged_matches = assignment_matrix(index_2d, index_3d, len(keypoints),
                                           len(points["ids"]))
        matches = _reorder_assignment(merged_matches, order_3d, order_2d)
        return _make_sample(scene, query, keypoints[order_2d], keypoint_rgb[order_2d],
                            _take(points, order_3d), matches)

    samples = []
    match_of_merged = np.full(len(points["ids"]), -1, dtype=np.int64)
    match_of_merged[index_3d] = index_2d
    for position in np.unique(database_points.source):
        rows = np.flatnonzero(database_points.source == position)
        own = dict(ids=database_points.ids[rows], bearings=database_points.bearings[rows],
                   xyz=database_points.xyz[rows], rgb=database_points.rgb[rows],
                   source=database_points.source[rows])
        own_match = match_of_merged[database_points.inverse[rows]]
        order_2d, order_3d = np.arange(len(keypoints)), np.arange(len(rows))
        if shuffle:
            order_3d = rng.permutation(len(order_3d))
            order_2d = rng.permutation(len(order_2d))
        matched = own_match >= 0
        own_matches = assignment_matrix(own_match[matched], np.flatnonzero(matched),
                                        len(keypoints), len(rows))
        samples.append(_make_sample(
            scene, query, keypoints[order_2d], keypoint_rgb[order_2d], _take(own, order_3d),
            _reorder_assignment(own_matches, order_3d, order_2d)))
    return samples


def _reorder_assignment(matches: np.ndarray, order_3d: np.ndarray, order_2d: np.ndarray
                        ) -> np.ndarray:
    """Permutes the non-dustbin rows / columns of an assignment matrix."""
    rows = np.append(order_3d, len(order_3d))
    cols = np.append(order_2d, len(order_2d))
    return matches[np.ix_(rows, cols)]

