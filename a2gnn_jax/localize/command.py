"""The photo-to-pose command, `python -m a2gnn_jax.localize` (`main`): its flags
(`build_parser`, `parse_args`; the help's text is the package docstring), the map it
loads (`load_map`) and its database cache, the run over the queries (`run`) and the
`--viz` pictures (`write_pictures`)."""
from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import sys
from typing import Optional, Sequence

import cv2
import numpy as np
import tqdm

from a2gnn_jax import compilation_cache, convert, viz
from a2gnn_jax.inference import database_cache
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data import colmap
from a2gnn_jax.data.pose_file import read_poses
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax import cli
from a2gnn_jax.cli import positive_int
from a2gnn_jax.map import map_weights, mapfile
from a2gnn_jax.map.database import (LocalizationMap, find_model_images, is_colmap_model,
                                    load_colmap_map, load_dataset_map, load_map_file)
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.inference.uncertainty import UNCERTAIN_POSITION
from a2gnn_jax.localize.matching import DEFAULT_BATCH_SIZE, Matcher
from a2gnn_jax.localize.retrieval import first_stage, second_round_index
from a2gnn_jax.localize.localization import (LOCALIZE_MERGES, Localization, fall_back,
                                             localize_query)
from a2gnn_jax.localize.poses import (recipe_path, status_path, write_recipe,
                                      write_results)

DEFAULT_RECIPE = "default"   # `inference.recipe.RECIPES`: top-10, merge best, LO-RANSAC, refined


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m a2gnn_jax.localize",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Localise images against a COLMAP map (or a prepared dataset) with a "
                    "trained A2-GNN / GoMatch matcher; writes hloc-style poses.",
        # The package's docstring: looked up, not imported (its __init__ imports this).
        epilog=sys.modules[__package__].__doc__.split("\n\n", 2)[2])
    parser.add_argument("--map", required=True, type=pathlib.Path,
                        help="map file (map.npz) or the map folder holding it (`python -m "
                             "a2gnn_jax.map build`), COLMAP model directory (cameras, images, "
                             "points3D), or a prepared dataset folder holding datasets.yml "
                             "(which keeps no lens distortion: for distorted cameras prefer "
                             "the model or map file)")
    parser.add_argument("--queries", required=True, nargs="+", type=pathlib.Path,
                        metavar="IMG",
                        help="query image files; named in the outputs (and looked up in "
                             "--pairs) by their path relative to the map's image folder "
                             "when they lie in it, else as given")
    parser.add_argument("--checkpoint", type=pathlib.Path, default=None,
                        help="our orbax parameter directory or a reference .ckpt file "
                             "(default: the map's fine-tuned weights, MAP/finetuned, written "
                             "by `map finetune`; required for a map without them)")
    fallback = parser.add_mutually_exclusive_group()
    fallback.add_argument("--fallback-checkpoint", type=pathlib.Path, default=None,
                          metavar="CKPT",
                          help="weights to localise a photo again with when the first "
                               "weights' pose is refused; their pose is kept when it has "
                               "more RANSAC inliers (default: with the map's fine-tuned "
                               "weights, the weights they started from; none otherwise)")
    fallback.add_argument("--no-fallback", dest="fallback", action="store_false",
                          help="no fallback weights, not even the fine-tuned weights' start")
    parser.add_argument("--out", required=True, type=pathlib.Path,
                        help="hloc pose file to write; <stem>_status.tsv is written beside it")
    retrieval = parser.add_mutually_exclusive_group()
    retrieval.add_argument("--pairs", type=pathlib.Path, default=None,
                           help="hloc pairs file, 'query_name db_name' per line, best first. "
                                "Without it (or --prior-poses) the database images are "
                                "matched (in batches; all of them, or those a colour first "
                                "stage shortlists: --retrieval) and the --topk with the most "
                                "accepted matches are kept")
    retrieval.add_argument("--prior-poses", type=pathlib.Path, default=None,
                           help="hloc pose file of prior poses (`name qw qx qy qz tx ty tz`, "
                                "world-to-camera; e.g. an earlier run's --out): the --topk "
                                "database images with the most tied points in view from the "
                                "prior pose are matched")
    parser.add_argument("--map-images", type=pathlib.Path, default=None,
                        help="images of a COLMAP map (default: an 'images' folder in the "
                             "model folder or up to two folders above it)")
    parser.add_argument("--dataset", default=None,
                        help="entry of the prepared dataset's datasets.yml (default: its only one)")
    parser.add_argument("--split", default=None, help="split of that entry (default: its only one)")
    parser.add_argument("--scene", default=None, help="scene of that split (default: its only one)")
    parser.add_argument("--focal", type=cli.positive_float, default=None,
                        help="focal length in pixels of queries that are not map images "
                             "(default: the photo's EXIF focal, else the map's camera of "
                             "its image size, else estimated from its matches); principal "
                             "point at the image centre; no lens distortion. Queries that "
                             "are map images use the map's camera")
    parser.add_argument("--no-map-camera-by-size", dest="map_camera_by_size",
                        action="store_false",
                        help="do not give a photo without --focal or EXIF focal the map's "
                             "camera of its image size (photos of another camera with the "
                             "same size): estimate its focal instead")
    parser.add_argument("--no-estimate-focal", dest="estimate_focal", action="store_false",
                        help="keep COLMAP's prior 1.2 x max(width, height) for a photo no "
                             "source gives a focal length (default: estimated from its "
                             "matches, then matched again with it)")
    parser.add_argument("--features", choices=colmap.FEATURES, default=None,
                        help="keypoint detector (default: the map's: 'sift' for a COLMAP "
                             "model, as recorded for a prepared dataset)")
    parser.add_argument("--max-keypoints", type=positive_int, default=None,
                        help="keypoints per image at most (default: the map's, 1024)")
    parser.add_argument("--pixel-convention", choices=colmap.PIXEL_CONVENTIONS, default=None,
                        help="default: the map's ('colmap' for a COLMAP model; 'opencv' for "
                             "released datasets). See `prepare colmap --help`")
    parser.add_argument("--ignore-distortion", action="store_const", const=False,
                        dest="undistort", default=None,
                        help="keep distorted keypoints (default for a COLMAP map: undistort "
                             "them through the camera model)")
    cli.add_recipe_arguments(parser, default_recipe=DEFAULT_RECIPE)
    parser.add_argument("--batch-size", type=positive_int, default=DEFAULT_BATCH_SIZE,
                        help="query-database pairs per network call (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of that subsampling (default: %(default)s)")
    parser.add_argument("--database-cache", type=pathlib.Path, default=None, metavar="DIR",
                        help="folder of the per-map cache of the database images' part of "
                             "the network, one file per checkpoint and precision, rebuilt "
                             "when stale (default: MAP.a2gnn-cache beside a map file or "
                             "prepared dataset; in memory for a COLMAP model)")
    parser.add_argument("--no-database-cache", action="store_true",
                        help="compute the database images' part for every query, store nothing")
    parser.add_argument("--viz", type=pathlib.Path, default=None, metavar="DIR",
                        help="write pictures there: per query its matches (inliers, outliers, "
                             "reprojected 3D points), and top_view.png, the map from above "
                             "with the localised queries")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out (and its status table, its recipe "
                             "and --viz pictures)")
    return parser


