"""The record types every data source produces, and the sample the network eats.

Sources (synthetic scenes, the released GoMatch/DGC-GNN format, COLMAP maps) all
produce `Scene` records; `data.samples` builds `Sample`s from them by one code path.

Conventions (as the reference): cameras are world-to-camera, `x_cam = R @ X + t`;
pixels are (u, v) = (column, row); a "bearing vector" is the 2-vector of normalised
image coordinates `(x/z, y/z)`; colours of records are uint8 0..255, colours of
samples are float32 in [-1, 1] (`rgb / 255 * 2 - 1`).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass
class ImageRecord:
    """One registered image of a scene (database image, query, or both).

    Attributes:
      image_id: id of the image in its scene: an int (COLMAP, MegaDepth) or a str
        (7-Scenes / Cambridge frame names in the released format).
      name: image path relative to the scene's image directory.
      K: (3, 3) float64 pinhole intrinsics.
      R: (3, 3) float64, t: (3,) float64 world-to-camera pose.
      width, height: image size in pixels.
      keypoints: (n, 2) float64 detected keypoints in pixels, unique.
      colors: (n, 3) uint8 RGB of each keypoint.
      point_ids: (m,) int64 ids of the scene points tied to a keypoint of this
        image (the database 3D points), or None when unknown (query only).
      point_keypoint_index: (m,) int64 index into `keypoints` of each tied point.
      topk: (k,) ranked database image ids (queries only), else None; int64, or an
        object / str array where image ids are strings.
      descriptors: optional (n, D) float32 keypoint descriptors (baseline only).
      observed_point_ids: (o,) int64 ids of the scene points this image observes in
        the SfM model, before they are tied to detections (what the released
        format stores as `pts3d`); None when unknown.
    """

    image_id: int | str
    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    keypoints: np.ndarray
    colors: np.ndarray
    point_ids: Optional[np.ndarray] = None
    point_keypoint_index: Optional[np.ndarray] = None
    topk: Optional[np.ndarray] = None
    descriptors: Optional[np.ndarray] = None
    observed_point_ids: Optional[np.ndarray] = None


@dataclasses.dataclass
class Scene:
    """A scene: its 3D points and its images.

    Attributes:
      name: scene id (e.g. MegaDepth "0015", "fox").
      point_ids: (P,) int64; point_xyz: (P, 3) float64 world coordinates;
      point_rgb: (P, 3) uint8 colours (float64 0..255 only where a source stores
        fractional colours). Row i of xyz/rgb belongs to point_ids[i].
      images: image_id -> ImageRecord.
      query_ids: ids of the query images, in query order.
    """

    name: str
    point_ids: np.ndarray
    point_xyz: np.ndarray
    point_rgb: np.ndarray
    images: dict[int, ImageRecord]
    query_ids: list[int]

    def point_rows(self, ids: np.ndarray) -> np.ndarray:
        """Row indices into point_xyz / point_rgb of the given point ids."""
        order = np.argsort(self.point_ids, kind="stable")
        pos = np.searchsorted(self.point_ids, ids, sorter=order)
        pos = np.clip(pos, 0, len(order) - 1)
        rows = order[pos]
        missing = self.point_ids[rows] != ids
        if np.any(missing):
            raise KeyError(f"scene {self.name}: unknown 3D point id(s) "
                           f"{np.asarray(ids)[missing][:5].tolist()}")
        return rows


@dataclasses.dataclass
class Sample:
    """One query matched against the 3D points of one or several database images.

    Attributes (M = number of 2D keypoints, N = number of 3D points):
      name: "<scene>/<query image name>".
      pts2d: (M, 2) float32 query keypoints as bearing vectors `(K^-1 [u, v, 1])[:2]`.
      pts2d_pix: (M, 2) float32 the same keypoints in pixels.
      color2d: (M, 3) float32 in [-1, 1].
      pts3d: (N, 2) float32 3D points as bearing vectors in their database camera.
      pts3d_world: (N, 3) float32 world coordinates.
      color3d: (N, 3) float32 in [-1, 1].
      matches_bin: (N + 1, M + 1) bool ground truth, rows = 3D, columns = 2D, last
        row / column = dustbins (corner false); each non-dustbin row and column has
        exactly one true entry.
      K: (3, 3), R: (3, 3), t: (3,) float32 query intrinsics and GT pose.
      db_index: (N,) int32 which database image (0..k-1 in topk order) each 3D point
        came from (all 0 when merged before matching or top-1).
      point_ids: (N,) int64 scene point id of each 3D point.
      image_size: (width, height) of the query image.
    """

    name: str
    pts2d: np.ndarray
    pts2d_pix: np.ndarray
    color2d: np.ndarray
    pts3d: np.ndarray
    pts3d_world: np.ndarray
    color3d: np.ndarray
    matches_bin: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    db_index: np.ndarray
    point_ids: np.ndarray
    image_size: tuple[int, int] = (0, 0)

    @property
    def num_2d(self) -> int:
        return int(self.pts2d.shape[0])

    @property
    def num_3d(self) -> int:
        return int(self.pts3d.shape[0])

    @property
    def num_gt_matches(self) -> int:
        return int(self.matches_bin[:-1, :-1].sum())


class BadSampleError(ValueError):
    """A record or sample that cannot be used; the message names the item and field."""
