"""Array helpers shared by several test modules (independent of the code under test)."""
import numpy as np


def pad_dustbin_matrix(matrix: np.ndarray, n3d_max: int, n2d_max: int,
                       fill: float) -> np.ndarray:
    """(n3d+1, n2d+1) with dustbins last -> (n3d_max+1, n2d_max+1), dustbins last."""
    n3d, n2d = matrix.shape[0] - 1, matrix.shape[1] - 1
    out = np.full((n3d_max + 1, n2d_max + 1), fill, matrix.dtype)
    out[:n3d, :n2d] = matrix[:n3d, :n2d]
    out[:n3d, n2d_max] = matrix[:n3d, n2d]
    out[n3d_max, :n2d] = matrix[n3d, :n2d]
    out[n3d_max, n2d_max] = matrix[n3d, n2d]
    return out


def axis_angle_rotation(axis, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by `angle_rad` about `axis`: Rodrigues' formula, written out for the
    tests (independent of the code under test)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * cross + (1 - np.cos(angle_rad)) * cross @ cross