def load_map(args: argparse.Namespace) -> LocalizationMap:
    overrides = dict(features=args.features, max_keypoints=args.max_keypoints,
                     pixel_convention=args.pixel_convention, undistort=args.undistort)
    if mapfile.is_map(args.map):
        return load_map_file(args.map, overrides, args.map_images, args.inference.max_points,
                             args.seed)
    if (args.map / "datasets.yml").is_file():
        return load_dataset_map(args.map, overrides, args.dataset, args.split, args.scene,
                                args.inference.max_points, args.seed)
    if is_colmap_model(args.map):
        image_dir = args.map_images or find_model_images(args.map)
        detection = colmap.PrepareOptions(
            **{field: value for field, value in overrides.items() if value is not None})
        colmap.quiet_pycolmap()
        return load_colmap_map(
            args.map, image_dir, detection, args.inference.max_points, args.seed,
            progress=lambda items: tqdm.tqdm(items, desc="map: detecting", unit="image"))
    raise ValueError(f"--map {args.map}: neither a map file ({mapfile.FILE_NAME}, or a folder "
                     f"holding one), a COLMAP model directory (cameras, images, points3D .bin "
                     f"or .txt) nor a prepared dataset (datasets.yml)")


def viz_name(name: str) -> str:
    """A query name as a file name: its file name when the path leads outside the map's
    image folder (absolute, or through '..'), else its path with folders joined by '__'."""
    path = pathlib.PurePosixPath(name)
    outside = path.is_absolute() or ".." in path.parts     # '..' would make a hidden file
    return path.name if outside else "__".join(path.parts)


