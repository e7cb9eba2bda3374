"""Descriptor-free retrieval of database images for a query with a pose prior.

Co-visibility with the prior: the map points a camera at the prior pose would see (in
front of it, projecting inside the query image) form the prior view; database images are
ranked by how many of their tied points are in it, as `prepare colmap` ranks them by the
points they share with a map image. A prior can come from GPS + compass, odometry, the
previous frame of a sequence, or an earlier `localize` run (the same hloc pose format).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


def visible_in_view(xyz: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                    width: int, height: int) -> np.ndarray:
    """(n,) bool: the points (n, 3) a camera K, R, t (world-to-camera) sees in front of it
    and inside its width x height image (COLMAP's pixel convention: [0, w] x [0, h])."""
    camera = np.asarray(xyz, np.float64).reshape(-1, 3) @ np.asarray(R).T + np.asarray(t)
    in_front = camera[:, 2] > 0
    pixels = camera @ np.asarray(K, np.float64).T
    depth = np.where(in_front, camera[:, 2], 1.0)
    u, v = pixels[:, 0] / depth, pixels[:, 1] / depth
    return in_front & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)


def rank_by_prior_pose(names: Sequence[str], xyz_per_image: Sequence[np.ndarray],
                       K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
                       topk: int) -> list[str]:
    """Database image names ranked by their points visible from the prior pose.

    Args:
      names: (D,) database image names; xyz_per_image: their tied points, (n_i, 3) each.
      K, R, t: the query's intrinsics and prior pose; width, height: its image size.
    Returns:
      at most `topk` names, most visible points first, ties by name; images with no
      visible point are left out.
    """
    counts = [int(visible_in_view(xyz, K, R, t, width, height).sum()) for xyz in xyz_per_image]
    ranked = sorted((-count, name) for count, name in zip(counts, names) if count > 0)
    return [name for _, name in ranked[:topk]]
