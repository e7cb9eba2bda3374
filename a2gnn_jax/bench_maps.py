"""The cost of a query against a map of D database images (`bench --map-sizes`).

    python -m a2gnn_jax.bench --map-sizes 10 100 1000 [10000] --json OUT
                              [--retrieval exhaustive|coarse] [--coarse-shortlist 10]
                              [--map-queries 3] [--shortlist 10] [--max-matched 2000]
                              [--checkpoint CKPT] [--batch-size 8] [--sharded]
    python -m a2gnn_jax.bench --real-scenes DATA --map-queries 2 --retrieval coarse ...

Without `--pairs` or `--prior-poses`, `localize --map` finds a query's database images
itself: exhaustively (the network matches every database image, the `--topk` with the
most accepted matches kept) or coarse-to-fine (a colour first stage,
`inference.coarse`, shortlists `--coarse-shortlist` images and the network ranks only
those). This benchmark measures what either costs as the map grows, on maps it builds
itself:

1. The map: a "city" of synthetic plazas (`data.synthetic.generate_scene`, the training
   scenes' generator), tile after tile, each tile its own scene moved 1 km from the
   others (its 3D point ids offset, so no two tiles share a point), until it holds D
   database images. Each database image is built as a map's is
   (`map.database.database_image`: its tied points, subsampled to the recipe's
   `max_points`). The queries are images of the first tiles the generator chose as
   queries (held out of the database), with their true intrinsics; the same queries at
   every D. With `--real-scenes DIR` the map is instead every real scene in DIR at
   once (`build_real_map`: each scene's COLMAP model and photos, prepared as `localize`
   prepares a model), and the queries are `--map-queries` map images of each scene,
   each left out of its own search (leave-one-out), judged in its scene's model.
2. The database side: the per-map database cache, opened, completed and saved in a
   temporary folder as `localize` does for a prepared map (`localize.open_database_cache`),
   so the timed queries run against a warm cache.
3. Per query, timed: `localize.retrieve` and `localize.solve_query` (merge, LO-RANSAC,
   refinement: the `default` recipe). Exhaustive: every database image matched by
   `localize.Matcher`, the `--shortlist` with the most accepted matches kept; it
   matches the shortlist as part of ranking it, so `topk_matching_ms` is 0 and
   `ms_per_query` = `retrieval_ms` + `pose_ms`. Coarse: the first stage (timed apart
   as `first_stage_ms`, its shortlist's recall `first_stage_recall`), then its
   shortlist matched (`topk_matching_ms`). The network is compiled before the timed
   queries (one database image of each padding bucket). With `--sharded` the database
   side is spread over every JAX device: exhaustive ranking by
   `sharded_retrieval.retrieve` (the same shortlist; the kept images matched again by
   `localize.Matcher` for their scores), the coarse first stage by
   `sharded_retrieval.ShardedCoarseIndex`.

The truth: a database image is truly co-visible with a query by the generator's own
rule for a query's `topk` (`synthetic._choose_queries`): it shares a fraction of the
query's observed 3D points (the generator's SfM observations) within the scene's
`overlap_range`, ranked by the number shared (ties by name), the first `--shortlist`
kept (`covisible_images`). For real scenes the rule is the same with a share of 5-100 %
of the query's observed points (`REAL_OVERLAP_RANGE`), the query's own image left out.
`shortlist_recall` is the fraction of them in the shortlist, averaged over the queries
(a query with none in the map is left out); a real query's pose is `right` within 5
degrees and 5 % of its scene's camera spread (camera centres).

Above `--max-matched` database images a query is not matched exhaustively (minutes per
query): it is matched against an evenly strided sample of `--max-matched` of them, and
`retrieval_ms` is that time scaled by D / sample (matching costs the same per image:
each batch is independent); `extrapolated` is then true and `shortlist_recall` and the
pose errors are None (the shortlist of a sample is not the map's). The map and its
cache are still built whole, so the memory figures are measured.

Coarse retrieval matches only its shortlist, so it is never extrapolated.

Per map size (JSON `map_results`): `map_size`, `source`, `retrieval`,
`coarse_shortlist`, `ms_per_query`, `retrieval_ms`, `first_stage_ms`,
`topk_matching_ms`, `pose_ms`, `shortlist_recall`, `first_stage_recall`, `right`,
`auc_5px` (real scenes: evaluate.py's AUC of the reprojection error of each query's own
SfM matches under its pose, failures infinite),
`index_mb` (the first stage's embeddings), `covisible_per_query`,
`peak_rss_mb` (the worker process's peak, building included), `query_peak_rss_mb`
(the peak while querying the warm map, where the kernel can reset the mark, else None),
`cache_mb` (the cache's entries in memory), `cache_build_s`, `map_build_s`,
`queries_timed`, `extrapolated`, `images_matched` per query, `sharded` and
`devices`, the pose errors and `load_avg_1min`, and per query its shortlist
(`per_query`). Every map size runs in a fresh subprocess, so its memory is its own.
Parameters: `--checkpoint` (the recall means something only with trained weights), else
random ones in the model's shapes, as the rest of `bench`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Callable, Optional, Sequence

import numpy as np

from a2gnn_jax import cli, localize, metrics, sharded_retrieval
from a2gnn_jax.inference.recipe import DEFAULT_COARSE_SHORTLIST
from a2gnn_jax.data import colmap
from a2gnn_jax.data.batching import bucket_size
from a2gnn_jax.data.samples import ground_truth_matches
from a2gnn_jax.data import synthetic
from a2gnn_jax.map.database import (DatabaseImage, LocalizationMap, colors_to_unit_range,
                                    database_image)
from a2gnn_jax.network import geometry

RETRIEVALS = ("exhaustive", "coarse")
RESULT_PREFIX = "BENCH_MAPS_RESULT "
TILE_SPACING_M = 1000.0        # tiles lie this far apart (farther than any camera sees)
TILE_GRID_WIDTH = 20
POINT_ID_STRIDE = 10 ** 9      # tile i's point ids are offset by i x this
DEFAULT_TILE_IMAGES = 30       # images per synthetic tile (the training scenes' default)
DEFAULT_QUERIES = 3
DEFAULT_MAX_MATCHED = 2000


def check_retrieval(name: str) -> str:
    """`name` if it is a retrieval this benchmark can run; ValueError otherwise."""
    if name in RETRIEVALS:
        return name
    raise ValueError(f"--retrieval {name!r}: expected one of {', '.join(RETRIEVALS)}")


@dataclasses.dataclass(frozen=True)
class MapBenchSettings:
    """One map size's measurement.

    Attributes:
      map_size: D, database images in the map.
      queries: queries timed (fewer when the first tiles hold fewer).
      shortlist: database images kept per query (the recipe's topk).
      retrieval: "exhaustive" or "coarse" (`RETRIEVALS`; `recipe.retrieval`).
      coarse_shortlist: images the coarse first stage keeps for the network.
      max_matched: above this many database images a query is matched against a strided
        sample of this many and the time extrapolated.
      tile_images: images per synthetic tile (queries and database images).
      seed: of the tiles (tile i's scene seed derives from (seed, i)).
      batch_size: query-database pairs per network call (`localize --batch-size`).
      max_points: points per side at most (the recipe's `max_points`).
      sharded: rank with the database side spread over every JAX device
        (`sharded_retrieval`) instead of `localize.retrieve`.
      queries_per_tile: queries drawn from one synthetic tile at most (None: all the
        generator chose there, tile after tile; a tile's queries leave it few database
        images to be co-visible with).
      real_scenes: a folder of real scenes (`<scene>/sparse[/0]`, `<scene>/images`): the
        map is all of them together and `map_size` is ignored (`build_real_map`).
    """

    map_size: int
    queries: int = DEFAULT_QUERIES
    shortlist: int = 10
    retrieval: str = "exhaustive"
    coarse_shortlist: int = DEFAULT_COARSE_SHORTLIST
    max_matched: int = DEFAULT_MAX_MATCHED
    tile_images: int = DEFAULT_TILE_IMAGES
    seed: int = 0
    batch_size: int = localize.DEFAULT_BATCH_SIZE
    max_points: int = 1024
    sharded: bool = False
    real_scenes: Optional[str] = None
    queries_per_tile: Optional[int] = None

    def __post_init__(self):
        check_retrieval(self.retrieval)
        for name in ("map_size", "queries", "shortlist", "max_matched", "tile_images",
                     "batch_size", "max_points", "coarse_shortlist", "queries_per_tile"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"map bench: {name}={getattr(self, name)} must be >= 1")


# ----------------------------------------------------------------------------- the map
@dataclasses.dataclass
class BenchQuery:
    """A query held out of the map (or a map image left out of its own search), with its
    truth.

    Attributes:
      query: the `localize.QueryImage` (true intrinsics, keypoints as detected).
      R: (3, 3), t: (3,) its true world-to-camera pose in the city's frame.
      observed: (o,) int64 ids of the 3D points it observes (the generator's SfM
        observations, offset as the tile's).
      overlap_range: the share of its observed points an image must see to count as
        co-visible (the generator's range for a synthetic tile).
      tolerance: the translation error below which (with 5 degrees) a pose is right: 5 %
        of its scene's camera spread (None for synthetic tiles: metres are reported).
      truth_pixels: (m, 2) keypoints in pixels of K, truth_xyz: (m, 3) their 3D points:
        the query's ground-truth matches as evaluate.py finds them
        (`samples.ground_truth_matches` on its observed points under its true pose),
        whose mean reprojection error under the estimated pose gives the AUC@5px
        (None for synthetic tiles).
    """

    query: localize.QueryImage
    R: np.ndarray
    t: np.ndarray
    observed: np.ndarray
    overlap_range: tuple[float, float]
    tolerance: Optional[float] = None
    truth_pixels: Optional[np.ndarray] = None
    truth_xyz: Optional[np.ndarray] = None


@dataclasses.dataclass
class BenchMap:
    """A map (synthetic tiles, `build_city`, or real scenes, `build_real_map`) and its
    queries.

    Attributes:
      localization_map: the map as `localize` reads one (database images sorted by name).
      observed: database image name -> (o,) int64 ids of the 3D points it observes.
      queries: the held-out queries.
    """

    localization_map: LocalizationMap
    observed: dict[str, np.ndarray]
    queries: list[BenchQuery]


def tile_offset(tile: int) -> np.ndarray:
    """(3,) the world offset of tile `tile`: a grid TILE_GRID_WIDTH wide, TILE_SPACING_M
    apart (400 tiles within 20 km of the origin: float32 world coordinates keep ~2 mm)."""
    return np.array([tile % TILE_GRID_WIDTH, tile // TILE_GRID_WIDTH, 0.0]) * TILE_SPACING_M


def tile_scene(tile: int, seed: int, tile_images: int) -> synthetic.SyntheticScene:
    """Tile `tile`'s scene (deterministic in (seed, tile)); re-drawn until the generator
    finds a query in it, as `SyntheticSource` does."""
    config = synthetic.SyntheticConfig(num_images=tile_images)
    for attempt in range(20):
        sequence = np.random.SeedSequence([seed, tile, attempt])
        generated = synthetic.generate_scene(config, int(sequence.generate_state(1)[0]),
                                             name=f"tile{tile:05d}")
        if generated.scene.query_ids:
            return generated
    raise RuntimeError(f"map bench: tile {tile}: no image qualifies as a query in 20 tries")


def _moved_database_image(image: DatabaseImage, tile: int) -> DatabaseImage:
    """A tile's database image in the city: named `tileNNNNN/NAME`, its point ids and
    world coordinates offset (bearing vectors unchanged: the camera moved with them)."""
    return dataclasses.replace(
        image, image_id=f"{tile}:{image.image_id}", name=f"tile{tile:05d}/{image.name}",
        point_ids=image.point_ids + tile * POINT_ID_STRIDE,
        xyz=(image.xyz + tile_offset(tile)).astype(np.float32))


def _query_image(record, name: str, map_name: Optional[str], intrinsics: str,
                 max_points: int, rng: np.random.Generator) -> localize.QueryImage:
    """A scene image's keypoints as a query (subsampled to `max_points` as
    `localize.prepare_query` does), under its true K."""
    keypoints, colors = np.asarray(record.keypoints), np.asarray(record.colors)
    if len(keypoints) > max_points:
        keep = np.sort(rng.choice(len(keypoints), max_points, replace=False))
        keypoints, colors = keypoints[keep], colors[keep]
    K = np.asarray(record.K, np.float64)
    return localize.QueryImage(
        name=name, map_name=map_name, K=K, intrinsics=intrinsics,
        pts2d=geometry.bearing_vectors_from_pixels(keypoints, K).astype(np.float32),
        color2d=colors_to_unit_range(colors),
        image_size=(int(record.width), int(record.height)))


def _bench_query(scene, image_id, tile: int, overlap_range, max_points: int,
                 rng: np.random.Generator) -> BenchQuery:
    """A scene image as a query: its keypoints, true K, pose moved with its tile."""
    record = scene.images[image_id]
    query = _query_image(record, f"tile{tile:05d}/{record.name}", None, "true K", max_points,
                         rng)
    R = np.asarray(record.R, np.float64)
    t = np.asarray(record.t, np.float64) - R @ tile_offset(tile)
    observed = np.asarray(record.observed_point_ids, np.int64) + tile * POINT_ID_STRIDE
    return BenchQuery(query, R, t, observed, tuple(overlap_range))


def build_city(map_size: int, num_queries: int, tile_images: int = DEFAULT_TILE_IMAGES,
               seed: int = 0, max_points: int = 1024,
               queries_per_tile: Optional[int] = None) -> BenchMap:
    """A map of `map_size` database images from synthetic tiles, and up to
    `num_queries` queries held out of it (the generator's queries of the first tiles,
    in order, at most `queries_per_tile` of each (None: as many as it has); the
    database images are every other image of the tiles, in tile order, the last tile cut
    at `map_size`)."""
    rng = np.random.default_rng(seed)
    database: list[DatabaseImage] = []
    observed: dict[str, np.ndarray] = {}
    queries: list[BenchQuery] = []
    tile = 0
    while len(database) < map_size:
        generated = tile_scene(tile, seed, tile_images)
        scene = generated.scene
        query_ids = set()
        if len(queries) < num_queries:
            take = num_queries - len(queries)
            if queries_per_tile is not None:
                take = min(take, queries_per_tile)
            for image_id in scene.query_ids[:take]:
                queries.append(_bench_query(scene, image_id, tile,
                                            synthetic.SyntheticConfig().overlap_range,
                                            max_points, rng))
                query_ids.add(image_id)
        for image_id, record in sorted(scene.images.items(), key=lambda item: item[1].name):
            if image_id in query_ids or len(database) >= map_size:
                continue
            image = database_image(scene, image_id, max_points, rng)
            if isinstance(image, str):
                continue
            image = _moved_database_image(image, tile)
            database.append(image)
            observed[image.name] = (np.asarray(record.observed_point_ids, np.int64)
                                    + tile * POINT_ID_STRIDE)
        tile += 1
    database.sort(key=lambda image: image.name)
    localization_map = LocalizationMap(name=f"synthetic city of {map_size} images",
                                       database=database, cameras={},
                                       detection=colmap.PrepareOptions())
    return BenchMap(localization_map, observed, queries)


REAL_OVERLAP_RANGE = (0.05, 1.0)   # a real image co-visible with 5 % of a query's points


def _scene_model(scene_dir: pathlib.Path) -> Optional[pathlib.Path]:
    for model in (scene_dir / "sparse" / "0", scene_dir / "sparse"):
        if (model / "images.bin").is_file() or (model / "images.txt").is_file():
            return model
    return None


def build_real_map(root: str | pathlib.Path, queries_per_scene: int, max_points: int = 1024,
                   seed: int = 0) -> BenchMap:
    """One map of every real scene under `root` (`<scene>/sparse[/0]` + `<scene>/images`,
    prepared in memory as `localize` prepares a COLMAP map), and queries that are map
    images left out of their own search (`QueryImage.map_name`: leave-one-out), the
    first `queries_per_scene` of each scene's images evenly spread over its names.

    Names are `<scene>/<image>`, point ids offset per scene (no two scenes share a
    point); each scene keeps its own world frame (a pose is judged in its scene's)."""
    root = pathlib.Path(root)
    scene_dirs = [d for d in sorted(root.iterdir()) if d.is_dir() and _scene_model(d)]
    if not scene_dirs:
        raise ValueError(f"map bench: --real-scenes {root}: no scene folder with a COLMAP "
                         f"model (sparse/0 or sparse) in it")
    colmap.quiet_pycolmap()
    rng = np.random.default_rng(seed)
    database, observed, queries = [], {}, []
    for index, scene_dir in enumerate(scene_dirs):
        scene, _ = colmap.build_scene(_scene_model(scene_dir), scene_dir / "images",
                                      scene_dir.name, colmap.PrepareOptions())
        colmap.tie_database_points(scene)
        offset = index * POINT_ID_STRIDE
        records = sorted(scene.images.values(), key=lambda record: record.name)
        centres = np.stack([-record.R.T @ record.t for record in records])
        spread = float(np.linalg.norm(centres - centres.mean(axis=0), axis=1).max()) * 2
        picks = set(np.unique(np.linspace(0, len(records) - 1, queries_per_scene)
                              .round().astype(int)).tolist()) if queries_per_scene else set()
        for position, record in enumerate(records):
            name = f"{scene_dir.name}/{record.name}"
            image = database_image(scene, record.image_id, max_points, rng)
            if not isinstance(image, str):
                database.append(dataclasses.replace(
                    image, image_id=f"{index}:{image.image_id}", name=name,
                    point_ids=image.point_ids + offset))
                observed[name] = np.asarray(record.observed_point_ids, np.int64) + offset
            if position not in picks:
                continue
            query = _query_image(record, name, name, "map", max_points, rng)
            K = query.K
            observed_xyz = scene.point_xyz[scene.point_rows(
                np.asarray(record.observed_point_ids, np.int64))]
            index_2d, index_3d = ground_truth_matches(
                np.asarray(record.keypoints, np.float64), observed_xyz, K, record.R, record.t)
            queries.append(BenchQuery(
                query, np.asarray(record.R, np.float64), np.asarray(record.t, np.float64),
                np.asarray(record.observed_point_ids, np.int64) + offset, REAL_OVERLAP_RANGE,
                0.05 * spread,
                truth_pixels=np.asarray(record.keypoints, np.float64)[index_2d],
                truth_xyz=observed_xyz[index_3d]))
    database.sort(key=lambda image: image.name)
    localization_map = LocalizationMap(name=f"{len(scene_dirs)} real scenes of {root}",
                                       database=database, cameras={},
                                       detection=colmap.PrepareOptions())
    return BenchMap(localization_map, observed, queries)


# ----------------------------------------------------------------------------- the truth
def covisible_images(query_observed: np.ndarray, names: Sequence[str],
                     observed: Sequence[np.ndarray], overlap_range: tuple[float, float],
                     limit: int) -> list[str]:
    """The database images truly co-visible with a query, best first.

    The generator's rule for a query's `topk`: an image qualifies when it shares a
    fraction of the query's observed points within `overlap_range` (and at least one);
    ranked by the number shared, ties by name; the first `limit` kept.

    Args:
      query_observed: (o,) int64 ids of the points the query observes.
      names: the database images' names; observed: their (o_i,) observed point ids.
    """
    query_points = np.unique(query_observed)
    if len(query_points) == 0:
        return []
    ranked = []
    for name, points in zip(names, observed):
        shared = int(np.isin(np.unique(points), query_points, assume_unique=True).sum())
        overlap = shared / len(query_points)
        if shared > 0 and overlap_range[0] <= overlap <= overlap_range[1]:
            ranked.append((-shared, name))
    return [name for _, name in sorted(ranked)[:limit]]


def shortlist_recall(shortlist: Sequence[str], covisible: Sequence[str]) -> Optional[float]:
    """The fraction of `covisible` in `shortlist` (None when `covisible` is empty)."""
    if not covisible:
        return None
    return len(set(shortlist) & set(covisible)) / len(set(covisible))


# ----------------------------------------------------------------------------- timing
def _rss_mb(field: str) -> Optional[float]:
    """/proc/self/status's `field` (VmRSS, VmHWM) in MB, None where there is none."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_peak_rss() -> bool:
    """Resets the kernel's peak-RSS mark of this process (Linux: clear_refs 5)."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def warm_up(matcher: localize.Matcher, query: localize.QueryImage,
            database: Sequence[DatabaseImage]) -> None:
    """Compiles the matcher for the query against each padding bucket the database uses,
    in both layouts a chunk can take (`NetworkMatcher.inputs`: one real image, or
    several sharing the query)."""
    seen = {}
    for image in database:
        seen.setdefault(bucket_size(len(image.point_ids), matcher.buckets), image)
    for image in seen.values():
        matcher(query, [image])
        matcher(query, [image, image])


def strided_sample(database: Sequence[DatabaseImage], count: int) -> list[DatabaseImage]:
    """`count` database images evenly spread over `database` (all when it holds fewer)."""
    if len(database) <= count:
        return list(database)
    picks = np.unique(np.linspace(0, len(database) - 1, count).round().astype(int))
    return [database[i] for i in picks]


@dataclasses.dataclass
class Search:
    """How the timed queries find their shortlist.

    Attributes:
      retrieve: query -> (database images kept, their scores), `localize.retrieve`'s.
      images_matched: database images it matches per query (a strided sample of the map
        above `max_matched`).
      extrapolated: it searches a sample; the time is scaled to the whole map.
      devices: devices the database side is spread over (1: `localize.retrieve` itself).
      shard_mb_per_device: the most MB of the sharded database side one device holds
        (None when not sharded).
      first_stage: query -> the names the coarse first stage keeps (None: exhaustive).
      index_mb: the first stage's index in memory.
    """

    retrieve: Callable[[localize.QueryImage], tuple[list, list]]
    images_matched: int
    extrapolated: bool
    devices: int = 1
    shard_mb_per_device: Optional[float] = None
    first_stage: Optional[Callable[[localize.QueryImage], list[str]]] = None
    index_mb: float = 0.0


def exhaustive_search(city: BenchMap, matcher: localize.Matcher,
                      settings: MapBenchSettings) -> Search:
    """`localize.retrieve` without pairs or prior poses over the city (or over a strided
    sample of `max_matched` of its images); with `settings.sharded`, ranked with the
    database side spread over every device (`sharded_retrieval`)."""
    localization_map = city.localization_map
    extrapolated = len(localization_map.database) > settings.max_matched
    searched = localization_map
    if extrapolated:
        sample = strided_sample(localization_map.database, settings.max_matched)
        searched = LocalizationMap(name=localization_map.name, database=sample, cameras={},
                                   detection=localization_map.detection)
    if not settings.sharded:
        return Search(lambda query: localize.retrieve(query, searched, None, settings.shortlist,
                                                      matcher),
                      len(searched.database), extrapolated)
    sharded = sharded_retrieval.ShardedDatabase(matcher, searched.database,
                                                sharded_retrieval.device_mesh())
    return Search(lambda query: sharded_retrieval.retrieve(query, sharded, settings.shortlist,
                                                           matcher),
                  len(searched.database), extrapolated, sharded.num_devices,
                  max(sharded.bytes_per_device().values()) / 1e6)


def coarse_search(city: BenchMap, matcher: localize.Matcher,
                  settings: MapBenchSettings) -> Search:
    """`localize.retrieve` with the coarse first stage (`inference.coarse`): the
    `coarse_shortlist` best-scored images matched by the network, the `shortlist` with
    the most accepted matches kept. Its `first_stage` returns the coarse shortlist's
    names (timed apart: the colour embedding and the scores of every image). With
    `settings.sharded` the first stage's embeddings are spread over every device
    (`sharded_retrieval.ShardedCoarseIndex`)."""
    localization_map = city.localization_map
    index = localize.coarse_index_of(localization_map)
    devices, shard_mb = 1, None
    if settings.sharded:
        index = sharded_retrieval.ShardedCoarseIndex(index, sharded_retrieval.device_mesh())
        devices, shard_mb = index.num_devices, max(index.bytes_per_device().values()) / 1e6

    def first_stage(query: localize.QueryImage) -> list[str]:
        return [index.names[i]
                for i in localize.coarse_candidates(query, index, settings.coarse_shortlist)]

    return Search(lambda query: localize.retrieve(query, localization_map, None,
                                                  settings.shortlist, matcher, None, index,
                                                  settings.coarse_shortlist),
                  min(settings.coarse_shortlist, len(localization_map.database)), False,
                  devices, shard_mb, first_stage=first_stage, index_mb=index.nbytes / 1e6)


def time_query(bench_query: BenchQuery, city: BenchMap, search: Search, recipe,
               shortlist_size: int) -> dict:
    """One query against the city: `search.retrieve` then `localize.solve_query`, each
    timed; the shortlist's recall and the pose's errors."""
    localization_map = city.localization_map
    query = bench_query.query
    first_stage_ms, coarse_names = 0.0, None
    if search.first_stage is not None:
        start = time.perf_counter()
        coarse_names = search.first_stage(query)
        first_stage_ms = 1000.0 * (time.perf_counter() - start)
    start = time.perf_counter()
    databases, scores = search.retrieve(query)
    retrieved = time.perf_counter()
    solution, _ = localize.solve_query(query, databases, scores, recipe)
    solved = time.perf_counter()
    retrieval_ms = 1000.0 * (retrieved - start)
    if search.extrapolated:
        retrieval_ms *= len(localization_map.database) / search.images_matched
    shortlist = [image.name for image in databases]
    result = {"query": query.name, "retrieval_ms": retrieval_ms,
              "first_stage_ms": first_stage_ms,
              "topk_matching_ms": retrieval_ms - first_stage_ms if coarse_names is not None
              else 0.0,
              "pose_ms": 1000.0 * (solved - retrieved),
              "images_matched": search.images_matched, "shortlist": shortlist,
              "localized": bool(solution.success), "inliers": int(solution.num_inliers or 0),
              "rotation_error_deg": None, "translation_error": None}
    if search.extrapolated:
        result.update(covisible=None, recall=None, first_stage_recall=None)
        return result
    names = [image.name for image in localization_map.database
             if image.name != query.map_name]
    covisible = covisible_images(bench_query.observed, names,
                                 [city.observed[name] for name in names],
                                 bench_query.overlap_range, shortlist_size)
    result["covisible"] = covisible
    result["recall"] = shortlist_recall(shortlist, covisible)
    result["first_stage_recall"] = (None if coarse_names is None
                                    else shortlist_recall(coarse_names, covisible))
    result["right"] = None
    result["reprojection_px"] = None
    if bench_query.truth_pixels is not None:
        result["reprojection_px"] = (metrics.mean_reprojection_error_px(
            bench_query.truth_pixels, bench_query.truth_xyz, query.K, solution.R, solution.t)
            if solution.success else float("inf"))
    if solution.success:
        result["rotation_error_deg"] = float(metrics.rotation_error_deg(bench_query.R,
                                                                        solution.R))
        result["translation_error"] = float(metrics.translation_error(bench_query.t,
                                                                      solution.t))
        if bench_query.tolerance is not None:
            centre_error = np.linalg.norm(bench_query.R.T @ bench_query.t
                                          - solution.R.T @ solution.t)
            result["right"] = bool(result["rotation_error_deg"] <= 5.0
                                   and centre_error <= bench_query.tolerance)
    elif bench_query.tolerance is not None:
        result["right"] = False
    return result


def _mean(values) -> Optional[float]:
    values = [value for value in values if value is not None]
    return float(statistics.fmean(values)) if values else None


def _median(values) -> Optional[float]:
    values = [value for value in values if value is not None]
    return float(statistics.median(values)) if values else None


def measure_map_size(settings: MapBenchSettings, model_spec: dict) -> dict:
    """One map size, in this process (the driver runs it in a subprocess).

    model_spec: bench's worker spec fields `checkpoint` or `config` and `seed`
    (`bench._load_model`)."""
    import os

    from a2gnn_jax import bench
    from a2gnn_jax.inference.recipe import get_recipe

    params, config = bench._load_model({**model_spec, "precision": "float32"})
    recipe = get_recipe(localize.DEFAULT_RECIPE, topk=settings.shortlist,
                        max_points=settings.max_points)
    start = time.perf_counter()
    if settings.real_scenes is not None:
        city = build_real_map(settings.real_scenes, settings.queries, recipe.max_points,
                              settings.seed)
    else:
        city = build_city(settings.map_size, settings.queries, settings.tile_images,
                          settings.seed, recipe.max_points, settings.queries_per_tile)
    map_build_s = time.perf_counter() - start
    if not city.queries:
        raise RuntimeError("map bench: no query in the map's first tiles")
    with tempfile.TemporaryDirectory(prefix="a2gnn-bench-maps-") as folder:
        args = argparse.Namespace(no_database_cache=False, map=pathlib.Path(folder) / "map",
                                  database_cache=pathlib.Path(folder) / "cache",
                                  batch_size=settings.batch_size)
        start = time.perf_counter()
        cache = localize.open_database_cache(args, params, config, city.localization_map)
        cache_build_s = time.perf_counter() - start
    matcher = localize.Matcher(params, config, recipe, settings.batch_size,
                               database_cache=cache)
    start = time.perf_counter()
    search = (coarse_search(city, matcher, settings) if settings.retrieval == "coarse"
              else exhaustive_search(city, matcher, settings))
    shard_build_s = time.perf_counter() - start
    warm_up(matcher, city.queries[0].query, city.localization_map.database)
    if settings.sharded:
        search.retrieve(city.queries[0].query)      # compiles the sharded programs
    build_peak_mb = _peak_rss_mb()      # the reset below also resets getrusage's mark
    peak_reset = _reset_peak_rss()
    rss_warm_mb = _rss_mb("VmRSS")
    per_query = [time_query(query, city, search, recipe, settings.shortlist)
                 for query in city.queries]
    retrieval = [entry["retrieval_ms"] for entry in per_query]
    pose = [entry["pose_ms"] for entry in per_query]
    rights = [entry["right"] for entry in per_query if entry.get("right") is not None]
    reprojection = [entry["reprojection_px"] for entry in per_query
                    if entry.get("reprojection_px") is not None]
    return {
        "map_size": len(city.localization_map.database),
        "source": settings.real_scenes or "synthetic",
        "retrieval": settings.retrieval,
        "shortlist_size": settings.shortlist,
        "coarse_shortlist": settings.coarse_shortlist if settings.retrieval == "coarse"
        else None,
        "ms_per_query": _median([r + p for r, p in zip(retrieval, pose)]),
        "retrieval_ms": _median(retrieval),
        "first_stage_ms": _median(entry["first_stage_ms"] for entry in per_query),
        "topk_matching_ms": _median(entry["topk_matching_ms"] for entry in per_query),
        "pose_ms": _median(pose),
        "ms_per_matched_image": _median([entry["retrieval_ms"] / search.images_matched
                                         for entry in per_query]),
        "shortlist_recall": _mean(entry["recall"] for entry in per_query),
        "first_stage_recall": _mean(entry.get("first_stage_recall") for entry in per_query),
        "right": sum(rights) if rights else None,
        "auc_5px": (float(metrics.reprojection_auc(reprojection, (5.0,))[0]) if reprojection
                    else None),
        "index_mb": search.index_mb,
        "covisible_per_query": _mean(None if entry["covisible"] is None
                                     else len(entry["covisible"]) for entry in per_query),
        "localized": sum(entry["localized"] for entry in per_query),
        "median_rotation_error_deg": _median(e["rotation_error_deg"] for e in per_query),
        "median_translation_error": _median(e["translation_error"] for e in per_query),
        "queries_timed": len(per_query),
        "extrapolated": search.extrapolated,
        "images_matched": search.images_matched,
        "sharded": settings.sharded,
        "devices": search.devices,
        "shard_build_s": shard_build_s if settings.sharded else None,
        "shard_mb_per_device": search.shard_mb_per_device,
        "peak_rss_mb": max(build_peak_mb, _peak_rss_mb()),
        "query_peak_rss_mb": _rss_mb("VmHWM") if peak_reset else None,
        "rss_warm_mb": rss_warm_mb,
        "cache_mb": cache.nbytes / 1e6,
        "cache_build_s": cache_build_s,
        "map_build_s": map_build_s,
        "points_per_image": float(np.mean([len(image.point_ids) for image in
                                           city.localization_map.database])),
        "batch_size": settings.batch_size,
        "checkpoint": model_spec.get("checkpoint"),
        "load_avg_1min": os.getloadavg()[0],
        "per_query": per_query,
    }


# ----------------------------------------------------------------------------- driver
def run_worker(settings: MapBenchSettings, model_spec: dict) -> dict:
    """`measure_map_size` in a fresh `python -m a2gnn_jax.bench_maps --worker` process."""
    spec = {"settings": dataclasses.asdict(settings), "model": model_spec}
    command = [sys.executable, "-m", "a2gnn_jax.bench_maps", "--worker", json.dumps(spec)]
    completed = subprocess.run(command, stdout=subprocess.PIPE, text=True)
    lines = [line for line in completed.stdout.splitlines() if line.startswith(RESULT_PREFIX)]
    if completed.returncode == cli.BAD_INPUT_EXIT:
        raise SystemExit(cli.BAD_INPUT_EXIT)
    if completed.returncode != 0 or not lines:
        raise RuntimeError(f"bench --map-sizes: the worker for D={settings.map_size} failed "
                           f"with exit code {completed.returncode} (its stderr is above)")
    return json.loads(lines[-1][len(RESULT_PREFIX):])


def format_result(result: dict) -> str:
    def figure(value, spec: str = ".3f") -> str:
        return "n/a" if value is None else format(value, spec)

    variant = (" (extrapolated)" if result["extrapolated"] else "") + (
        f" sharded over {result['devices']} device(s)" if result["sharded"] else "")
    if result["retrieval"] == "coarse":
        variant += (f" (first stage {figure(result['first_stage_ms'], '.1f')} ms, recall "
                    f"{figure(result['first_stage_recall'])} in its {result['coarse_shortlist']})")
    right = "" if result.get("right") is None else (
        f" ({result['right']} right, AUC@5px {result['auc_5px']:.1f})")
    return (f"map D={result['map_size']:>6} {result['retrieval']}{variant}: "
            f"{result['ms_per_query']:10.1f} ms/query (retrieval {result['retrieval_ms']:.1f}, "
            f"pose {result['pose_ms']:.1f}; {result['ms_per_matched_image']:.1f} ms per "
            f"matched image) recall {figure(result['shortlist_recall'])}  "
            f"localized {result['localized']}/{result['queries_timed']}{right}  "
            f"rss {result['peak_rss_mb']:.0f} MB (querying "
            f"{figure(result['query_peak_rss_mb'], '.0f')})  "
            f"cache {result['cache_mb']:.0f} MB  load {result['load_avg_1min']:.1f}")


def run_map_sizes(args: argparse.Namespace, model_spec: dict) -> int:
    """`bench --map-sizes`: one worker per map size, smallest first; `--json` gets
    {"map_results": [...]}; the last line is `bench: map_size=<largest> ms_per_query=<x>`."""
    results = []
    # A real-scene map's size is its scenes' (map_size is not read for it).
    sizes = [1] if args.real_scenes is not None else sorted(set(args.map_sizes))
    for map_size in sizes:
        settings = MapBenchSettings(map_size=map_size, queries=args.map_queries,
                                    shortlist=args.shortlist, retrieval=args.retrieval,
                                    coarse_shortlist=args.coarse_shortlist,
                                    max_matched=args.max_matched, seed=args.seed,
                                    batch_size=args.batch_size, sharded=args.sharded,
                                    real_scenes=None if args.real_scenes is None
                                    else str(args.real_scenes),
                                    queries_per_tile=args.queries_per_tile)
        results.append(run_worker(settings, model_spec))
        print(format_result(results[-1]), flush=True)
        if args.json is not None:      # after every size: a later failure keeps these
            args.json.write_text(json.dumps({"map_results": results}, indent=1))
    print(f"bench: map_size={results[-1]['map_size']} "
          f"ms_per_query={results[-1]['ms_per_query']:.1f}")
    return 0


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m a2gnn_jax.bench_maps",
                                     description="worker of `bench --map-sizes`")
    parser.add_argument("--worker", required=True, help="a JSON spec (run_worker)")
    args = parser.parse_args(argv)
    spec = json.loads(args.worker)
    result = measure_map_size(MapBenchSettings(**spec["settings"]), spec["model"])
    print(RESULT_PREFIX + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
