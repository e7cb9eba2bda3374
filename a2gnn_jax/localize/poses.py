"""`localize`'s output files: the hloc pose file (`pose_lines`, read back by
`read_poses`), the per-query status table beside it (`status_path`, `STATUS_COLUMNS`)
and the resolved recipe (`recipe_path`, `write_recipe`), each written atomically."""
from __future__ import annotations

import csv
import json
import os
import pathlib
import tempfile
from typing import Callable, Sequence

import numpy as np

from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.localize.localization import Localization

STATUS_COLUMNS = ("name", "status", "inliers", "matches", "intrinsics", "database", "reason",
                  "weights", "centre_std", "focal_std")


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


def status_path(out: pathlib.Path) -> pathlib.Path:
    """`poses.txt` -> `poses_status.tsv` beside it."""
    return out.with_name(f"{out.stem}_status.tsv")


def recipe_path(out: pathlib.Path) -> pathlib.Path:
    """`<out stem>_recipe.json` beside the pose file: the resolved recipe of its poses."""
    return out.with_name(out.stem + "_recipe.json")


def write_recipe(out: pathlib.Path, recipe: InferenceRecipe) -> pathlib.Path:
    """Writes the resolved recipe beside the pose file (atomically), so the run can be
    reproduced from its outputs (`InferenceRecipe.from_dict`)."""
    path = recipe_path(out)
    text = json.dumps(recipe.resolved().to_dict(), indent=2) + "\n"
    _write_atomically(path, lambda handle: handle.write(text))
    return path


def pose_lines(results: Sequence[Localization]) -> list[str]:
    """hloc pose lines `name qw qx qy qz tx ty tz` of the localised queries."""
    lines = []
    for result in results:
        if not result.success:
            continue
        if any(character.isspace() for character in result.name):
            raise ValueError(f"query name {result.name!r} contains white space, which the "
                             f"hloc pose format cannot hold")
        values = np.concatenate([rotation_to_quaternion(result.R), result.t])
        lines.append(" ".join([result.name] + [repr(float(value)) for value in values]))
    return lines


def _write_atomically(path: pathlib.Path, write: Callable) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "w", newline="") as stream:
            write(stream)
        os.replace(staging, path)
    finally:
        if os.path.exists(staging):
            os.remove(staging)


def write_results(out: pathlib.Path, results: Sequence[Localization]) -> pathlib.Path:
    """Writes the hloc pose file and its status table; returns the status table's path."""
    lines = pose_lines(results)
    _write_atomically(out, lambda stream: stream.write("".join(f"{line}\n" for line in lines)))
    status = status_path(out)

    def write_status(stream):
        writer = csv.writer(stream, delimiter="\t", lineterminator="\n")
        writer.writerow(STATUS_COLUMNS)
        for result in results:
            spread = result.uncertainty
            writer.writerow([result.name, "localized" if result.success else "failed",
                             result.num_inliers, result.num_matches, result.intrinsics,
                             ",".join(result.database), result.reason, result.weights,
                             "" if spread is None else f"{spread.centre_std:.4g}",
                             "" if spread is None or spread.focal_std is None
                             else f"{spread.focal_std:.4g}"])
    _write_atomically(status, write_status)
    return status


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