def write_pictures(viz_dir: pathlib.Path, paths: Sequence[pathlib.Path],
                   results: Sequence[Localization], localization_map: LocalizationMap
                   ) -> list[pathlib.Path]:
    """`<name>.matches.png` per query that got matches, and `top_view.png` (the map's
    database points and cameras from above, with the localised queries)."""
    written = []
    for path, result in zip(paths, results):
        if result.match_pixels is None:
            continue
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            continue
        written.append(viz.plot_query_matches(
            viz_dir / f"{viz_name(result.name)}.matches.png", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            result.match_pixels, result.match_xyz, result.inlier_mask, result.K, result.R,
            result.t, title=f"{result.name}: {result.num_inliers} inliers / "
                            f"{result.num_matches} matches" + ("" if result.success else
                                                               f" ({result.reason})")))
    points = {}
    for image in localization_map.database:
        for point_id, xyz, color in zip(image.point_ids, image.xyz, image.color3d):
            points[int(point_id)] = (xyz, color)
    xyz = np.asarray([value[0] for value in points.values()]).reshape(-1, 3)
    rgb = np.round((np.asarray([value[1] for value in points.values()]).reshape(-1, 3) + 1)
                   * 127.5).astype(np.uint8)
    names = sorted(localization_map.poses)
    localized = [result for result in results if result.success]
    written.append(viz.plot_top_view(
        viz_dir / "top_view.png", xyz, rgb,
        np.asarray([localization_map.poses[name][0] for name in names]).reshape(-1, 3, 3),
        np.asarray([localization_map.poses[name][1] for name in names]).reshape(-1, 3),
        [result.name for result in localized],
        np.asarray([result.R for result in localized]).reshape(-1, 3, 3),
        np.asarray([result.t for result in localized]).reshape(-1, 3),
        title=f"{localization_map.name}: {len(localized)} / {len(results)} queries localised"))
    return written


def open_database_cache(args: argparse.Namespace, params, config: ModelConfig,
                        localization_map: LocalizationMap):
    """The map's database cache (None with --no-database-cache).

    Beside a prepared map (a map file or a prepared dataset) or in --database-cache DIR
    it is loaded, completed for every database image and saved; for a COLMAP model
    prepared in memory it lives in memory for this run (nothing is written beside the
    user's model).
    """
    if args.no_database_cache:
        return None
    prepared = mapfile.is_map(args.map) or (args.map / "datasets.yml").is_file()
    folder = args.database_cache or (database_cache.default_folder(args.map) if prepared
                                     else None)
    if folder is None:
        print("database cache: in memory for this run (give --database-cache DIR to keep it)")
        return database_cache.DatabaseCache(params, config, args.batch_size)
    cache, path, status = database_cache.open_in_folder(folder, params, config,
                                                        args.batch_size)
    print(status)
    cache.ensure(((image.pts3d, image.color3d) for image in localization_map.database),
                 progress=lambda chunks: tqdm.tqdm(chunks, desc="map: database cache",
                                                   unit="batch"))
    if cache.dirty:
        try:
            cache.save(path)
        except OSError as error:
            print(f"warning: database cache {path} not written ({error}); it is used in "
                  "memory for this run", file=sys.stderr)
        else:
            print(f"database cache {path}: {len(cache.used)} images, "
                  f"{cache.nbytes / 1e6:.1f} MB")
    return cache


