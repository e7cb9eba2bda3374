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

import contextlib

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays):
    """`jax.numpy` if any argument is a jax array (or tracer), else `numpy`."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _quiet(xp):
    """numpy's divide warnings off (a point at depth 0 projects to inf / nan, which the
    callers mask); nothing for jax."""
    return np.errstate(divide="ignore", invalid="ignore") if xp is np else contextlib.nullcontext()


def _transpose(matrix):
    return array_module(matrix).swapaxes(matrix, -1, -2)


def _homogeneous(points):
    """(..., n, 2) -> (..., n, 3) with a last coordinate 1."""
    xp = array_module(points)
    return xp.concatenate([points, xp.ones(points.shape[:-1] + (1,), points.dtype)], axis=-1)


def bearing_vectors_from_pixels(pix, K):
    """First two components of `K^-1 [u, v, 1]`, in the dtype of `pix`.

    Solved with K rather than multiplied by its inverse, as the reference does, so that
    the values agree with it to the last bit.

    Args:
      pix: (..., n, 2) pixel coordinates (u, v).
      K: (..., 3, 3) pinhole intrinsics.
    Returns:
      (..., n, 2) bearing vectors.
    """
    xp = array_module(pix, K)
    solved = xp.linalg.solve(K, _transpose(_homogeneous(pix)))     # (..., 3, n)
    return _transpose(solved[..., :2, :]).astype(pix.dtype)


def world_to_camera(xyz, R, t):
    """`R @ X + t` for every point.

    Args:
      xyz: (..., n, 3) world points; R: (..., 3, 3); t: (..., 3).
    Returns:
      (..., n, 3) camera coordinates.
    """
    return xyz @ _transpose(R) + t[..., None, :]


def bearing_vectors_of_world_points(xyz, R, t):
    """Bearing vectors `(x/z, y/z)` of world points in camera (R, t), and their depth z.

    Points with depth <= 0 (behind the camera) get meaningless bearing vectors (inf / nan
    at depth 0); callers that may see them must check `depth`.

    Args:
      xyz: (..., n, 3) world points; R: (..., 3, 3); t: (..., 3).
    Returns:
      bv: (..., n, 2) bearing vectors; depth: (..., n) camera z.
    """
    xyz_cam = world_to_camera(xyz, R, t)
    with _quiet(array_module(xyz_cam)):
        bv = xyz_cam[..., :2] / xyz_cam[..., 2:3]
    return bv, xyz_cam[..., 2]


def pixels_and_depth(xyz, K, R, t):
    """Pinhole projection `K [x/z, y/z, 1]` in pixels (u, v), and the camera depth z.

    Args:
      xyz: (..., n, 3) world points; K, R: (..., 3, 3); t: (..., 3).
    Returns:
      pixels: (..., n, 2) (inf / nan at depth 0); depth: (..., n).
    """
    bv, depth = bearing_vectors_of_world_points(xyz, R, t)
    return (_homogeneous(bv) @ _transpose(K))[..., :2], depth


def project_to_pixels(xyz, K, R, t):
    """Pinhole projection in pixels (u, v) (`pixels_and_depth` without the depth).

    Args:
      xyz: (..., n, 3) world points; K, R: (..., 3, 3); t: (..., 3).
    Returns:
      (..., n, 2) pixel coordinates.
    """
    return pixels_and_depth(xyz, K, R, t)[0]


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


def roll_rotation(angle_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation of a camera about its optical axis by `angle_deg`.

    A camera rolled by it sees the bearing vector (x, y) at `roll_rotation[:2, :2] @
    (x, y)` (z is unchanged, so the first two components of the rotated 3-vector are
    the new bearing vector) and has the pose `(roll @ R, roll @ t)`.
    """
    angle = np.radians(float(angle_deg))
    cos, sin = np.cos(angle), np.sin(angle)
    return np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])


def roll_bearing_vectors(bearings, angle_deg: float):
    """(..., n, 2) bearing vectors as the camera rolled by `angle_deg` sees them
    (`roll_rotation`), in the dtype of `bearings`."""
    rotation = roll_rotation(angle_deg)[:2, :2].astype(bearings.dtype)
    return bearings @ rotation.T
