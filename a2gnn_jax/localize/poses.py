"""`localize`'s output files: the hloc pose file (`pose_lines`, read back by
`data.pose_file.read_poses`), the per-query status table beside it (`status_path`,
`STATUS_COLUMNS`) and the resolved recipe (`recipe_path`, `write_recipe`), each written
atomically."""
from __future__ import annotations

import csv
import json
import os
import pathlib
import tempfile
from typing import Callable, Sequence

import numpy as np

from a2gnn_jax.data.pose_file import rotation_to_quaternion
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.localize.localization import Localization

STATUS_COLUMNS = ("name", "status", "inliers", "matches", "intrinsics", "database", "reason",
                  "weights", "centre_std", "focal_std")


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
