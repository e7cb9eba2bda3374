"""The database side of a map: the images a query is matched against, with their tied
3D points, read from a map file (`map.npz`), a COLMAP model and its photos (prepared in
memory as `prepare colmap` would) or a prepared dataset (datasets.yml + data_processed).

`LocalizationMap` holds the usable `DatabaseImage`s (each map image's tied points as
bearing vectors in its own camera, their world coordinates and colours, as the
evaluation's per-image samples), the map's cameras (for queries that are map images),
how its keypoints were detected, and the images left out with the reason.
"""
from __future__ import annotations

import dataclasses
import pathlib
import sys
from typing import Callable, Iterable, Optional, Sequence

import numpy as np
import pycolmap
import yaml

from a2gnn_jax.network import geometry
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.data import colmap
from a2gnn_jax.data import gomatch_format
from a2gnn_jax.data.records import Scene
from a2gnn_jax.data.samples import EVAL_NPTS
from a2gnn_jax.map import mapfile

MIN_POINTS = model_lib.MIN_POINTS_PER_SIDE   # a database image needs as many as the network
# The detection recipe of the released GoMatch / DGC-GNN files (no record beside them).
RELEASED_DETECTION = dict(features="sift", max_keypoints=1024, pixel_convention="opencv",
                          undistort=False)


@dataclasses.dataclass
class DatabaseImage:
    """One database image's side of a match: its tied 3D points (n of them).

    Attributes:
      image_id, name: the image in the map.
      point_ids: (n,) int64 map point ids, in the image's keypoint order.
      pts3d: (n, 2) float32 bearing vectors in this image's camera.
      xyz: (n, 3) float32 world coordinates.
      color3d: (n, 3) float32 colours in [-1, 1].
    """

    image_id: int | str
    name: str
    point_ids: np.ndarray
    pts3d: np.ndarray
    xyz: np.ndarray
    color3d: np.ndarray


@dataclasses.dataclass
class LocalizationMap:
    """What localisation needs of a map.

    Attributes:
      name: for messages (the model or dataset path).
      database: usable database images, sorted by name.
      cameras: image name -> camera (pinhole K, and the distortion model where the map has
        one) of every image of the map, for queries that are map images.
      detection: how the map's keypoints were detected.
      image_root: the folder the map's image names are relative to, when known.
      left_out: database image name -> why it is not usable.
      poses: image name -> (R (3, 3), t (3,)) world-to-camera pose of every map image
        (for pictures of the map; never used to localise).
    """

    name: str
    database: list[DatabaseImage]
    cameras: dict[str, pycolmap.Camera]
    detection: colmap.PrepareOptions
    image_root: Optional[pathlib.Path] = None
    left_out: dict[str, str] = dataclasses.field(default_factory=dict)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self._by_name = {image.name: image for image in self.database}

    def find_name(self, name: str, names: Iterable[str]) -> Optional[str]:
        """`name` if it is in `names`, else the one entry with the same file name."""
        names = set(names)
        if name in names:
            return name
        base = pathlib.PurePosixPath(name).name
        candidates = [candidate for candidate in names
                      if pathlib.PurePosixPath(candidate).name == base]
        return candidates[0] if len(candidates) == 1 else None

    def find_camera_name(self, name: str) -> Optional[str]:
        return self.find_name(name, self.cameras)

    def find_database(self, name: str) -> Optional[DatabaseImage]:
        found = self.find_name(name, self._by_name)
        return None if found is None else self._by_name[found]


