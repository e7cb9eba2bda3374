"""Pictures of maps and localisations (matplotlib PNGs, written atomically).

- `plot_top_view`: a map seen from above: its 3D points in their colours, the database
  cameras and the localised queries (centre and viewing direction);
- `plot_query_matches`: a query image with its accepted matches, RANSAC inliers and
  outliers in two colours, and beside each the reprojection of its 3D point under the
  estimated pose.

"Above" is the direction opposite to the cameras' mean image-down axis (photos are taken
upright), or, when those disagree, the normal of the points' flattest spread.
"""
from __future__ import annotations

import os
import pathlib
import tempfile
from typing import Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)
import numpy as np  # noqa: E402

INLIER_COLOR = "#1a9850"
OUTLIER_COLOR = "#d73027"
REPROJECTED_COLOR = "#00bfff"
DATABASE_COLOR = "#4575b4"
QUERY_COLOR = "#f46d43"
MAX_DRAWN_POINTS = 30000


def camera_centers(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(C, 3, 3), (C, 3) world-to-camera poses -> (C, 3) centres `-R^T t`."""
    return -np.einsum("cji,cj->ci", R, t)


def up_direction(R: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(3,) unit world "up": minus the mean image-down axis (camera y) of the cameras
    `R` (C, 3, 3), or the normal of the flattest spread of `points` (P, 3) when the
    cameras' axes disagree (their mean is shorter than 0.5)."""
    down = R[:, 1, :] if len(R) else np.zeros((0, 3))      # camera y in world: row 1 of R
    mean = down.mean(axis=0) if len(down) else np.zeros(3)
    if np.linalg.norm(mean) >= 0.5:
        return -mean / np.linalg.norm(mean)
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][-1]


