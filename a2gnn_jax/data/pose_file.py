"""hloc's pose files: one `name qw qx qy qz tx ty tz` line per image, world-to-camera
(`x_cam = R X + t`), the quaternion w first as in COLMAP.

    poses = pose_file.read_poses("poses.txt")          # name -> (R (3, 3), t (3,))
    q = pose_file.rotation_to_quaternion(R)             # (4,) w, x, y, z with w >= 0

`localize` writes them (`localize.poses.pose_lines`); `localize --prior-poses`, `map
view --poses` and the scripts read them here.
"""
from __future__ import annotations

import pathlib

import numpy as np


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) float64 unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: the largest of the four squared components decides which formula
    is numerically safe.
    """
    R = np.asarray(R, np.float64)
    trace = np.trace(R)
    squares = np.array([1 + trace, 1 + 2 * R[0, 0] - trace, 1 + 2 * R[1, 1] - trace,
                        1 + 2 * R[2, 2] - trace])
    largest = int(np.argmax(squares))
    root = np.sqrt(squares[largest])   # = 2 * |component|
    if largest == 0:
        q = [root / 2, (R[2, 1] - R[1, 2]) / (2 * root), (R[0, 2] - R[2, 0]) / (2 * root),
             (R[1, 0] - R[0, 1]) / (2 * root)]
    elif largest == 1:
        q = [(R[2, 1] - R[1, 2]) / (2 * root), root / 2, (R[0, 1] + R[1, 0]) / (2 * root),
             (R[0, 2] + R[2, 0]) / (2 * root)]
    elif largest == 2:
        q = [(R[0, 2] - R[2, 0]) / (2 * root), (R[0, 1] + R[1, 0]) / (2 * root), root / 2,
             (R[1, 2] + R[2, 1]) / (2 * root)]
    else:
        q = [(R[1, 0] - R[0, 1]) / (2 * root), (R[0, 2] + R[2, 0]) / (2 * root),
             (R[1, 2] + R[2, 1]) / (2 * root), root / 2]
    q = np.asarray(q) / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def read_poses(path: str | pathlib.Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """An hloc pose file -> name -> (R (3, 3), t (3,)) world-to-camera."""
    poses = {}
    for line_number, line in enumerate(pathlib.Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 8:
            raise ValueError(f"{path}:{line_number}: expected 'name qw qx qy qz tx ty tz', "
                             f"got {line!r}")
        values = np.asarray(fields[1:], np.float64)
        w, x, y, z = values[:4] / np.linalg.norm(values[:4])
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        poses[fields[0]] = (R, values[4:])
    return poses
