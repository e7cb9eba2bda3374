"""Map commands.

    python -m a2gnn_jax.map build --images DIR --out MAP [options]
    python -m a2gnn_jax.map export --model MODEL --images DIR --out MAP
    python -m a2gnn_jax.map finetune MAP --images DIR --checkpoint CKPT [--minutes 10]
    python -m a2gnn_jax.map view --map MAP [--poses poses.txt] --out top_view.png

`build` reconstructs a folder of photos with pycolmap and writes MAP/sparse/0 (the COLMAP
model), MAP/map.npz (the descriptor-free map file, `mapfile`) and MAP/top_view.png; the
SIFT database stays in a work folder, deleted at the end unless --keep-work. `export`
writes map.npz (and the top view) of an existing COLMAP model. `finetune` trains the
matcher on the map's own photos for a budget of minutes and stores the weights in
MAP/finetuned, which `localize --map MAP` then uses (`finetune`). `view` draws a map from
above with the poses `localize` wrote.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Optional, Sequence

import numpy as np
import tqdm

from a2gnn_jax import cli, compilation_cache, outputs, viz
from a2gnn_jax.cli import positive_int
from a2gnn_jax.data import colmap
from a2gnn_jax.data.pose_file import read_poses
from a2gnn_jax.map import build, finetune, mapfile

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
    bd.add_argument("--camera-mode", choices=build.CAMERA_MODES,
                    default=build.BuildOptions.camera_mode,
                    help="'auto' (default): one camera when every photo has the same size "
                         "and EXIF camera, else one per photo; 'single': one camera for all "
                         "photos (one device, fixed zoom); 'per-image': intrinsics of their "
                         "own for each photo (photos from many cameras)")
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

    ft = commands.add_parser("finetune", help="the matcher fine-tuned on the map's own photos",
                             description=finetune.__doc__.split("\n\n")[2],
                             formatter_class=argparse.RawDescriptionHelpFormatter)
    ft.add_argument("map", type=pathlib.Path, help="map folder (map.npz, and sparse/0 from "
                                                   "`map build`)")
    ft.add_argument("--images", required=True, type=pathlib.Path,
                    help="folder the map's photo names are relative to (--images of `map "
                         "build` / `export`)")
    ft.add_argument("--checkpoint", required=True, type=pathlib.Path,
                    help="weights to start from (e.g. weights/a2gnn, or a reference .ckpt)")
    ft.add_argument("--model", type=pathlib.Path, default=None,
                    help="the map's COLMAP model (default MAP/sparse/0; a map from `export` "
                         "needs it)")
    defaults = finetune.FinetuneOptions()
    ft.add_argument("--minutes", type=cli.positive_float, default=defaults.minutes,
                    help="wall-clock budget (default: %(default)s)")
    ft.add_argument("--val-every", type=positive_int, default=defaults.val_every,
                    help="every N-th photo by name is held back as a validation query "
                         "(default: %(default)s)")
    ft.add_argument("--patience", type=positive_int, default=defaults.patience,
                    help="stop after this many validations without a better AUC "
                         "(default: %(default)s)")
    ft.add_argument("--preset", choices=sorted(finetune.PRESETS), default=defaults.preset,
                    help="training recipe (default: %(default)s)")
    ft.add_argument("--seed", type=int, default=defaults.seed, help="seed (default: 0)")
    ft.add_argument("--restart", action="store_true",
                    help="discard an earlier fine-tune of this map instead of continuing it")
    ft.add_argument("--no-progress", action="store_true", help="no progress bar")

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


MAP_LAYOUT = outputs.Layout(
    entries={"sparse": {"0": {"*.bin": outputs.FILE, "*.txt": outputs.FILE}},
             mapfile.FILE_NAME: outputs.FILE, TOP_VIEW: outputs.FILE, HELD_OUT: outputs.FILE,
             finetune.WORK_DIR: outputs.ANY, finetune.WEIGHTS_DIR: outputs.ANY},
    required=("sparse", mapfile.FILE_NAME))
WORK_LAYOUT = outputs.Layout(
    entries={build.DATABASE_NAME: outputs.FILE, f"{build.DATABASE_NAME}-*": outputs.FILE,
             "sparse": outputs.ANY},
    required=(build.DATABASE_NAME,))
BUILD_TOOL = "map build"


def _print_notes(notes: Sequence[str]) -> None:
    for note in notes:
        print(note, file=sys.stderr)


def _check_keypoints(max_keypoints: int) -> None:
    if max_keypoints < build.MIN_KEYPOINTS:
        raise ValueError(f"--max-keypoints {max_keypoints}: localize accepts a pose with "
                         f"{build.MIN_KEYPOINTS} inliers at the least, so map photos and "
                         f"queries need at least {build.MIN_KEYPOINTS} keypoints (default "
                         f"1024)")


def _check_ties(map_file: mapfile.MapFile, flag: str, path: pathlib.Path) -> list[str]:
    """Refuses a map no query could localise against; returns warnings on its weak photos."""
    if map_file.num_images == 0:
        raise ValueError(f"{flag} {path}: no registered photo could be read, the map would "
                         f"be empty")
    ties = np.diff(map_file.tie_offsets)
    weak = [name for name, count in zip(map_file.image_names, ties)
            if count < build.MIN_KEYPOINTS]
    if len(weak) == len(ties):
        raise ValueError(f"{flag} {path}: every map photo has fewer than {build.MIN_KEYPOINTS} "
                         f"keypoints tied to 3D points (at most {ties.max()}), too few to "
                         f"localise a query (raise --max-keypoints)")
    return [f"warning: {len(weak)} map photo(s) have fewer than {build.MIN_KEYPOINTS} tied "
            f"keypoints: {', '.join(weak[:10])}"] if weak else []


def _left_out_lines(report: colmap.PrepareReport) -> list[str]:
    """One warning per registered photo the map file left out (missing or broken file)."""
    lines = [f"warning: left out of the map: {name}: {reason}"
             for name, reason in report.broken_images.items()]
    lines += [f"warning: left out of the map: {name}: file missing or unreadable"
              for name in report.missing_images]
    if lines:
        lines.append(f"warning: {len(lines)} registered photo(s) left out of the map file")
    return lines


class _BuildFailed(Exception):
    """A build that produced nothing usable (exit 1; the staged output is discarded)."""


def run_build(args: argparse.Namespace) -> int:
    out: pathlib.Path = args.out
    work_path: pathlib.Path = args.work or out.with_name(f"{out.name}-work")
    target = outputs.OutputFolder(out, BUILD_TOOL, flag="--out", overwrite=args.overwrite,
                                  inputs=[("--images", args.images), ("--work", work_path)],
                                  layout=MAP_LAYOUT)
    work = outputs.WorkFolder(work_path, BUILD_TOOL, flag="--work", overwrite=args.overwrite,
                              inputs=[("--images", args.images), ("--out", out)],
                              layout=WORK_LAYOUT)
    try:
        _check_keypoints(args.max_keypoints)
        _print_notes(target.check())
        work.check()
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
    for name, reason in unreadable.items():
        print(f"warning: skipped {name}: {reason}")
    print(f"{len(mapped)} photos to reconstruct from {args.images}"
          + (f" ({len(held_out)} held out)" if held_out else "")
          + (f"; {len(unreadable)} unreadable file(s) skipped" if unreadable else ""))

    work.create()
    try:
        with target.staged() as staging:
            try:
                model, report = build.run_sfm(args.images, mapped, list(unreadable), work.path,
                                              options, show_progress=not args.no_progress)
            except ValueError as error:
                raise _BuildFailed(str(error)) from None
            for line in build.summary_lines(report):
                print(line)
            (staging / MODEL_DIR).mkdir(parents=True)
            model.write(str(staging / MODEL_DIR))
            map_file, prepare_report = mapfile.export_model(
                staging / MODEL_DIR, args.images, detection_of(args),
                progress=None if args.no_progress else
                (lambda items: tqdm.tqdm(items, desc="map file: detecting", unit="image")))
            for line in _left_out_lines(prepare_report):
                print(line)
            try:
                for line in _check_ties(map_file, "--images", args.images):
                    print(line)
            except ValueError as error:
                raise _BuildFailed(str(error)) from None
            mapfile.write(staging / mapfile.FILE_NAME, map_file)
            if held_out:
                (staging / HELD_OUT).write_text("".join(f"{name}\n" for name in held_out))
            write_top_view(map_file, staging / TOP_VIEW,
                           title=f"{out.name}: {len(report.registered)} cameras, "
                                 f"{report.num_points} points")
            lines = size_lines(staging, work.path / build.DATABASE_NAME)
    except _BuildFailed as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except outputs.OutputRefused as error:      # something arrived in --out meanwhile
        print(f"error: {error}", file=sys.stderr)
        return 2
    finally:
        if not args.keep_work:
            _print_notes(work.remove())
    for line in lines:
        print(line)
    print(f"written to {out}: {MODEL_DIR}, {mapfile.FILE_NAME}, {TOP_VIEW}"
          + (f", {HELD_OUT}" if held_out else "")
          + (f"; work folder kept in {work.path}" if args.keep_work else ""))
    return 0


def _is_map_file(path: pathlib.Path) -> bool:
    try:
        mapfile.read(path)
    except ValueError:
        return False
    return True


def run_export(args: argparse.Namespace) -> int:
    target = args.out / mapfile.FILE_NAME
    top_view = args.out / TOP_VIEW
    try:
        _check_keypoints(args.max_keypoints)
        outputs.check_apart_from_inputs(args.out, "--out", [("--images", args.images),
                                                            ("--model", args.model)],
                                        relations=("is", "is inside"))
        if args.out.exists() and not args.out.is_dir():
            raise outputs.OutputRefused(f"--out {args.out} is a file, not a folder")
        outputs.check_output_file(target, "map export", flag="--out", overwrite=args.overwrite,
                                  kind="a2gnn map file", recognise=_is_map_file)
        outputs.check_output_file(top_view, "map export", flag="--out",
                                  overwrite=args.overwrite)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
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
    for line in _left_out_lines(report):
        print(line)
    try:
        for line in _check_ties(map_file, "--images", args.images):
            print(line)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    mapfile.write(target, map_file)
    outputs.write_file_atomically(
        top_view, lambda path: write_top_view(map_file, path, title=f"{args.model}"))
    ties = np.diff(map_file.tie_offsets)
    print(f"{map_file.num_images} images, {len(map_file.point_ids)} 3D points, tied keypoints "
          f"per image median {np.median(ties):.0f}; {target}: "
          f"{target.stat().st_size / 1e6:.2f} MB (model .bin files "
          f"{build.binary_model_bytes(args.model) / 1e6:.2f} MB)")
    return 0


def run_view(args: argparse.Namespace) -> int:
    try:
        outputs.check_output_file(args.out, "map view", flag="--out", overwrite=args.overwrite,
                                  inputs=[("--map", mapfile.resolve_path(args.map)),
                                          ("--poses", args.poses)])
        map_file = mapfile.read(args.map)
        poses = read_poses(args.poses) if args.poses else {}
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    title = f"{args.map}" + (f" + {len(poses)} poses of {args.poses}" if poses else "")
    outputs.write_file_atomically(args.out,
                                  lambda path: write_top_view(map_file, path, poses, title))
    print(args.out)
    return 0


def run_finetune(args: argparse.Namespace) -> int:
    try:
        options = finetune.FinetuneOptions(
            minutes=args.minutes, val_every=args.val_every, patience=args.patience,
            preset=args.preset, seed=args.seed, restart=args.restart)
        result = finetune.main(args.map, args.images, args.checkpoint, options,
                               model_dir=args.model, progress=not args.no_progress)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if outputs.owned_entries(args.map, BUILD_TOOL):
        # `map build --overwrite` replaces these with the rest of the map.
        outputs.record_files(args.map, BUILD_TOOL, [f"{finetune.WORK_DIR}/",
                                                    f"{finetune.WEIGHTS_DIR}/"])
    def auc(value):
        return "n/a" if value is None else f"{value:.1f}"
    why = {"deadline": "budget spent", "patience": f"no better validation in "
           f"{args.patience} checks", "": "step cap"}[result.stopped]
    print(f"fine-tuned {result.steps} steps in {result.seconds / 60:.1f} min ({why}); "
          f"validation AUC@5px {auc(result.start_auc)} at the start, "
          f"{auc(result.best_auc)} at the best step {result.best_step}")
    if result.weights is not None:
        print(f"written to {result.weights}; `localize --map {args.map}` uses them")
    else:
        print("the start weights stayed best on validation: nothing written (localize "
              "uses --checkpoint as before)")
    return 0


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    compilation_cache.enable()
    return {"build": run_build, "export": run_export, "finetune": run_finetune,
            "view": run_view}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
