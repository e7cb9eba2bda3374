"""Localise new images against a map with a trained matcher.

    python -m a2gnn_jax.localize --map MAP --queries IMG [IMG ...] [--checkpoint CKPT]
                                 --out poses.txt [--pairs FILE] [options]

The map is a descriptor-free map file (`map.npz`, or the map folder holding it, written
by `python -m a2gnn_jax.map build | export`), a COLMAP model directory, prepared in memory
as `prepare colmap` would (images from --map-images, or an `images` folder found beside
the model), or a prepared dataset (a folder holding datasets.yml + data_processed:
written by `prepare colmap`, or the released GoMatch files). Each database image keeps
the map's 3D points tied to its own keypoints, as the evaluation's samples do. The
weights are `--checkpoint`'s, or, without it, the map folder's fine-tuned ones
(MAP/finetuned, written by `map finetune` and keyed to the map file: `map.map_weights`).

Per query:
1. keypoints detected as the map's were (detector, pixel convention, undistortion; a
   prepared dataset records them beside its keypoints, released ones use the released
   recipe);
2. intrinsics, the first of (the status table's `intrinsics` column says which):
   a. "map": the map's camera of the image when it is one of the map's images (its
      camera only, never its pose; the image is then also left out of its own database);
   b. "--focal": a pinhole camera of that focal length;
   c. "exif (...)": a pinhole camera of the photo's EXIF focal length
      (`FocalLengthIn35mmFilm`, else `FocalLength` with `FocalPlaneXResolution`:
      `data.exif`);
   d. "map camera WxH (n images)": the map's camera of the photo's image size, when the
      map's cameras of that size agree on their focal length within 1 %
      (`inference.focal.map_camera_of_size`; off with `--no-map-camera-by-size`);
   e. "estimated (f=...)": the focal length estimated from the matches: the query is
      matched and solved with COLMAP's prior 1.2 * max(width, height), the focal and
      pose estimated from those matches (P4Pf LO-RANSAC, `inference.focal`), and the
      query matched and solved again with that focal. When the estimate fails (or with
      `--no-estimate-focal`) the prior stays ("prior 1.2*max(w,h)", with the reason).
   Pinhole cameras (b, c, e) have their principal point at the image centre and no lens
   distortion;
3. database images from an hloc pairs file (`query db` per line, best first), by
   co-visibility with a pose prior (`--prior-poses`: the database images with the most
   tied points seen from the prior pose, `map.retrieval`), or, without either, the
   candidates matched and the `--topk` with the most accepted matches kept (the
   matcher's own score ranks them: no descriptor). The candidates are every database
   image (`--retrieval exhaustive`, maps of up to 200 images by default) or the
   `--coarse-shortlist` (10) a colour first stage scores best (`--retrieval coarse`,
   larger maps: `inference.coarse`, a histogram of point colours per image);
4. each database image matched on its own, then the one solve path of evaluate.py
   (`inference.solve`) under the test-time recipe (`--recipe`, default `default`:
   `inference.recipe`): the accepted matches (classifier probability above the model's
   `match_threshold`) merged by 3D point id over the kept images, by default only the
   merged table's mutual best cells (`--merge mutual`: one 3D point per keypoint and one
   keypoint per point; `after`: every accepted cell, the reference's evaluation; `best`:
   the merged cells, their mutual best ones and each image's own solved apart, the pose
   with the most inliers kept), then PnP-RANSAC (COLMAP's LO-RANSAC with 10000 trials
   as hloc localises; `--pose-solver ap3p` for the reference's OpenCV protocol);
5. the pose is accepted only with at least `--min-inliers` RANSAC inliers (8; 10 with
   `--merge after` or `best` over several images, whose wrong poses gather up to 8:
   docs/results.md) making up at least `--min-inlier-ratio` (default 0: off) of the
   matches it was solved on; below that the query is reported as not localised (a few
   inliers fit a wrong pose as well);
6. an accepted pose is refined by guided matching (`refinement`: the retrieved images'
   3D points it projects next to a keypoint, solved again at a shrinking radius; on the
   validation scenes the poses reach the ground-truth matches' accuracy:
   docs/results.md); `--no-refine-pose` (or `--pose-solver ap3p`) keeps RANSAC's pose.
   `--recipe accurate` adds query rolls and pruning and 100000 RANSAC trials.

Outputs: `--out` is in hloc's format, one `name qw qx qy qz tx ty tz` line per localised
image (world-to-camera, `x_cam = R X + t`, quaternion w first as in COLMAP) and nothing
else, so hloc's readers parse it. Beside it, `<out stem>_status.tsv` lists every query,
localised or not, with its number of RANSAC inliers and matches, the database images used,
where its intrinsics came from, and, for a query that could not be localised, why;
`<out stem>_recipe.json` holds the resolved recipe. The pose and status
files are rewritten (atomically) after every query, so a crash keeps the finished ones; a
query whose name the pose format cannot hold (white space) is recorded as failed without
being matched. Truncated or corrupt image files are refused (a strict decode) with the
reason in the status table.
`--viz DIR` draws each query's matches and the map from above with the localised queries
(`viz`).

The module is the whole photo-to-pose command, read top-down in the order a query
goes: its keypoints and intrinsics, its database images, matching, the solve path's
call, the pose and status files, the pictures, the command line. The map's database
side is `map.database`, the solving `inference.solve`.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import sys
import tempfile
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
import pycolmap
import tqdm

from a2gnn_jax import convert, evaluation, viz
from a2gnn_jax.inference import coarse, database_cache
from a2gnn_jax.network import geometry
from a2gnn_jax.inference import merging
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data import colmap
from a2gnn_jax.data import exif
from a2gnn_jax.data.batching import DEFAULT_BUCKETS, bucket_size
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax.data.samples import EVAL_NPTS
from a2gnn_jax import cli
from a2gnn_jax.cli import positive_int
from a2gnn_jax.map import map_weights, mapfile
from a2gnn_jax.map.database import (MIN_POINTS, DatabaseImage, LocalizationMap,
                                    colors_to_unit_range, find_model_images, is_colmap_model,
                                    load_colmap_map, load_dataset_map, load_map_file)
from a2gnn_jax.map.retrieval import rank_by_prior_pose
from a2gnn_jax.inference import focal as focal_lib
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import DEFAULT_COARSE_SHORTLIST, InferenceRecipe

DEFAULT_RECIPE = "default"   # `inference.recipe.RECIPES`: top-10, merge mutual, LO-RANSAC, refined
DEFAULT_BATCH_SIZE = 8
DEFAULT_POSE_THREADS = 2   # merge "best" solves its k + 2 candidate sets side by side
LOCALIZE_MERGES = ("mutual", "after", merging.BEST)   # "before" is evaluation only
STATUS_COLUMNS = ("name", "status", "inliers", "matches", "intrinsics", "database", "reason")


def unwritable_name_reason(name: str) -> str:
    """Why a query name cannot go into the pose file ("" when it can)."""
    if any(character.isspace() for character in name):
        return "name contains white space, which the hloc pose format cannot hold"
    return ""


class QueryFailure(Exception):
    """A query that cannot be localised; the message is the reason written out."""


# ---------------------------------------------------------------------------- the query
@dataclasses.dataclass
class QueryImage:
    """A query image ready to match (M keypoints).

    Attributes:
      name: the name written to the pose file.
      map_name: the name of the same image in the map, if it is one (its intrinsics were
        used; it is left out of its own database).
      K: (3, 3) float64 pinhole intrinsics of the keypoints.
      intrinsics: where K came from ("map", "--focal", "exif (...)", "map camera ...",
        "estimated (f=...)", "prior 1.2*max(w,h)"; module doc, step 2).
      pts2d: (M, 2) float32 bearing vectors; color2d: (M, 3) float32 in [-1, 1].
      image_size: (width, height) in pixels.
      prior_focal: K's focal is COLMAP's prior, no source gave one (`localize_query`
        estimates it).
    """

    name: str
    map_name: Optional[str]
    K: np.ndarray
    intrinsics: str
    pts2d: np.ndarray
    color2d: np.ndarray
    image_size: tuple[int, int] = (0, 0)
    prior_focal: bool = False

    @property
    def num_keypoints(self) -> int:
        return len(self.pts2d)

    def pixels(self, index: Optional[np.ndarray] = None) -> np.ndarray:
        """(P, 2) float64 keypoints in pixels of K (undistorted), those of `index` or all."""
        bearings = self.pts2d if index is None else self.pts2d[index]
        return bearings.astype(np.float64) @ self.K[:2, :2].T + self.K[:2, 2]

    def with_focal(self, focal: float, intrinsics: str) -> "QueryImage":
        """The same keypoints under a pinhole K of another focal length (same principal
        point), with the bearing vectors that K gives them."""
        K = self.K.copy()
        K[0, 0] = K[1, 1] = focal
        bearings = (self.pixels() - K[:2, 2]) / focal
        return dataclasses.replace(self, K=K, intrinsics=intrinsics, prior_focal=False,
                                   pts2d=bearings.astype(np.float32))


def query_name(path: pathlib.Path, image_root: Optional[pathlib.Path]) -> str:
    """The image's path relative to the map's image folder when it lies under it (the
    name COLMAP and the pairs files use), else the path as given."""
    if image_root is not None:
        # Absolute paths first: an image folder of symbolic links is still that folder.
        for inside, root in ((pathlib.Path(os.path.abspath(path)),
                              pathlib.Path(os.path.abspath(image_root))),
                             (path.resolve(), image_root.resolve())):
            try:
                return inside.relative_to(root).as_posix()
            except ValueError:
                continue
    return path.as_posix()


def image_size(path: pathlib.Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise QueryFailure("image file missing or unreadable")
    return int(image.shape[1]), int(image.shape[0])


PRIOR_INTRINSICS = f"prior {colmap.DEFAULT_FOCAL_FACTOR:g}*max(w,h)"


def query_camera(path: pathlib.Path, localization_map: LocalizationMap,
                 map_name: Optional[str], focal: Optional[float] = None,
                 map_camera_by_size: bool = True) -> tuple[pycolmap.Camera, str, bool]:
    """The query's camera by the precedence of the module doc (step 2, a-d).

    Returns:
      the camera, where it came from (the status table's `intrinsics`), and whether its
      focal is COLMAP's prior (no source gave one: to be estimated).
    """
    if map_name is not None:
        return localization_map.cameras[map_name], "map", False
    width, height = image_size(path)
    if focal is not None:
        return colmap.pinhole_prior_camera(width, height, focal), "--focal", False
    from_exif = exif.focal_from_exif(path, width, height)
    if from_exif is not None:
        return (colmap.pinhole_prior_camera(width, height, from_exif.focal_px),
                f"exif ({from_exif.source})", False)
    note = ""
    if map_camera_by_size:
        camera, note = focal_lib.map_camera_of_size(localization_map.cameras, width, height)
        if camera is not None:
            return camera, note, False
    intrinsics = PRIOR_INTRINSICS + (f" ({note})" if note else "")
    return colmap.pinhole_prior_camera(width, height), intrinsics, True


def prepare_query(path: str | pathlib.Path, localization_map: LocalizationMap,
                  focal: Optional[float] = None, max_points: int = EVAL_NPTS[1],
                  seed: int = 0, map_camera_by_size: bool = True) -> QueryImage:
    """Detects the query's keypoints as the map's and gives it intrinsics
    (`query_camera`; a prior focal is estimated later, by `localize_query`).

    Raises:
      QueryFailure: unreadable image, image size unlike its camera in the map, or fewer
        keypoints than the network needs.
    """
    path = pathlib.Path(path)
    name = query_name(path, localization_map.image_root)
    map_name = localization_map.find_camera_name(name)
    camera, intrinsics, prior_focal = query_camera(path, localization_map, map_name, focal,
                                                   map_camera_by_size)
    try:
        detected = colmap.detect_image(path, camera, localization_map.detection)
    except ValueError as error:
        raise QueryFailure(str(error)) from error
    if detected is None:
        raise QueryFailure("image file missing or unreadable")
    keypoints, colors, _ = detected
    if len(keypoints) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(keypoints), max_points,
                                                          replace=False))
        keypoints, colors = keypoints[keep], colors[keep]
    if len(keypoints) < MIN_POINTS:
        raise QueryFailure(f"{len(keypoints)} keypoints, fewer than {MIN_POINTS}")
    K = np.asarray(camera.calibration_matrix(), np.float64)
    return QueryImage(name=name, map_name=map_name, K=K, intrinsics=intrinsics,
                      pts2d=geometry.bearing_vectors_from_pixels(keypoints, K).astype(
                          np.float32),
                      color2d=colors_to_unit_range(colors),
                      image_size=(int(camera.width), int(camera.height)),
                      prior_focal=prior_focal)


# ---------------------------------------------------------------------------- matching
def pad_inputs(query: QueryImage, databases: Sequence[DatabaseImage], batch_size: int,
               buckets: Sequence[int] = DEFAULT_BUCKETS) -> dict[str, np.ndarray]:
    """The network inputs of one query against each database image, padded.

    Returns (B = batch_size, M / N the 2D / 3D bucket): pts2d (B, M, 2), color2d
    (B, M, 3), mask2d (B, M), pts3d (B, N, 2), color3d (B, N, 3), mask3d (B, N),
    sample_valid (B,): sample b is the query against databases[b]; the rest are fillers
    with no valid point. Padding is zero.
    """
    if not 0 < len(databases) <= batch_size:
        raise ValueError(f"pad_inputs: {len(databases)} database images for a batch of "
                         f"{batch_size}")
    m = query.num_keypoints
    largest = max(len(image.point_ids) for image in databases)
    M, N = bucket_size(m, buckets), bucket_size(largest, buckets)
    if M is None or N is None:
        raise ValueError(f"pad_inputs: {m} keypoints / {largest} 3D points, more than the "
                         f"largest bucket {max(buckets)}")
    inputs = dict(
        pts2d=np.zeros((batch_size, M, 2), np.float32),
        color2d=np.zeros((batch_size, M, 3), np.float32),
        mask2d=np.zeros((batch_size, M), bool),
        pts3d=np.zeros((batch_size, N, 2), np.float32),
        color3d=np.zeros((batch_size, N, 3), np.float32),
        mask3d=np.zeros((batch_size, N), bool),
        sample_valid=np.zeros((batch_size,), bool))
    for b, image in enumerate(databases):
        n = len(image.point_ids)
        inputs["pts2d"][b, :m] = query.pts2d
        inputs["color2d"][b, :m] = query.color2d
        inputs["mask2d"][b, :m] = True
        inputs["pts3d"][b, :n] = image.pts3d
        inputs["color3d"][b, :n] = image.color3d
        inputs["mask3d"][b, :n] = True
        inputs["sample_valid"][b] = True
    return inputs


class Matcher:
    """Matches one query against database images, `batch_size` pairs per network call.

    The network call is evaluate's (`evaluation.NetworkMatcher.from_recipe`): a match is
    a pair of the mutual assignment whose outlier-classifier probability is above the
    recipe's match threshold (default: the config's `match_threshold`; 0: every pair),
    with the recipe's query rolls and pruning.
    """

    def __init__(self, params, config: ModelConfig, recipe: InferenceRecipe,
                 batch_size: int = DEFAULT_BATCH_SIZE,
                 buckets: Sequence[int] = DEFAULT_BUCKETS, database_cache=None):
        if batch_size < 1:
            raise ValueError(f"Matcher: batch_size must be >= 1, got {batch_size}")
        self.network = evaluation.NetworkMatcher.from_recipe(params, config, recipe, "localize",
                                                             database_cache)
        self.config = config
        self.threshold = self.network.threshold
        self.batch_size = batch_size
        self.buckets = tuple(buckets)

    def __call__(self, query: QueryImage, databases: Sequence[DatabaseImage]
                 ) -> list[np.ndarray]:
        """The scores of the accepted matches per database image: one (n_i, M) float
        array each (n_i its points, M the query's keypoints), > 0 where accepted, 0 else."""
        scores_per_image = []
        for start in range(0, len(databases), self.batch_size):
            chunk = list(databases[start:start + self.batch_size])
            accepted, scores = self.network.match(
                pad_inputs(query, chunk, self.batch_size, self.buckets))
            for b, image in enumerate(chunk):
                n, m = len(image.point_ids), query.num_keypoints
                scores_per_image.append(np.where(accepted[b, :n, :m], scores[b, :n, :m], 0.0))
        return scores_per_image


def solve_query(query: QueryImage, databases: Sequence[DatabaseImage],
                scores: Sequence[np.ndarray], recipe: InferenceRecipe,
                num_threads: int = DEFAULT_POSE_THREADS) -> tuple[solve.Solution, np.ndarray]:
    """The query's pose from its database images' accepted matches (`Matcher`'s
    scores): the one solve path (`inference.solve`: merge, PnP-RANSAC, the recipe's
    acceptance rule, refinement), evaluate.py's.

    Returns the solution and the (P, 3) merged points its rows index.
    """
    if recipe.merge not in LOCALIZE_MERGES:
        raise ValueError(f"merge {recipe.merge!r}: localize merges the matches of its database "
                         f"images: expected one of {', '.join(LOCALIZE_MERGES)}")
    _, rows, xyz = solve.merged_points([image.point_ids for image in databases],
                                       [image.xyz for image in databases])
    sets = solve.match_sets(rows, scores, len(xyz), recipe.merge)
    solution = solve.solve(query.pts2d, xyz, sets, recipe.ransac(), solve.refinement_of(recipe),
                           acceptance=recipe, num_images=len(databases),
                           num_threads=num_threads)
    return solution, xyz


# ------------------------------------------------------------------------- localisation
@dataclasses.dataclass
class Localization:
    """The result of one query.

    Attributes:
      name: the query's name; success: a pose was found.
      R: (3, 3), t: (3,) world-to-camera pose, None on failure.
      num_inliers, num_matches: RANSAC inliers among the matches the pose was solved
        on (with merge "best" the chosen candidate set's).
      database: names of the database images the matches came from.
      intrinsics: where the query's K came from ("" when it failed before).
      reason: why it failed (empty on success).
      K: (3, 3) the query's intrinsics; match_pixels: (P, 2) its matched keypoints in
        pixels of K (undistorted); match_xyz: (P, 3) their 3D points; inlier_mask: (P,)
        RANSAC inliers. None when it failed before matching (for `--viz`).
      num_support: the pairs the refined pose explains (`refinement.support`), 0 when the
        pose was not refined.
    """

    name: str
    success: bool
    R: Optional[np.ndarray] = None
    t: Optional[np.ndarray] = None
    num_inliers: int = 0
    num_matches: int = 0
    database: tuple[str, ...] = ()
    intrinsics: str = ""
    reason: str = ""
    K: Optional[np.ndarray] = None
    match_pixels: Optional[np.ndarray] = None
    match_xyz: Optional[np.ndarray] = None
    inlier_mask: Optional[np.ndarray] = None
    num_support: int = 0


def _pairs_of(query: QueryImage, pairs: dict[str, list[str]]) -> Optional[list[str]]:
    for name in (query.name, query.map_name, pathlib.PurePosixPath(query.name).name):
        if name is not None and name in pairs:
            return pairs[name]
    return None


def coarse_index_of(localization_map: LocalizationMap) -> coarse.CoarseIndex:
    """The coarse first stage's index of the map's database images (their tied points'
    colours), in the map's order."""
    return coarse.CoarseIndex.of_images([image.name for image in localization_map.database],
                                        [image.color3d for image in localization_map.database])


def coarse_candidates(query: QueryImage, coarse_index: coarse.CoarseIndex, k: int) -> list[int]:
    """Indices into the index's images (the map's database, in order) of the `k` whose
    colours are closest to the query's keypoints' (never the query's own map image)."""
    return coarse_index.shortlist(coarse.colour_embedding(query.color2d), k,
                                  exclude={query.map_name} if query.map_name else None)


def first_stage(recipe: InferenceRecipe, localization_map: LocalizationMap
                ) -> Optional[coarse.CoarseIndex]:
    """The coarse index `retrieve` shortlists with for this map, or None to match every
    database image (`recipe.retrieval_for` the map's size). A map whose images' colours do
    not spread (`coarse.MIN_SPREAD`) is matched exhaustively under `auto` and keeps the
    asked-for coarse stage otherwise, with a warning either way. Says which on stdout."""
    size = len(localization_map.database)
    index = None
    if recipe.retrieval_for(size) == "coarse":
        index = coarse_index_of(localization_map)
        if index.spread < coarse.MIN_SPREAD:
            fallback = recipe.retrieval == "auto"
            print(f"warning: the map's images all have nearly the same colours (spread "
                  f"{index.spread:.3f} < {coarse.MIN_SPREAD}), so the coarse first stage "
                  f"cannot rank them; "
                  + ("matching all of them instead" if fallback else
                     "--retrieval coarse keeps its shortlist (mostly in map order)"),
                  file=sys.stderr)
            if fallback:
                index = None
    if index is not None:
        print(f"retrieval: coarse (the network matches the {min(recipe.coarse_shortlist, size)}"
              f" of the {size} database images whose colours are closest to each query's; "
              f"--retrieval exhaustive matches all)")
    else:
        print(f"retrieval: exhaustive (the network matches all {size} database images; "
              f"--retrieval coarse shortlists them first)")
    return index


def retrieve(query: QueryImage, localization_map: LocalizationMap,
             pairs: Optional[dict[str, list[str]]], topk: int, matcher: Matcher,
             prior_poses: Optional[dict[str, tuple[np.ndarray, np.ndarray]]] = None,
             coarse_index: Optional[coarse.CoarseIndex] = None,
             coarse_shortlist: int = DEFAULT_COARSE_SHORTLIST
             ) -> tuple[list[DatabaseImage], list[np.ndarray]]:
    """The query's database images (at most `topk`) and their accepted matches' scores
    (`Matcher`: (n_i, M), > 0 where accepted).

    With `pairs`: its listed images in order; with `prior_poses` (name -> (R, t)): the
    images with the most tied points seen from the query's prior pose
    (`map.retrieval.rank_by_prior_pose`); without either: the candidates matched, the
    `topk` with the most accepted matches kept (ties by name). The candidates are every
    database image, or with `coarse_index` (`coarse_index_of(localization_map)`) the
    `coarse_shortlist` its colour first stage scores best. The query's own map image is
    never among them.
    """
    def is_query(image: DatabaseImage) -> bool:
        return query.map_name is not None and image.name == query.map_name

    if prior_poses is not None:
        prior = _pairs_of(query, prior_poses)
        if prior is None:
            raise QueryFailure("no line for this query in the prior pose file")
        candidates = [image for image in localization_map.database if not is_query(image)]
        ranked = rank_by_prior_pose([image.name for image in candidates],
                                    [image.xyz for image in candidates], query.K, *prior,
                                    *query.image_size, topk)
        if not ranked:
            raise QueryFailure("no database point is in view from the prior pose")
        pairs = {query.name: ranked}

    if pairs is not None:
        listed = _pairs_of(query, pairs)
        if listed is None:
            raise QueryFailure("no line for this query in the pairs file")
        chosen, unknown = [], []
        for name in listed:
            image = localization_map.find_database(name)
            if image is None:
                unknown.append(name)
            elif not is_query(image) and all(image.name != other.name for other in chosen):
                chosen.append(image)
        if not chosen:
            detail = f" ({len(unknown)} unknown or unusable: {', '.join(unknown[:3])})" \
                if unknown else ""
            raise QueryFailure(f"no usable database image in the pairs file{detail}")
        chosen = chosen[:topk]
        return chosen, matcher(query, chosen)

    candidates = [image for image in localization_map.database if not is_query(image)]
    if not candidates:
        raise QueryFailure("the map has no usable database image")
    if coarse_index is not None:
        if coarse_index.names != tuple(image.name for image in localization_map.database):
            raise ValueError("coarse retrieval: the index is not of this map's database images")
        candidates = [localization_map.database[i]
                      for i in coarse_candidates(query, coarse_index, coarse_shortlist)]
    scores = matcher(query, candidates)
    counts = [int((image_scores > 0).sum()) for image_scores in scores]
    order = sorted(range(len(candidates)), key=lambda i: (-counts[i], candidates[i].name))
    kept = order[:topk]
    return [candidates[i] for i in kept], [scores[i] for i in kept]


def focal_of_matches(query: QueryImage, solution: solve.Solution, xyz: np.ndarray,
                     settings: focal_lib.FocalEstimation, seed: int
                     ) -> focal_lib.FocalEstimate:
    """The focal length the solution's matches give (`inference.focal.estimate_focal`:
    P4Pf LO-RANSAC on the kept set's matches, in pixels of the query's K)."""
    return focal_lib.estimate_focal(query.pixels(solution.keypoint_index),
                                    xyz[solution.point_rows], *query.image_size, settings,
                                    seed)


def localize_query(path: str | pathlib.Path, localization_map: LocalizationMap,
                   matcher: Matcher, recipe: InferenceRecipe,
                   pairs: Optional[dict[str, list[str]]] = None,
                   focal: Optional[float] = None, seed: int = 0,
                   prior_poses: Optional[dict[str, tuple[np.ndarray, np.ndarray]]] = None,
                   estimate_focal: bool = True, map_camera_by_size: bool = True,
                   focal_estimation: focal_lib.FocalEstimation = focal_lib.FocalEstimation(),
                   coarse_index: Optional[coarse.CoarseIndex] = None) -> Localization:
    """Localises one image file against the map (steps in the module docstring).

    `matcher(query, databases)` gives the accepted matches' scores per database image
    (`Matcher`, built from the same recipe); `pairs` or `prior_poses` choose the
    database images (`retrieve`; at most `recipe.topk`), else `coarse_index` shortlists
    `recipe.coarse_shortlist` of them for the network to rank (None: all of them are
    matched); `solve_query` merges, solves,
    accepts and refines under `recipe`. A RANSAC pose the recipe does not accept is
    reported as a failure, with its inliers.

    A query with no known focal (`QueryImage.prior_focal`; unless `estimate_focal` is
    False): its matches under the prior give a first estimate (`focal_of_matches`); the
    query is matched again under it (the network sees the right bearings), and those
    matches, more of them right, give the estimate the final pose is solved under (the
    same matches, no third network pass). A failed first estimate keeps the prior's pose
    (the label says why), a failed second one the first estimate's.
    """
    path = pathlib.Path(path)
    unwritable = unwritable_name_reason(query_name(path, localization_map.image_root))
    if unwritable:
        return Localization(name=query_name(path, localization_map.image_root),
                            success=False, reason=unwritable)
    try:
        query = prepare_query(path, localization_map, focal, recipe.max_points, seed,
                              map_camera_by_size)
    except QueryFailure as failure:
        return Localization(name=query_name(path, localization_map.image_root),
                            success=False, reason=str(failure))
    def match_and_solve(query: QueryImage):
        databases, scores = retrieve(query, localization_map, pairs, recipe.topk, matcher,
                                     prior_poses, coarse_index, recipe.coarse_shortlist)
        return (databases, scores) + solve_query(query, databases, scores, recipe)

    seed_of_ransac = recipe.ransac().seed
    try:
        databases, scores, solution, xyz = match_and_solve(query)
        if query.prior_focal and estimate_focal:
            first = focal_of_matches(query, solution, xyz, focal_estimation, seed_of_ransac)
            if not first.success:
                query = dataclasses.replace(query, intrinsics=f"{query.intrinsics} (focal "
                                                              f"not estimated: {first.reason})")
            else:
                query = query.with_focal(first.focal, f"estimated (f={first.focal:.1f})")
                databases, scores, solution, xyz = match_and_solve(query)
                second = focal_of_matches(query, solution, xyz, focal_estimation,
                                          seed_of_ransac)
                if second.success:
                    query = query.with_focal(second.focal, f"estimated (f={second.focal:.1f})")
                    solution, xyz = solve_query(query, databases, scores, recipe)
    except QueryFailure as failure:
        return Localization(name=query.name, success=False, intrinsics=query.intrinsics,
                            reason=str(failure))
    estimate = solution.estimate
    keypoint_index = solution.keypoint_index
    result = Localization(name=query.name, success=solution.success,
                          num_matches=solution.num_matches,
                          database=tuple(databases[index].name for index in solution.images),
                          intrinsics=query.intrinsics, reason=solution.reason, K=query.K,
                          match_pixels=query.pixels(keypoint_index),
                          match_xyz=xyz[solution.point_rows], inlier_mask=estimate.inliers)
    if estimate.success:
        result.num_inliers = solution.num_inliers
    if solution.success:
        result.R, result.t = solution.R, solution.t
        result.num_support = solution.num_support or 0
    return result


# ------------------------------------------------------------------------------ output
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
            writer.writerow([result.name, "localized" if result.success else "failed",
                             result.num_inliers, result.num_matches, result.intrinsics,
                             ",".join(result.database), result.reason])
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


# ------------------------------------------------------------------------------- the CLI


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m a2gnn_jax.localize",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Localise images against a COLMAP map (or a prepared dataset) with a "
                    "trained A2-GNN / GoMatch matcher; writes hloc-style poses.",
        epilog=__doc__.split("\n\n", 2)[2])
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
        for line in lines:
            print(line)
        params, config = convert.load_any_checkpoint(checkpoint)
        config = dataclasses.replace(config, compute_dtype=recipe.precision)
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
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    matcher = Matcher(params, config, recipe, args.batch_size, database_cache=cache)
    coarse_index = None
    if pairs is None and prior_poses is None:
        coarse_index = first_stage(recipe, localization_map)
    written = write_recipe(out, recipe)
    print(f"recipe {recipe.name}: {written}")
    results = []
    for path in tqdm.tqdm(args.queries, desc="localizing", unit="query"):
        results.append(localize_query(path, localization_map, matcher, recipe, pairs,
                                      args.focal, args.seed, prior_poses,
                                      args.estimate_focal, args.map_camera_by_size,
                                      coarse_index=coarse_index))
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
    if results and not localized:
        print(f"error: no query was localised ({len(results)} tried; reasons in {status})",
              file=sys.stderr)
        return 1
    return 0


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
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
