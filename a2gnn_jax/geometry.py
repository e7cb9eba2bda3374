"""Camera geometry shared by the data pipeline, the losses, the metrics and the network.

Every function works on numpy arrays and on jax arrays alike: the array module is
picked from the inputs (`jax.numpy` if any input is a jax array or tracer, else
`numpy`), so host-side data code stays in numpy (float64 if given float64) and
jitted code stays traceable. Leading batch axes `...` broadcast.

Conventions (as the reference): `x_cam = R @ X + t` (world to camera); pixels are
(u, v) = (column, row); a bearing vector is the 2-vector of normalised image
coordinates `(x/z, y/z)`, not a unit 3-vector.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays):
    """`jax.numpy` if any argument is a jax array (or tracer), else `numpy`."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def bearing_vectors_from_pixels(pix, K):
    """First two components of `K^-1 [u, v, 1]`.

    Args:
      pix: (..., n, 2) pixel coordinates (u, v).
      K: (..., 3, 3) pinhole intrinsics.
    Returns:
      (..., n, 2) bearing vectors.
    """
    xp = array_module(pix, K)
    K_inv = xp.linalg.inv(K)
    # K^-1 @ [u, v, 1]^T for every point, keeping only the x and y rows.
    return (xp.einsum("...ij,...nj->...ni", K_inv[..., :2, :2], pix)
            + K_inv[..., None, :2, 2])


def world_to_camera(xyz, R, t):
    """`R @ X + t` for every point.

    Args:
      xyz: (..., n, 3) world points; R: (..., 3, 3); t: (..., 3).
    Returns:
      (..., n, 3) camera coordinates.
    """
    xp = array_module(xyz, R, t)
    return xp.einsum("...ij,...nj->...ni", R, xyz) + t[..., None, :]


def bearing_vectors_of_world_points(xyz, R, t):
    """Bearing vectors `(x/z, y/z)` of world points in camera (R, t), and their depth z.

    Points with depth <= 0 (behind the camera) get meaningless bearing vectors;
    callers that may see them must check `depth`.

    Args:
      xyz: (..., n, 3) world points; R: (..., 3, 3); t: (..., 3).
    Returns:
      bv: (..., n, 2) bearing vectors; depth: (..., n) camera z.
    """
    xyz_cam = world_to_camera(xyz, R, t)
    depth = xyz_cam[..., 2]
    return xyz_cam[..., :2] / depth[..., None], depth


def project_to_pixels(xyz, K, R, t):
    """Pinhole projection `K (R X + t)`, dehomogenised, in pixels (u, v).

    Args:
      xyz: (..., n, 3) world points; K, R: (..., 3, 3); t: (..., 3).
    Returns:
      (..., n, 2) pixel coordinates.
    """
    xp = array_module(xyz, K, R, t)
    xyz_cam = world_to_camera(xyz, R, t)
    homogeneous = xp.einsum("...ij,...nj->...ni", K, xyz_cam)
    return homogeneous[..., :2] / homogeneous[..., 2:3]


def reprojection_errors_normalized(bv2d, xyz, R, t):
    """Distance, in normalised image coordinates, between keypoints and projected points.

    This is the quantity the classifier labels and the GT matching threshold use:
    `| bv2d - (x/z, y/z) |` with `(x, y, z) = R @ X + t`.

    Args:
      bv2d: (..., n, 2) keypoint bearing vectors (already paired with `xyz`).
      xyz: (..., n, 3) world points; R: (..., 3, 3); t: (..., 3).
    Returns:
      (..., n) Euclidean distances.
    """
    xp = array_module(bv2d, xyz, R, t)
    projected, _ = bearing_vectors_of_world_points(xyz, R, t)
    return xp.sqrt(xp.sum((bv2d - projected) ** 2, axis=-1))