def ground_axes(up: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal axes of the ground plane: the points' main horizontal spread,
    then `up x` it, so that the plot is seen from above (right-handed)."""
    flat = points - np.outer(points @ up, up)
    flat = flat - flat.mean(axis=0)
    if len(flat) >= 2 and np.linalg.norm(flat) > 0:
        first = np.linalg.svd(flat, full_matrices=False)[2][0]
    else:
        first = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    first = first - (first @ up) * up
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(up, first)])


def _save(figure, path: pathlib.Path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(handle)
    try:
        figure.savefig(staging, dpi=120, bbox_inches="tight")
        os.replace(staging, path)
    finally:
        plt.close(figure)
        if os.path.exists(staging):
            os.remove(staging)
    return path


def plot_top_view(path: str | pathlib.Path, point_xyz: np.ndarray, point_rgb: np.ndarray,
                  database_R: np.ndarray, database_t: np.ndarray,
                  query_names: Sequence[str] = (), query_R: Optional[np.ndarray] = None,
                  query_t: Optional[np.ndarray] = None, title: str = "") -> pathlib.Path:
    """The map from above, as a PNG.

    Args:
      point_xyz: (P, 3) world points; point_rgb: (P, 3) uint8 colours.
      database_R: (D, 3, 3), database_t: (D, 3) database cameras (world-to-camera).
      query_names, query_R (Q, 3, 3), query_t (Q, 3): localised queries, labelled.
    """
    point_xyz = np.asarray(point_xyz, np.float64).reshape(-1, 3)
    point_rgb = np.asarray(point_rgb).reshape(-1, 3)
    database_R = np.asarray(database_R, np.float64).reshape(-1, 3, 3)
    database_t = np.asarray(database_t, np.float64).reshape(-1, 3)
    query_R = np.zeros((0, 3, 3)) if query_R is None else np.asarray(query_R).reshape(-1, 3, 3)
    query_t = np.zeros((0, 3)) if query_t is None else np.asarray(query_t).reshape(-1, 3)
    if len(point_xyz) > MAX_DRAWN_POINTS:   # a fixed draw, so the picture is reproducible
        keep = np.random.default_rng(0).choice(len(point_xyz), MAX_DRAWN_POINTS, replace=False)
        point_xyz, point_rgb = point_xyz[keep], point_rgb[keep]
    all_R = np.concatenate([database_R, query_R])
    reference = point_xyz if len(point_xyz) >= 3 else camera_centers(all_R, np.concatenate(
        [database_t, query_t]))
    up = up_direction(all_R, reference)
    axes = ground_axes(up, reference)

    figure, ax = plt.subplots(figsize=(8, 8))
    flat = point_xyz @ axes.T
    ax.scatter(flat[:, 0], flat[:, 1], s=1.5, c=point_rgb / 255.0, linewidths=0,
               label=f"{len(point_xyz)} 3D points")
    # Robust limits (2..98 % of the points, every camera): strays would shrink the scene.
    bounds = [np.percentile(flat, [2, 98], axis=0)] if len(flat) else []
    for R, t, color, label in ((database_R, database_t, DATABASE_COLOR,
                                f"{len(database_R)} database cameras"),
                               (query_R, query_t, QUERY_COLOR,
                                f"{len(query_R)} localised queries")):
        if not len(R):
            continue
        centres = camera_centers(R, t) @ axes.T
        looking = R[:, 2, :] @ axes.T                          # camera z in world: row 2 of R
        ax.quiver(centres[:, 0], centres[:, 1], looking[:, 0], looking[:, 1], color=color,
                  angles="xy", scale_units="width", scale=25, width=0.004, label=label)
        ax.scatter(centres[:, 0], centres[:, 1], s=14, color=color)
        bounds.append(np.stack([centres.min(axis=0), centres.max(axis=0)]))
    for name, (x, y) in zip(query_names, camera_centers(query_R, query_t) @ axes.T):
        ax.annotate(pathlib.PurePosixPath(name).name, (x, y), fontsize=7, color=QUERY_COLOR,
                    xytext=(3, 3), textcoords="offset points")
    if bounds:
        low = np.min([bound[0] for bound in bounds], axis=0)
        high = np.max([bound[1] for bound in bounds], axis=0)
        margin = 0.08 * float(np.max(high - low) or 1.0)
        ax.set_xlim(low[0] - margin, high[0] + margin)
        ax.set_ylim(low[1] - margin, high[1] + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("ground axis 1 (map units)")
    ax.set_ylabel("ground axis 2 (map units)")
    ax.set_title(title or "map seen from above")
    ax.legend(loc="upper right", fontsize=8, markerscale=4)
    return _save(figure, path)


def project_points(K: np.ndarray, R: np.ndarray, t: np.ndarray, xyz: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) world points -> (P, 2) pixels under K, R, t and (P,) whether in front."""
    camera = np.asarray(xyz, np.float64) @ np.asarray(R).T + np.asarray(t)
    depth = camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (camera @ np.asarray(K).T)[:, :2] / depth[:, None]
    return pixels, depth > 0


def plot_query_matches(path: str | pathlib.Path, image_rgb: np.ndarray,
                       keypoints: np.ndarray, xyz: np.ndarray, inliers: np.ndarray,
                       K: np.ndarray, R: Optional[np.ndarray], t: Optional[np.ndarray],
                       title: str = "") -> pathlib.Path:
    """A query with its accepted matches, as a PNG.

    Args:
      image_rgb: (H, W, 3) uint8 query image.
      keypoints: (P, 2) pixels of the matched keypoints (top-left pixel centre (0.5, 0.5),
        as COLMAP); xyz: (P, 3) their matched 3D points; inliers: (P,) bool RANSAC inliers.
      K, R, t: the query's intrinsics and estimated pose (R, t None: no pose; no
        reprojections are drawn).
    """
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 2)
    inliers = np.asarray(inliers, bool).reshape(-1)
    height, width = image_rgb.shape[:2]
    figure, ax = plt.subplots(figsize=(8, 8 * height / max(width, 1)))
    # imshow's pixel (0, 0) spans [-0.5, 0.5]: shift COLMAP's convention by half a pixel.
    ax.imshow(image_rgb, extent=(0, width, height, 0))
    if R is not None and t is not None and len(keypoints):
        reprojected, in_front = project_points(K, R, t, xyz)
        shown = in_front & np.all(np.isfinite(reprojected), axis=1)
        for (x0, y0), (x1, y1) in zip(keypoints[shown], reprojected[shown]):
            ax.plot([x0, x1], [y0, y1], color=REPROJECTED_COLOR, linewidth=0.6)
        ax.scatter(reprojected[shown, 0], reprojected[shown, 1], marker="+", s=18,
                   color=REPROJECTED_COLOR, linewidths=0.8,
                   label="3D point reprojected (estimated pose)")
    for mask, color, label in ((inliers, INLIER_COLOR, "inlier"),
                               (~inliers, OUTLIER_COLOR, "outlier")):
        ax.scatter(keypoints[mask, 0], keypoints[mask, 1], s=10, facecolors="none",
                   edgecolors=color, linewidths=0.9, label=f"{int(mask.sum())} {label}s")
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return _save(figure, path)
