"""Map commands.

    python -m a2gnn_jax.map build --images DIR --out MAP [options]
    python -m a2gnn_jax.map export --model MODEL --images DIR --out MAP
    python -m a2gnn_jax.map view --map MAP [--poses poses.txt] --out top_view.png

`build` reconstructs a folder of photos with pycolmap and writes MAP/sparse/0 (the COLMAP
model), MAP/map.npz (the descriptor-free map file, `mapfile`) and MAP/top_view.png; the
SIFT database stays in a work folder, deleted at the end unless --keep-work. `export`
writes map.npz (and the top view) of an existing COLMAP model. `view` draws a map from
above with the poses `localize` wrote.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import sys
import tempfile
from typing import Optional, Sequence

import numpy as np
import tqdm

from a2gnn_jax import cli, viz
from a2gnn_jax.cli import positive_int
from a2gnn_jax.data import colmap
from a2gnn_jax.map import build, mapfile

TOP_VIEW = "top_view.png"
HELD_OUT = "held_out.txt"
MODEL_DIR = pathlib.Path("sparse/0")


def _add_detection_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--features", choices=colmap.FEATURES, default="sift",
                        help="keypoints the map file ties its 3D points to, as `prepare "
                             "colmap` (default: %(default)s, OpenCV SIFT as the training "
                             "data); queries are detected the same way")
    parser.add_argument("--max-keypoints", type=positive_int, default=1024,
                        help="of those keypoints per image at most (default: %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m a2gnn_jax.map",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    bd = commands.add_parser("build", help="a map from a folder of photos (SfM with pycolmap)")
    bd.add_argument("--images", required=True, type=pathlib.Path,
                    help="folder of photos (searched recursively; names are paths in it)")
    bd.add_argument("--out", required=True, type=pathlib.Path, help="map folder to write")
    bd.add_argument("--camera-model", default=build.BuildOptions.camera_model,
                    help="COLMAP camera model (default: %(default)s; e.g. PINHOLE, OPENCV)")
    bd.add_argument("--camera-mode", choices=build.CAMERA_MODES, default="single",
                    help="'single' (default): one camera for all photos (one device, fixed "
                         "zoom); 'per-image': intrinsics of their own for each photo")
    bd.add_argument("--matching", choices=build.MATCHING, default="auto",
                    help="'exhaustive': every pair; 'sequential': each photo against its "
                         "--overlap next ones in name order (video-like sets); 'auto' "
                         "(default): exhaustive up to --exhaustive-max photos")
    bd.add_argument("--exhaustive-max", type=positive_int,
                    default=build.BuildOptions.exhaustive_max_images,
                    help="photo count up to which 'auto' matches every pair (default: "
                         "%(default)s)")
    bd.add_argument("--overlap", type=positive_int, default=build.BuildOptions.sequential_overlap,
                    help="neighbours per photo in sequential matching (default: %(default)s)")
    bd.add_argument("--max-features", type=positive_int,
                    default=build.BuildOptions.max_num_features,
                    help="COLMAP SIFT features per photo for the reconstruction (default: "
                         "%(default)s)")
    bd.add_argument("--query-every", type=positive_int, default=None,
                    help="hold out every N-th photo by name (positions 0, N, 2N, ...): left "
                         "out of the map, listed in MAP/held_out.txt, e.g. to localise them "
                         "as queries (default: none)")
    _add_detection_arguments(bd)
    bd.add_argument("--work", type=pathlib.Path, default=None,
                    help="work folder for the SIFT database (default: MAP-work beside MAP)")
    bd.add_argument("--keep-work", action="store_true",
                    help="keep the work folder (it holds the SIFT descriptors: do not ship it)")
    bd.add_argument("--overwrite", action="store_true",
                    help="replace an existing MAP (and work folder)")
    bd.add_argument("--no-progress", action="store_true", help="no progress bars")

    ex = commands.add_parser("export", help="the map file of an existing COLMAP model")
    ex.add_argument("--model", required=True, type=pathlib.Path,
                    help="COLMAP model folder (cameras, images, points3D .bin or .txt)")
    ex.add_argument("--images", required=True, type=pathlib.Path,
                    help="folder the model's image names are relative to")
    ex.add_argument("--out", required=True, type=pathlib.Path,
                    help="map folder: MAP/map.npz and MAP/top_view.png are written")
    _add_detection_arguments(ex)
    ex.add_argument("--overwrite", action="store_true", help="replace an existing map file")
    ex.add_argument("--no-progress", action="store_true", help="no progress bar")

    vw = commands.add_parser("view", help="the map from above, with localised poses")
    vw.add_argument("--map", required=True, type=pathlib.Path, help="map folder or map.npz")
    vw.add_argument("--poses", type=pathlib.Path, default=None,
                    help="hloc pose file (`localize --out`) of the queries to draw")
    vw.add_argument("--out", required=True, type=pathlib.Path, help="PNG to write")
    vw.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    return parser


def detection_of(args: argparse.Namespace) -> colmap.PrepareOptions:
    return colmap.PrepareOptions(features=args.features, max_keypoints=args.max_keypoints)


def write_top_view(map_file: mapfile.MapFile, path: pathlib.Path,
                   poses: Optional[dict] = None, title: str = "") -> pathlib.Path:
    """The map file's points and cameras from above, with `poses` (name -> (R, t))."""
    poses = poses or {}
    names = sorted(poses)
    return viz.plot_top_view(
        path, map_file.point_xyz, map_file.point_rgb, map_file.image_R, map_file.image_t,
        query_names=names,
        query_R=np.asarray([poses[name][0] for name in names]).reshape(-1, 3, 3),
        query_t=np.asarray([poses[name][1] for name in names]).reshape(-1, 3),
        title=title)


