"""The benchmark's maps and their truth.

A synthetic city (`build_city`: tile after tile of generated plazas, each moved
`TILE_SPACING_M` from the others, its point ids offset by `POINT_ID_STRIDE`) or every real
scene of a folder at once (`build_real_map`), each a `BenchMap` with its held-out
`BenchQuery`s; and the co-visibility truth a shortlist is judged by (`covisible_images`,
`shortlist_recall`). The package doc (`a2gnn_jax.bench_maps`) describes both.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Optional, Sequence

import numpy as np

from a2gnn_jax import localize
from a2gnn_jax.data import colmap
from a2gnn_jax.data.samples import ground_truth_matches
from a2gnn_jax.data import synthetic
from a2gnn_jax.map.database import (DatabaseImage, LocalizationMap, colors_to_unit_range,
                                    database_image)
from a2gnn_jax.network import geometry

TILE_SPACING_M = 1000.0        # tiles lie this far apart (farther than any camera sees)
TILE_GRID_WIDTH = 20
POINT_ID_STRIDE = 10 ** 9      # tile i's point ids are offset by i x this
DEFAULT_TILE_IMAGES = 30       # images per synthetic tile (the training scenes' default)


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
                   seed: int = 0, map_size: Optional[int] = None) -> BenchMap:
    """One map of every real scene under `root` (`<scene>/sparse[/0]` + `<scene>/images`,
    prepared in memory as `localize` prepares a COLMAP map), and queries that are map
    images left out of their own search (`QueryImage.map_name`: leave-one-out), the
    first `queries_per_scene` of each scene's images evenly spread over its names.

    Names are `<scene>/<image>`, point ids offset per scene (no two scenes share a
    point); each scene keeps its own world frame (a pose is judged in its scene's).

    `map_size` (None: the scenes once) replicates the map to that many database images:
    after the scenes come look-alike copies of them, scene after scene, copy after copy
    (`_copy_of_scene`: moved elsewhere, points jittered, seen under other light), the
    last one cut at `map_size`. Copy c of scene s is named `copyCCC/<scene>/<image>`, its
    point ids its own; the queries stay the real scenes' (copy 0), so a copy's images
    are never co-visible with a query and a pose found on a copy is wrong."""
    root = pathlib.Path(root)
    scene_dirs = [d for d in sorted(root.iterdir()) if d.is_dir() and _scene_model(d)]
    if not scene_dirs:
        raise ValueError(f"map bench: --real-scenes {root}: no scene folder with a COLMAP "
                         f"model (sparse/0 or sparse) in it")
    colmap.quiet_pycolmap()
    rng = np.random.default_rng(seed)
    database, observed, queries, scenes = [], {}, [], []
    for index, scene_dir in enumerate(scene_dirs):
        scene, _ = colmap.build_scene(_scene_model(scene_dir), scene_dir / "images",
                                      scene_dir.name, colmap.PrepareOptions())
        colmap.tie_database_points(scene)
        scenes.append(scene)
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
    name = f"{len(scene_dirs)} real scenes of {root}"
    if map_size is not None:
        if map_size < len(database):
            raise ValueError(f"map bench: --real-scenes {root} with --map-sizes {map_size}: "
                             f"the scenes alone hold {len(database)} database images; a "
                             f"replicated map holds at least as many")
        copy = 0
        while len(database) < map_size:
            copy += 1
            for index, scene in enumerate(scenes):
                if len(database) >= map_size:
                    break
                offset = (copy * len(scenes) + index) * POINT_ID_STRIDE
                for image, record_observed in _copy_of_scene(
                        scene, np.random.SeedSequence([seed, copy, index]), max_points):
                    if len(database) >= map_size:
                        break
                    database.append(dataclasses.replace(
                        image, image_id=f"copy{copy}:{index}:{image.image_id}",
                        name=f"copy{copy:03d}/{scene.name}/{image.name}",
                        point_ids=image.point_ids + offset))
                    observed[database[-1].name] = record_observed + offset
        name += f", replicated to {map_size} images"
    database.sort(key=lambda image: image.name)
    localization_map = LocalizationMap(name=name, database=database, cameras={},
                                       detection=colmap.PrepareOptions())
    return BenchMap(localization_map, observed, queries)


# A copy's look: each colour channel times a gain of log-normal spread COPY_GAIN_SIGMA,
# each point's colour plus noise of COPY_COLOR_NOISE (of 255), each point moved by noise
# of COPY_POINT_JITTER x the scene's size (the spread of its camera centres).
COPY_GAIN_SIGMA = 0.15
COPY_COLOR_NOISE = 8.0
COPY_POINT_JITTER = 0.002


def _copy_of_scene(scene, sequence: np.random.SeedSequence, max_points: int
                   ) -> list[tuple[DatabaseImage, np.ndarray]]:
    """A look-alike of a real scene: (database image, (o,) observed point ids) per usable
    image, in name order, ids not yet offset.

    The scene's points are jittered (`COPY_POINT_JITTER`) and recoloured (a gain per
    channel, noise per point: `COPY_GAIN_SIGMA`, `COPY_COLOR_NOISE`), each image's tied
    points drawn again (`database_image`: bearing vectors of the jittered points in its
    true camera), then the whole copy moved by a random rotation and a translation of a
    few scene sizes: its cameras' poses move with it, so their bearing vectors stay.
    """
    rng = np.random.default_rng(sequence)
    records = sorted(scene.images.values(), key=lambda record: record.name)
    centres = np.stack([-record.R.T @ record.t for record in records])
    size = float(np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1)))
    size = size if size > 0 else 1.0
    xyz = scene.point_xyz + rng.normal(0.0, COPY_POINT_JITTER * size, scene.point_xyz.shape)
    rgb = (np.asarray(scene.point_rgb, np.float64)
           * np.exp(rng.normal(0.0, COPY_GAIN_SIGMA, 3))
           + rng.normal(0.0, COPY_COLOR_NOISE, scene.point_rgb.shape))
    look_alike = dataclasses.replace(scene, point_xyz=xyz, point_rgb=np.clip(rgb, 0, 255))
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation *= np.sign(np.linalg.det(rotation))            # a rotation, not a reflection
    shift = rng.normal(size=3)
    shift *= 5 * size / np.linalg.norm(shift)
    copies = []
    for record in records:
        image = database_image(look_alike, record.image_id, max_points, rng)
        if isinstance(image, str):
            continue
        moved = (image.xyz.astype(np.float64) @ rotation.T + shift).astype(np.float32)
        copies.append((dataclasses.replace(image, xyz=moved),
                       np.asarray(record.observed_point_ids, np.int64)))
    return copies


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