def run(args: argparse.Namespace) -> int:
    out: pathlib.Path = args.out
    recipe: InferenceRecipe = args.inference
    existing = [path for path in (out, status_path(out), recipe_path(out)) if path.exists()]
    if existing and not args.overwrite:
        print(f"error: {', '.join(map(str, existing))} exist(s); pass --overwrite to replace",
              file=sys.stderr)
        return 2
    if args.viz is not None and args.viz.exists() and not args.overwrite and (
            not args.viz.is_dir() or any(args.viz.iterdir())):
        print(f"error: --viz {args.viz} exists and is not an empty folder; pass --overwrite "
              f"to write into it", file=sys.stderr)
        return 2
    try:
        checkpoint, lines = map_weights.checkpoint_for_map(args.checkpoint, args.map)
        fallback, fallback_lines = map_weights.fallback_for_map(
            args.fallback_checkpoint, args.fallback, args.checkpoint, args.map)
        for line in lines + fallback_lines:
            print(line)
        params, config = convert.load_any_checkpoint(checkpoint)
        config = dataclasses.replace(config, compute_dtype=recipe.precision)
        if fallback is not None:
            fallback_params, fallback_config = convert.load_any_checkpoint(fallback)
            fallback_config = dataclasses.replace(fallback_config,
                                                  compute_dtype=recipe.precision)
        localization_map = load_map(args)
        pairs = colmap.read_pairs(args.pairs) if args.pairs else None
        prior_poses = read_poses(args.prior_poses) if args.prior_poses else None
    except (OSError, ValueError, BadSampleError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if not localization_map.database:
        print(f"error: {localization_map.name}: no usable database image "
              f"({len(localization_map.left_out)} left out)", file=sys.stderr)
        return 2
    print(f"map {localization_map.name}: {len(localization_map.database)} database images"
          + (f" ({len(localization_map.left_out)} left out)" if localization_map.left_out
             else ""))
    try:
        cache = open_database_cache(args, params, config, localization_map)
        fallback_cache = (open_database_cache(args, fallback_params, fallback_config,
                                              localization_map)
                          if fallback is not None else None)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    matcher = Matcher(params, config, recipe, args.batch_size, database_cache=cache)
    fallback_matcher = (Matcher(fallback_params, fallback_config, recipe, args.batch_size,
                                database_cache=fallback_cache)
                        if fallback is not None else None)
    coarse_index = point_index = None
    if pairs is None and prior_poses is None:
        coarse_index = first_stage(recipe, localization_map)
        point_index = second_round_index(recipe, localization_map, coarse_index)
    written = write_recipe(out, recipe)
    print(f"recipe {recipe.name}: {written}")
    def localized_with(path: pathlib.Path, weights_matcher: Matcher,
                       weights: pathlib.Path) -> Localization:
        result = localize_query(path, localization_map, weights_matcher, recipe, pairs,
                                args.focal, args.seed, prior_poses, args.estimate_focal,
                                args.map_camera_by_size, coarse_index=coarse_index,
                                point_index=point_index)
        return dataclasses.replace(result, weights=str(weights))

    results = []
    for path in tqdm.tqdm(args.queries, desc="localizing", unit="query"):
        result = localized_with(path, matcher, checkpoint)
        if fallback_matcher is not None:
            result = fall_back(result, functools.partial(localized_with, path,
                                                         fallback_matcher, fallback), recipe)
        results.append(result)
        status = write_results(out, results)     # as they come: a later crash keeps them
    if args.viz is not None:
        pictures = write_pictures(args.viz, args.queries, results, localization_map)
        print(f"{len(pictures)} picture(s) in {args.viz}")
    localized = sum(result.success for result in results)
    print(f"localized {localized} / {len(results)} queries; poses in {out}, per-query "
          f"status in {status}")
    for result in results:
        if not result.success:
            print(f"  {result.name}: {result.reason}")
    report_uncertain(results)
    if results and not localized:
        print(f"error: no query was localised ({len(results)} tried; reasons in {status})",
              file=sys.stderr)
        return 1
    return 0


def report_uncertain(results: Sequence[Localization]) -> list[Localization]:
    """Prints a warning naming the localised queries whose camera centre the inliers
    pin down to worse than `uncertainty.UNCERTAIN_POSITION` of its distance to the
    scene; returns them."""
    uncertain = [result for result in results
                 if result.success and result.uncertainty is not None
                 and not result.uncertainty.relative_centre_std <= UNCERTAIN_POSITION]
    if not uncertain:
        return uncertain
    print(f"warning: {len(uncertain)} pose(s) whose position the matches pin down to "
          f"worse than {UNCERTAIN_POSITION:.0%} of the distance to the scene (standard "
          "error; status columns centre_std, focal_std):")
    for result in uncertain:
        spread = result.uncertainty
        focal = ("" if spread.focal_std is None
                 else f"; its focal, estimated, +-{spread.focal_std:.1%}")
        print(f"  {result.name}: centre +-{spread.centre_std:.3g} map units "
              f"({spread.relative_centre_std:.1%} of its distance{focal})")
    if any(result.uncertainty.focal_std is not None for result in uncertain):
        print("  an estimated focal trades against the distance to the scene: give the "
              "photo's focal (--focal, or keep its EXIF) to pin the camera along its axis")
    print(f"  --max-position-uncertainty {UNCERTAIN_POSITION:g} refuses such poses")
    return uncertain


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """The command line, with `inference`: the resolved `InferenceRecipe` of `--recipe`
    and the flags that override its fields."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.inference = cli.recipe_from_args(parser, args)
    if args.inference.merge not in LOCALIZE_MERGES:
        parser.error(f"--merge {args.inference.merge}: localize merges the matches of its "
                     f"database images: expected one of {', '.join(LOCALIZE_MERGES)}")
    return args


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    compilation_cache.enable()
    return run(args)