def size_lines(map_dir: pathlib.Path, database: Optional[pathlib.Path]) -> list[str]:
    """Sizes of the map file against the model's .bin files (and the SIFT database)."""
    npz = (map_dir / mapfile.FILE_NAME).stat().st_size
    lines = [f"map file: {npz / 1e6:.2f} MB (no descriptor); "
             f"COLMAP model .bin files: {build.binary_model_bytes(map_dir / MODEL_DIR) / 1e6:.2f} MB"]
    if database is not None and database.is_file():
        lines.append(f"SIFT database (descriptors, matches): {database.stat().st_size / 1e6:.2f} MB")
    return lines


def _refuse_existing(path: pathlib.Path, flag: str, overwrite: bool) -> Optional[str]:
    """The error message for an existing, non-empty `path` without --overwrite."""
    if path.exists() and not path.is_dir():
        return f"{flag} {path} exists and is not a folder"
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        return f"{flag} {path} exists and is not empty; pass --overwrite to replace it"
    return None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _replace_folder(staging: pathlib.Path, target: pathlib.Path) -> None:
    """Moves the finished `staging` folder to `target`, the old `target` removed after."""
    old = None
    if target.exists():
        old = pathlib.Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
        os.replace(target, old / target.name)
    os.replace(staging, target)
    if old is not None:
        shutil.rmtree(old)