def colors_to_unit_range(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> float32 in [-1, 1], the network's colour inputs."""
    return ((np.asarray(rgb) / 255) * 2 - 1).astype(np.float32)


def database_image(scene: Scene, image_id, max_points: int, rng: np.random.Generator
                   ) -> DatabaseImage | str:
    """The database side of one map image, or the reason it is not usable.

    As the evaluation's per-image samples: the image's tied points in their tied order,
    bearing vectors in this image's camera; more than `max_points` are subsampled at random
    (kept in order), fewer than the network's minimum make the image unusable.
    """
    record = scene.images[image_id]
    if record.point_ids is None or len(record.point_ids) == 0:
        return "no 3D point tied to its keypoints"
    point_ids = np.asarray(record.point_ids, np.int64)
    if len(point_ids) < MIN_POINTS:
        return f"{len(point_ids)} tied 3D points, fewer than {MIN_POINTS}"
    if len(point_ids) > max_points:
        point_ids = point_ids[np.sort(rng.choice(len(point_ids), max_points, replace=False))]
    rows = scene.point_rows(point_ids)
    xyz = scene.point_xyz[rows]
    return DatabaseImage(
        image_id=image_id, name=record.name, point_ids=point_ids,
        pts3d=geometry.bearing_vectors_of_world_points(xyz, record.R, record.t)[0].astype(
            np.float32),
        xyz=xyz.astype(np.float32), color3d=colors_to_unit_range(scene.point_rgb[rows]))


def _database_of_scene(scene: Scene, max_points: int, seed: int
                       ) -> tuple[list[DatabaseImage], dict[str, str]]:
    rng = np.random.default_rng(seed)
    database, left_out = [], {}
    for image_id, record in sorted(scene.images.items(), key=lambda item: item[1].name):
        image = database_image(scene, image_id, max_points, rng)
        if isinstance(image, str):
            left_out[record.name] = image
        else:
            database.append(image)
    return database, left_out


def resolve_detection(recorded: dict, overrides: dict, where: str) -> colmap.PrepareOptions:
    """The map's detection settings with the user's explicit choices on top.

    A choice that differs from what the map was made with is honoured with a warning: the
    query's keypoints then differ from the database's in kind.
    """
    fields = dict(recorded)
    for field, value in overrides.items():
        if value is None:
            continue
        if field in fields and fields[field] != value:
            print(f"warning: {where} was prepared with {field}={fields[field]!r}; using "
                  f"{field}={value!r} for the queries as asked", file=sys.stderr)
        fields[field] = value
    return colmap.PrepareOptions(**fields)


def is_colmap_model(path: pathlib.Path) -> bool:
    return path.is_dir() and all(
        any((path / f"{stem}{suffix}").is_file() for suffix in (".bin", ".txt"))
        for stem in ("cameras", "images", "points3D"))


def find_model_images(model_dir: pathlib.Path) -> pathlib.Path:
    """The `images` folder of a COLMAP project: in the model folder or up to two above it
    (`<project>/sparse/0` -> `<project>/images`)."""
    model_dir = model_dir.resolve()
    for folder in (model_dir, model_dir.parent, model_dir.parent.parent):
        if (folder / "images").is_dir():
            return folder / "images"
    raise FileNotFoundError(f"{model_dir}: no 'images' folder in it or up to two folders "
                            f"above it; give the map's images with --map-images DIR")


def load_colmap_map(model_dir: str | pathlib.Path, image_dir: str | pathlib.Path,
                    detection: colmap.PrepareOptions, max_points: int = EVAL_NPTS[1],
                    seed: int = 0, progress: Optional[Callable[[Iterable], Iterable]] = None
                    ) -> LocalizationMap:
    """A map from a COLMAP model and its images, prepared in memory as `prepare colmap`.

    Every registered image whose file can be read is a database image; keypoints are
    detected with `detection` and the model's points tied to them as the dataset reader
    does (`colmap.tie_database_points`).
    """
    model_dir, image_dir = pathlib.Path(model_dir), pathlib.Path(image_dir)
    options = dataclasses.replace(detection, query_names=(), pairs=None)
    scene, report = colmap.build_scene(model_dir, image_dir, "map", options, progress)
    colmap.tie_database_points(scene)
    database, left_out = _database_of_scene(scene, max_points, seed)
    left_out.update({name: "image file missing or unreadable"
                     for name in report.missing_images})
    left_out.update(report.broken_images)
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    cameras = {image.name: reconstruction.cameras[image.camera_id]
               for image in reconstruction.images.values() if image.has_pose}
    return LocalizationMap(name=str(model_dir), database=database, cameras=cameras,
                           detection=detection, image_root=image_dir, left_out=left_out,
                           poses=scene_poses(scene))


def scene_poses(scene: Scene) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Image name -> (R, t) of every image of a scene."""
    return {record.name: (record.R, record.t) for record in scene.images.values()}


def load_map_file(path: str | pathlib.Path, detection_overrides: dict,
                  image_root: Optional[pathlib.Path] = None, max_points: int = EVAL_NPTS[1],
                  seed: int = 0) -> LocalizationMap:
    """A map from a descriptor-free map file (`map.npz`, or the folder holding it).

    The file's tied points are the database images' points, as `load_colmap_map` would tie
    them from the model and its images; queries are detected as the file records.
    `image_root`: the map's photo folder, when known (names queries that lie in it).
    """
    path = mapfile.resolve_path(path)
    map_file = mapfile.read(path)
    scene = mapfile.to_scene(map_file)
    detection = resolve_detection(map_file.detection, detection_overrides, f"map file {path}")
    database, left_out = _database_of_scene(scene, max_points, seed)
    cameras = {name: map_file.camera(index) for index, name in enumerate(map_file.image_names)}
    return LocalizationMap(name=str(path), database=database, cameras=cameras,
                           detection=detection, image_root=image_root, left_out=left_out,
                           poses=scene_poses(scene))


def _only(choices: Sequence[str], what: str, flag: str, where: str) -> str:
    if len(choices) != 1:
        raise ValueError(f"{where}: {len(choices)} {what}s ({', '.join(choices)}); choose one "
                         f"with {flag}")
    return choices[0]


def pinhole_camera(K: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    """A PINHOLE camera with intrinsics K (fx, fy, cx, cy)."""
    return pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                           params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def load_dataset_map(dataset_root: str | pathlib.Path, detection_overrides: dict,
                     dataset: Optional[str] = None, split: Optional[str] = None,
                     scene_name: Optional[str] = None, max_points: int = EVAL_NPTS[1],
                     seed: int = 0) -> LocalizationMap:
    """A map from one scene of a prepared dataset (datasets.yml + data_processed).

    `dataset`, `split` and `scene_name` may be left out where the file has only one.
    Queries that are images of the scene get its K (the dataset keeps no distortion model).
    """
    dataset_root = pathlib.Path(dataset_root)
    yml_path = dataset_root / "datasets.yml"
    try:
        entries = yaml.safe_load(yml_path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"{yml_path}: cannot read the dataset list ({error})") from error
    if not isinstance(entries, dict) or not entries:
        raise ValueError(f"{yml_path}: expected a mapping of dataset entries, got {entries!r}")
    dataset = dataset or _only(sorted(entries), "dataset", "--dataset", str(yml_path))
    config = gomatch_format.read_dataset_config(yml_path, dataset)
    split = split or _only(sorted(config.splits), "split", "--split", f"{yml_path} {dataset}")
    if split not in config.splits:
        raise ValueError(f"{yml_path}: dataset {dataset!r} has no split {split!r}; splits: "
                         f"{sorted(config.splits)}")
    scene_name = scene_name or _only(list(config.splits[split]), "scene", "--scene",
                                     f"{yml_path} {dataset}/{split}")
    if scene_name not in config.splits[split]:
        raise ValueError(f"{yml_path}: split {split!r} of dataset {dataset!r} has no scene "
                         f"{scene_name!r}; scenes: {list(config.splits[split])}")
    one_scene = dataclasses.replace(config, splits={split: (scene_name,)})
    skipped = gomatch_format.SkipCounter()
    scenes = gomatch_format.load_scenes(dataset_root, one_scene, split, on_bad="skip",
                                        skipped=skipped)
    if not scenes:
        raise ValueError(f"{yml_path}: scene {scene_name!r} could not be read: {skipped}")
    scene = scenes[0]
    keypoint_file = (dataset_root / config.data_processed_dir / "desc_cache"
                     / gomatch_format.KEYPOINT_DIRS["SIFT1024"] / f"{scene_name}.npy")
    recorded = colmap.read_detection_options(keypoint_file) or RELEASED_DETECTION
    detection = resolve_detection(recorded, detection_overrides,
                                  f"dataset {dataset!r} scene {scene_name!r}")
    database, left_out = _database_of_scene(scene, max_points, seed)
    cameras = {record.name: pinhole_camera(record.K, record.width, record.height)
               for record in scene.images.values()}
    return LocalizationMap(name=f"{dataset_root} ({dataset}/{split}/{scene_name})",
                           database=database, cameras=cameras, detection=detection,
                           image_root=dataset_root / config.data_dir, left_out=left_out,
                           poses=scene_poses(scene))
