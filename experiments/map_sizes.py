"""The storage table of docs/results.md: the map file against the COLMAP database with its
SIFT descriptors and against the model's binary files, per scene.

    python experiments/map_sizes.py --data ../shared/data --work /tmp/map_sizes [--scenes fox ...]

Per scene (a folder holding `images/` and `sparse/0`):
- `map build` on its photos (--keep-work; one camera, or one per photo where the scene's
  model has several): the SIFT database it made (keypoints,
  descriptors, matches, two-view geometries), its model's .bin files and its map.npz
  (a build already in WORK/<scene>/built, with its database in built-work, is reused);
- `map export` of the scene's own model: that model's .bin files and its map.npz.
Prints one markdown row per scene (sizes in kB).
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import pycolmap


from a2gnn_jax.map import __main__ as map_cli
from a2gnn_jax.map import build, mapfile


def kilobytes(path: pathlib.Path) -> float:
    return path.stat().st_size / 1e3


def scene_row(scene_dir: pathlib.Path, work: pathlib.Path) -> str:
    name = scene_dir.name
    built, exported = work / name / "built", work / name / "exported"
    if not (built / mapfile.FILE_NAME).is_file():
        # Photo collections of several devices (the shared model has several cameras)
        # need intrinsics per photo.
        cameras = pycolmap.Reconstruction(str(scene_dir / "sparse/0")).num_cameras()
        code = map_cli.main(["build", "--images", str(scene_dir / "images"), "--out",
                             str(built), "--keep-work", "--overwrite", "--no-progress",
                             "--camera-mode", "single" if cameras == 1 else "per-image"])
        if code != 0 and not (built.with_name("built-work") / build.DATABASE_NAME).is_file():
            return f"| {name} | build failed before matching (exit {code}) | | | | | | | |"
    assert map_cli.main(["export", "--model", str(scene_dir / "sparse/0"), "--images",
                         str(scene_dir / "images"), "--out", str(exported), "--overwrite",
                         "--no-progress"]) == 0
    database = built.with_name("built-work") / build.DATABASE_NAME
    counts = build.database_counts(database)
    shared_columns = (f"{build.binary_model_bytes(scene_dir / 'sparse/0') / 1e3:.0f} | "
                      f"{kilobytes(exported / mapfile.FILE_NAME):.0f}")
    if not (built / mapfile.FILE_NAME).is_file():
        # The photos did not register here (e.g. internet photos of several cameras):
        # the database was still made, and the shared model's map file stands for the map.
        return (f"| {name} | 0 / {counts['images']} (no model) | {counts['descriptors']} | "
                f"{kilobytes(database):.0f} | - | - | {shared_columns} | "
                f"{kilobytes(database) / kilobytes(exported / mapfile.FILE_NAME):.0f}x "
                "(against the shared model's map) |")
    built_map = mapfile.read(built)
    ties = int(built_map.tie_offsets[-1])
    return (f"| {name} | {len(built_map.image_names)} / {counts['images']} | "
            f"{counts['descriptors']} | {kilobytes(database):.0f} | "
            f"{build.binary_model_bytes(built / 'sparse/0') / 1e3:.0f} | "
            f"{kilobytes(built / mapfile.FILE_NAME):.0f} ({len(built_map.point_ids)} points, "
            f"{ties} ties) | {shared_columns} | "
            f"{kilobytes(database) / kilobytes(built / mapfile.FILE_NAME):.0f}x |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, type=pathlib.Path,
                        help="folder of scenes (each with images/ and sparse/0)")
    parser.add_argument("--work", required=True, type=pathlib.Path,
                        help="where the maps and databases are written")
    parser.add_argument("--scenes", nargs="*", default=None, help="default: every scene")
    args = parser.parse_args(argv)
    scenes = sorted(path for path in args.data.iterdir() if (path / "sparse/0").is_dir())
    if args.scenes:
        scenes = [path for path in scenes if path.name in set(args.scenes)]
    print("| scene | registered / photos | SIFT descriptors | SIFT database kB | "
          "built model .bin kB | built map.npz kB | shared model .bin kB | "
          "shared model map.npz kB | database / map.npz |")
    print("|---|---|---|---|---|---|---|---|---|")
    for scene_dir in scenes:
        print(scene_row(scene_dir, args.work), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
