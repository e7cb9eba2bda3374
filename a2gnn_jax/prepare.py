"""Dataset preparation commands.

    python -m a2gnn_jax.prepare colmap --model DIR --images DIR --out OUT [options]

`colmap` turns a COLMAP reconstruction and its images into a dataset in the released
GoMatch layout (datasets.yml + data_processed/...), which `data.gomatch_format` reads.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import sys
from typing import Optional, Sequence

import numpy as np
import tqdm

from a2gnn_jax import cli, outputs
from a2gnn_jax.data import colmap, gomatch_format
from a2gnn_jax.cli import positive_int

PIXEL_CONVENTION_HELP = (
    "pixel convention of the stored keypoints. 'colmap' (default, correct geometry): the "
    "centre of the top-left pixel is (0.5, 0.5), as in COLMAP's K (cx, cy); OpenCV SIFT "
    "keypoints are moved by +0.25 px (+0.5 for the convention, -0.25 for OpenCV SIFT's "
    "upsampling offset, measured). 'opencv': OpenCV's raw keypoints (centre of the top-left "
    "pixel at (0, 0)) used with COLMAP's K unchanged, as the released GoMatch files do; "
    "COLMAP SIFT keypoints are moved by -0.5 px.")




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m a2gnn_jax.prepare",
                                     description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    cm = commands.add_parser(
        "colmap", help="dataset from a COLMAP model and its images",
        description="Prepare a dataset (released GoMatch layout) from a COLMAP model. Every "
                    "registered image is a database image; queries are every N-th image by "
                    "name (or --queries, or the queries of --pairs) and retrieve database "
                    "images by co-visibility in the model (or from --pairs). Images not "
                    "registered in the model are ignored; registered images whose file is "
                    "missing or unreadable are skipped and listed.")
    cm.add_argument("--model", required=True, type=pathlib.Path,
                    help="COLMAP model directory (cameras, images, points3D .bin or .txt)")
    cm.add_argument("--images", required=True, type=pathlib.Path,
                    help="directory the model's image names are relative to")
    cm.add_argument("--out", required=True, type=pathlib.Path, help="output dataset directory")
    cm.add_argument("--scene", default=None,
                    help="scene id (default: the name of the directory holding --images, or "
                         "of --images itself when that is not named 'images')")
    cm.add_argument("--split", default="test",
                    help="split the scene is listed under (default: %(default)s)")
    cm.add_argument("--query-every", type=positive_int, default=8,
                    help="every N-th registered image sorted by name is a query "
                         "(default: %(default)s)")
    cm.add_argument("--queries", type=pathlib.Path, default=None,
                    help="file of query image names, one per line (overrides --query-every)")
    cm.add_argument("--topk", type=positive_int, default=10,
                    help="database images per query (default: %(default)s)")
    cm.add_argument("--features", choices=colmap.FEATURES, default="sift",
                    help="'sift' (default): OpenCV SIFT, as the released files; 'colmap-sift': "
                         "COLMAP's SIFT through pycolmap")
    cm.add_argument("--max-keypoints", type=positive_int, default=1024,
                    help="keypoints per image at most (default: %(default)s)")
    cm.add_argument("--pairs", type=pathlib.Path, default=None,
                    help="hloc pairs file, 'query_name db_name' per line, best first; replaces "
                         "the co-visibility ranking (and gives the queries unless --queries)")
    cm.add_argument("--pixel-convention", choices=colmap.PIXEL_CONVENTIONS, default="colmap",
                    help=PIXEL_CONVENTION_HELP)
    cm.add_argument("--ignore-distortion", action="store_true",
                    help="keep distorted keypoints with the pinhole K (f, cx, cy), as the "
                         "released files; by default keypoints are undistorted to that K "
                         "through the COLMAP camera model")
    cm.add_argument("--overwrite", action="store_true",
                    help="add this scene to an existing --out that `prepare colmap` wrote "
                         "(the scene's files replaced); a folder holding anything else is "
                         "never written into")
    return parser


def default_scene_name(image_dir: pathlib.Path) -> str:
    image_dir = image_dir.resolve()
    return image_dir.parent.name if image_dir.name == "images" else image_dir.name


def options_from_args(args: argparse.Namespace) -> colmap.PrepareOptions:
    return colmap.PrepareOptions(
        query_every=args.query_every,
        query_names=tuple(colmap.read_name_list(args.queries)) if args.queries else None,
        topk=args.topk,
        features=args.features,
        max_keypoints=args.max_keypoints,
        pairs=colmap.read_pairs(args.pairs) if args.pairs else None,
        pixel_convention=args.pixel_convention,
        undistort=not args.ignore_distortion,
    )


def _names(names: Sequence[str], shown: int = 10) -> str:
    listed = ", ".join(names[:shown])
    return listed + (f", ... ({len(names) - shown} more)" if len(names) > shown else "")


def summary_lines(scene, report: colmap.PrepareReport) -> list[str]:
    """The human-readable summary of one prepared scene."""
    keypoints = list(report.keypoints_per_image.values())
    lines = [
        f"scene {scene.name}: {len(scene.query_ids)} queries, {len(scene.images)} database "
        f"images (every image, queries included), {len(scene.point_ids)} 3D points",
        f"keypoints per image: median {np.median(keypoints):.0f} "
        f"(min {min(keypoints)}, max {max(keypoints)})" if keypoints else "no keypoints",
    ]
    observed = [len(record.observed_point_ids) for record in scene.images.values()]
    if observed:
        lines.append(f"observed 3D points per image: median {np.median(observed):.0f}")
    if report.unregistered_images:
        lines.append(f"ignored {len(report.unregistered_images)} image(s) not registered in the "
                     f"model: {_names(report.unregistered_images)}")
    if report.missing_images:
        lines.append(f"skipped {len(report.missing_images)} registered image(s) whose file is "
                     f"missing or unreadable: {_names(report.missing_images)}")
    for name, reason in report.broken_images.items():
        lines.append(f"skipped image {name}: {reason}")
    for name, reason in report.dropped_queries.items():
        lines.append(f"query {name} dropped: {reason}")
    if report.unknown_pair_names:
        lines.append(f"pairs file: {len(report.unknown_pair_names)} database name(s) not usable "
                     f"(unregistered or missing): {_names(report.unknown_pair_names)}")
    return lines


TOOL = "prepare colmap"
DATASET_LAYOUT = outputs.Layout(
    entries={"datasets.yml": outputs.FILE,
             "data_processed": {"*.npy": outputs.FILE,
                                "scene_points3d": {"*.npy": outputs.FILE},
                                "desc_cache": {"*": {"*.npy": outputs.FILE,
                                                     "*.detection.json": outputs.FILE}}}},
    required=("datasets.yml", "data_processed"))


class _Unusable(Exception):
    """The dataset would hold nothing a reader can use (exit 1, nothing written)."""


def run_colmap(args: argparse.Namespace) -> int:
    out_dir: pathlib.Path = args.out
    for flag, path in (("--model", args.model), ("--images", args.images)):
        if not path.is_dir():
            print(f"error: {flag} {path}: no such folder", file=sys.stderr)
            return 2
    if args.max_keypoints < gomatch_format.MIN_KEYPOINTS:
        print(f"error: --max-keypoints {args.max_keypoints}: the dataset reader skips images "
              f"with fewer than {gomatch_format.MIN_KEYPOINTS} keypoints, so every image would "
              f"be left out; give {gomatch_format.MIN_KEYPOINTS} or more (default 1024)",
              file=sys.stderr)
        return 2
    # --overwrite adds this scene to an earlier dataset of `prepare colmap` (its files
    # replaced), staged as a copy: a folder of anything else is never written into.
    target = outputs.OutputFolder(
        out_dir, TOOL, flag="--out", overwrite=args.overwrite, layout=DATASET_LAYOUT,
        merge=True, inputs=[("--model", args.model), ("--images", args.images),
                            ("--queries", args.queries), ("--pairs", args.pairs)])
    try:
        for note in target.check():
            print(note, file=sys.stderr)
        options = options_from_args(args)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    scene_name = args.scene or default_scene_name(args.images)
    colmap.quiet_pycolmap()
    scene, report = colmap.build_scene(
        args.model, args.images, scene_name, options,
        progress=lambda items: tqdm.tqdm(items, desc=f"{scene_name}: detecting", unit="image"))
    if not scene.images:
        print(f"error: --images {args.images}: none of the model's registered images could be "
              f"read there ({len(report.missing_images)} missing or unreadable, "
              f"{len(report.broken_images)} broken)", file=sys.stderr)
        return 1
    if not scene.query_ids:
        print(f"error: scene {scene_name}: no usable query", file=sys.stderr)
        for line in summary_lines(scene, report):
            print(line, file=sys.stderr)
        return 1
    # Image names are relative to --images; the yml's data_dir is relative to the data root.
    data_dir = os.path.relpath(args.images.resolve(), out_dir.resolve())
    try:
        with target.staged() as staging:
            yml_path = gomatch_format.write_released_format(staging, scene_name, [scene],
                                                            args.split, data_dir=data_dir)
            dataset_config = gomatch_format.read_dataset_config(yml_path, scene_name)
            keypoint_file = (staging / dataset_config.data_processed_dir / "desc_cache"
                             / gomatch_format.KEYPOINT_DIRS["SIFT1024"] / f"{scene_name}.npy")
            colmap.write_detection_options(keypoint_file, options)
            # Reading the dataset back ties database points to detections as training
            # will see them.
            skipped = gomatch_format.SkipCounter()
            loaded = gomatch_format.load_scenes(staging, dataset_config, args.split,
                                                on_bad="skip", skipped=skipped)
            if not any(loaded_scene.query_ids for loaded_scene in loaded):
                raise _Unusable(f"scene {scene_name}: read back, no query is usable "
                                f"({skipped.total} item(s) skipped by the reader: {skipped})")
    except _Unusable as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for line in summary_lines(scene, report):
        print(line)
    for line in tied_points_lines(loaded, skipped):
        print(line)
    print(f"written to {out_dir} (dataset {scene_name!r} in {out_dir / yml_path.name})")
    return 0


def tied_points_lines(loaded_scenes, skipped) -> list[str]:
    """Summary of the dataset as read back: 3D points tied to detections per image."""
    lines = []
    for scene in loaded_scenes:
        tied = [len(record.point_ids) for record in scene.images.values()
                if record.point_ids is not None]
        if tied:
            lines.append(f"read back: 3D points tied to detections per image: median "
                         f"{np.median(tied):.0f} (min {min(tied)}, max {max(tied)}); "
                         f"{len(scene.query_ids)} usable queries")
    if skipped.total:
        lines.append(f"read back: {skipped.total} item(s) skipped by the reader: {skipped}")
    return lines


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "colmap":
        return run_colmap(args)
    raise AssertionError(f"unhandled command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