def run_build(args: argparse.Namespace) -> int:
    out: pathlib.Path = args.out
    work: pathlib.Path = args.work or out.with_name(f"{out.name}-work")
    for path, flag in ((out, "--out"), (work, "--work")):
        message = _refuse_existing(path, flag, args.overwrite)
        if message:
            print(f"error: {message}", file=sys.stderr)
            return 2
    try:
        options = build.BuildOptions(camera_model=args.camera_model,
                                     camera_mode=args.camera_mode, matching=args.matching,
                                     exhaustive_max_images=args.exhaustive_max,
                                     sequential_overlap=args.overlap,
                                     max_num_features=args.max_features)
        photos, unreadable = build.check_photos(args.images)
        held_out = build.held_out_names(photos, args.query_every)
        mapped = [name for name in photos if name not in set(held_out)]
        if len(mapped) < build.MIN_IMAGES:
            raise ValueError(f"--images {args.images}: {len(mapped)} photo(s) left after "
                             f"holding out {len(held_out)} (--query-every {args.query_every}); "
                             f"a map needs at least {build.MIN_IMAGES}")
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{len(mapped)} photos to reconstruct from {args.images}"
          + (f" ({len(held_out)} held out)" if held_out else "")
          + (f"; {len(unreadable)} unreadable file(s) skipped" if unreadable else ""))

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    staging.chmod(0o777 & ~_umask())      # mkdtemp's folder is private; MAP should not be
    if work.exists():
        shutil.rmtree(work)
    try:
        try:
            model, report = build.run_sfm(args.images, mapped, unreadable, work, options,
                                          show_progress=not args.no_progress)
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        for line in build.summary_lines(report):
            print(line)
        (staging / MODEL_DIR).mkdir(parents=True)
        model.write(str(staging / MODEL_DIR))
        map_file, prepare_report = mapfile.export_model(
            staging / MODEL_DIR, args.images, detection_of(args),
            progress=None if args.no_progress else
            (lambda items: tqdm.tqdm(items, desc="map file: detecting", unit="image")))
        mapfile.write(staging / mapfile.FILE_NAME, map_file)
        if held_out:
            (staging / HELD_OUT).write_text("".join(f"{name}\n" for name in held_out))
        write_top_view(map_file, staging / TOP_VIEW,
                       title=f"{out.name}: {len(report.registered)} cameras, "
                             f"{report.num_points} points")
        lines = size_lines(staging, work / build.DATABASE_NAME)
        _replace_folder(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
        if not args.keep_work and work.exists():
            shutil.rmtree(work)
    for line in lines:
        print(line)
    print(f"written to {out}: {MODEL_DIR}, {mapfile.FILE_NAME}, {TOP_VIEW}"
          + (f", {HELD_OUT}" if held_out else "")
          + (f"; work folder kept in {work}" if args.keep_work else ""))
    return 0


def run_export(args: argparse.Namespace) -> int:
    target = args.out / mapfile.FILE_NAME
    existing = [path for path in (target, args.out / TOP_VIEW) if path.exists()]
    if existing and not args.overwrite:
        print(f"error: {', '.join(map(str, existing))} exist(s); pass --overwrite to replace",
              file=sys.stderr)
        return 2
    colmap.quiet_pycolmap()
    try:
        map_file, report = mapfile.export_model(
            args.model, args.images, detection_of(args),
            progress=None if args.no_progress else
            (lambda items: tqdm.tqdm(items, desc="detecting", unit="image")))
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if report.missing_images:
        print(f"left out {len(report.missing_images)} registered image(s) whose file is missing "
              f"or unreadable: {', '.join(report.missing_images[:10])}")
    mapfile.write(target, map_file)
    write_top_view(map_file, args.out / TOP_VIEW, title=f"{args.model}")
    ties = np.diff(map_file.tie_offsets)
    print(f"{map_file.num_images} images, {len(map_file.point_ids)} 3D points, tied keypoints "
          f"per image median {np.median(ties):.0f}; {target}: "
          f"{target.stat().st_size / 1e6:.2f} MB (model .bin files "
          f"{build.binary_model_bytes(args.model) / 1e6:.2f} MB)")
    return 0


def run_view(args: argparse.Namespace) -> int:
    from a2gnn_jax.localize import read_poses   # deferred: imports the network code
    if args.out.exists() and not args.overwrite:
        print(f"error: --out {args.out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    try:
        map_file = mapfile.read(args.map)
        poses = read_poses(args.poses) if args.poses else {}
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    write_top_view(map_file, args.out, poses,
                   title=f"{args.map}" + (f" + {len(poses)} poses of {args.poses}" if poses else ""))
    print(args.out)
    return 0


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    return {"build": run_build, "export": run_export, "view": run_view}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
