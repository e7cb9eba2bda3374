"""The scenes a run evaluates and the samples of one query.

`Dataset`: scenes to evaluate, from `load_released_dataset` (the released GoMatch format:
a folder's `datasets.yml` and its data), `demo_dataset` (the real scene shipped with the
package, `a2gnn_jax/demo/`, written by `write_demo_file`) or `synthetic_dataset` (the
built-in synthetic benchmark). `QueryItem`: the samples of one query (built by `run.iter_queries`) and their
descriptors, looked up here for the SIFT baseline (`_sample_descriptors`: a 3D point's
descriptor is the one of the database keypoint it is tied to).
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import pathlib
from typing import Optional

import numpy as np
import yaml

from a2gnn_jax.data import gomatch_format
from a2gnn_jax.data.records import BadSampleError, ImageRecord, Sample, Scene


# ----------------------------------------------------------------------------- datasets
@dataclasses.dataclass
class Dataset:
    """Scenes to evaluate; `has_descriptors` when every image carries descriptors."""

    name: str
    scenes: list[Scene]
    has_descriptors: bool = False

    @property
    def num_queries(self) -> int:
        return sum(len(scene.query_ids) for scene in self.scenes)


def load_released_dataset(folder, split: str = "test", entry: Optional[str] = None) -> Dataset:
    """A dataset in the released GoMatch format: `folder/datasets.yml`, its data root `folder`.

    Args:
      folder: directory holding `datasets.yml` (and the `data_processed_dir` it names).
      split: split whose scenes are read.
      entry: the datasets.yml entry; may be omitted when the file has one entry.
    Descriptors are read when the keypoint files have them (the SIFT baseline needs them).
    """
    folder = pathlib.Path(folder)
    yml = folder / "datasets.yml"
    if not yml.is_file():
        raise BadSampleError(f"{folder}: no datasets.yml (expected a folder in the released "
                             "GoMatch format, or 'synthetic')")
    if entry is None:
        entries = yaml.safe_load(yml.read_text()) or {}
        if not isinstance(entries, dict) or len(entries) != 1:
            raise BadSampleError(f"{yml}: holds entries {sorted(entries) if isinstance(entries, dict) else entries!r}; "
                                 "name one with --dataset-entry")
        entry = next(iter(entries))
    config = gomatch_format.read_dataset_config(yml, entry)
    try:
        scenes = gomatch_format.load_scenes(folder, config, split, load_descriptors=True)
        has_descriptors = True
    except BadSampleError as err:
        if "'descs'" not in str(err):
            raise
        scenes = gomatch_format.load_scenes(folder, config, split)
        has_descriptors = False
    if not any(scene.query_ids for scene in scenes):
        raise BadSampleError(
            f"{folder / config.data_processed_dir / config.data_file}: dataset {entry!r} split "
            f"{split!r} has no queries (field qids of scene(s) "
            f"{[scene.name for scene in scenes]} is empty): nothing to evaluate")
    return Dataset(name=f"{folder.name}:{entry}/{split}", scenes=scenes,
                   has_descriptors=has_descriptors)


def synthetic_dataset(num_queries: int = 6, seed: int = 0, **config_overrides) -> Dataset:
    """The built-in synthetic benchmark: scenes of `data.synthetic`, `num_queries` queries.

    Scenes are drawn with seeds derived from `seed` until there are enough queries; the
    last scene keeps only the queries needed. `config_overrides` go to `SyntheticConfig`
    (defaults here: 20 images and at most 4 queries per scene).
    """
    from a2gnn_jax.data.synthetic import SyntheticConfig, make_scene
    if num_queries < 1:
        raise ValueError(f"synthetic_dataset: num_queries={num_queries}: expected >= 1")
    options = dict(num_images=20, max_queries=4)
    options.update(config_overrides)
    config = SyntheticConfig(**options)
    scenes, total = [], 0
    for index in range(100):
        scene_seed = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
        scene = make_scene(config, scene_seed)
        if not scene.query_ids:
            continue
        scene.name = f"synthetic_{seed}_{index}"
        scene.query_ids = scene.query_ids[:num_queries - total]
        scenes.append(scene)
        total += len(scene.query_ids)
        if total == num_queries:
            return Dataset(name=f"synthetic(seed={seed}, queries={num_queries})", scenes=scenes)
    raise RuntimeError(f"synthetic_dataset: only {total} queries in 100 scenes; relax the config")


# ----------------------------------------------------------------------------- demo scene
# The real scene shipped with the package (`a2gnn_jax/demo/README.md` gives its source,
# licence and the commands that made it): a real benchmark that needs no download.
DEMO_PACKAGE = "a2gnn_jax"
DEMO_FILE = "demo/cyprus_arch.npz"
DEMO_FORMAT_VERSION = 1
_DEMO_FIELDS = (
    "format_version", "scene", "query_ids", "image_ids", "names", "K", "R", "t", "size",
    "keypoint_offsets", "keypoints", "colors", "descriptors",
    "has_points", "tied_offsets", "tied_point_ids", "tied_keypoint_index",
    "has_observed", "observed_offsets", "observed_point_ids",
    "has_topk", "topk_offsets", "topk",
    "point_ids", "point_xyz", "point_rgb")


def demo_path():
    """The shipped demo file (package data; an `importlib.resources` Traversable, a
    `pathlib.Path` for a package installed as files)."""
    return importlib.resources.files(DEMO_PACKAGE).joinpath(DEMO_FILE)


def _offsets(arrays) -> np.ndarray:
    return np.concatenate([[0], np.cumsum([len(array) for array in arrays])]).astype(np.int64)


def _concatenated(arrays, dtype, width: Optional[int] = None) -> np.ndarray:
    arrays = [np.asarray(array, dtype) for array in arrays]
    if arrays:
        return np.concatenate(arrays)
    return np.zeros((0,) if width is None else (0, width), dtype)


def write_demo_file(dataset: Dataset, path, *, overwrite: bool = False) -> pathlib.Path:
    """Writes the one scene of `dataset` (as `load_released_dataset` read it) to a
    compressed `.npz` that `demo_dataset` reads back unchanged.

    Only the queries and the images of their `topk` are kept, and the 3D points those
    images observe. Descriptors are kept when the dataset has them, as uint8 where that
    is lossless (OpenCV's SIFT descriptors are integers 0..255), else float32. Image ids
    must be integers (COLMAP ids). Refuses an existing `path` unless `overwrite`.
    """
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"write_demo_file: path {path}: expected a .npz file name")
    if path.exists() and not overwrite:
        raise FileExistsError(f"write_demo_file: {path} exists; pass overwrite=True to "
                              "replace it")
    if len(dataset.scenes) != 1:
        raise ValueError(f"write_demo_file: dataset {dataset.name} has "
                         f"{len(dataset.scenes)} scenes; expected one")
    scene = dataset.scenes[0]
    if not scene.query_ids:
        raise ValueError(f"write_demo_file: scene {scene.name} has no queries")
    kept = list(scene.query_ids)
    for query_id in scene.query_ids:
        for image_id in np.asarray(scene.images[query_id].topk).tolist():
            if image_id not in kept:
                kept.append(image_id)
    bad_ids = [image_id for image_id in kept if not isinstance(image_id, (int, np.integer))]
    if bad_ids:
        raise ValueError(f"write_demo_file: scene {scene.name}: image ids must be integers "
                         f"(COLMAP ids), got {bad_ids[:3]!r}")
    kept = sorted(int(image_id) for image_id in kept)
    records = [scene.images[image_id] for image_id in kept]

    descriptors = None
    if dataset.has_descriptors:
        if any(record.descriptors is None for record in records):
            raise ValueError(f"write_demo_file: dataset {dataset.name} claims descriptors, "
                             f"but an image of scene {scene.name} has none")
        descriptors = _concatenated([record.descriptors for record in records], np.float32,
                                    width=records[0].descriptors.shape[1])
        as_bytes = np.clip(np.round(descriptors), 0, 255).astype(np.uint8)
        if np.array_equal(as_bytes.astype(np.float32), descriptors):
            descriptors = as_bytes
    empty = np.zeros(0, np.int64)
    tied_ids = [empty if record.point_ids is None else record.point_ids for record in records]
    tied_rows = [empty if record.point_keypoint_index is None else record.point_keypoint_index
                 for record in records]
    observed = [empty if record.observed_point_ids is None else record.observed_point_ids
                for record in records]
    topks = [empty if record.topk is None else np.asarray(record.topk, np.int64)
             for record in records]
    referenced = np.unique(np.concatenate(tied_ids + observed)).astype(np.int64)
    point_mask = np.isin(np.asarray(scene.point_ids, np.int64), referenced)

    fields = dict(
        format_version=np.int64(DEMO_FORMAT_VERSION),
        scene=np.str_(scene.name),
        query_ids=np.asarray(scene.query_ids, np.int64),
        image_ids=np.asarray(kept, np.int64),
        names=np.asarray([record.name for record in records], dtype=str),
        K=np.stack([np.asarray(record.K, np.float64) for record in records]),
        R=np.stack([np.asarray(record.R, np.float64) for record in records]),
        t=np.stack([np.asarray(record.t, np.float64).reshape(3) for record in records]),
        size=np.asarray([(record.width, record.height) for record in records], np.int64),
        keypoint_offsets=_offsets([record.keypoints for record in records]),
        keypoints=_concatenated([record.keypoints for record in records], np.float64, 2),
        colors=_concatenated([record.colors for record in records], np.uint8, 3),
        descriptors=(np.zeros((0, 0), np.uint8) if descriptors is None else descriptors),
        has_points=np.asarray([record.point_ids is not None for record in records]),
        tied_offsets=_offsets(tied_ids),
        tied_point_ids=_concatenated(tied_ids, np.int64),
        tied_keypoint_index=_concatenated(tied_rows, np.int64),
        has_observed=np.asarray([record.observed_point_ids is not None for record in records]),
        observed_offsets=_offsets(observed),
        observed_point_ids=_concatenated(observed, np.int64),
        has_topk=np.asarray([record.topk is not None for record in records]),
        topk_offsets=_offsets(topks),
        topk=_concatenated(topks, np.int64),
        point_ids=np.asarray(scene.point_ids, np.int64)[point_mask],
        point_xyz=np.asarray(scene.point_xyz, np.float64)[point_mask],
        point_rgb=np.asarray(scene.point_rgb)[point_mask])
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as handle:
        np.savez_compressed(handle, **fields)
    # Read back before it replaces anything: the reader must return the scene unchanged.
    try:
        _check_same_scene(scene, demo_dataset(partial).scenes[0], kept, point_mask,
                          dataset.has_descriptors)
    except BaseException:
        partial.unlink()
        raise
    partial.replace(path)
    return path


def _check_same_scene(scene: Scene, copy: Scene, kept, point_mask, descriptors: bool) -> None:
    """Raises AssertionError naming the first field where `copy` differs from `scene`."""
    def same(a, b) -> bool:
        if a is None or b is None:
            return a is None and b is None
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)

    for field in ("point_ids", "point_xyz", "point_rgb"):
        if not same(getattr(scene, field)[point_mask], getattr(copy, field)):
            raise AssertionError(f"write_demo_file: scene {scene.name}: field {field} "
                                 "reads back changed")
    if list(copy.query_ids) != list(scene.query_ids) or sorted(copy.images) != kept:
        raise AssertionError(f"write_demo_file: scene {scene.name}: queries or images read "
                             "back changed")
    for image_id in kept:
        record, again = scene.images[image_id], copy.images[image_id]
        for field in dataclasses.fields(ImageRecord):
            if field.name == "descriptors" and not descriptors:
                continue
            a, b = getattr(record, field.name), getattr(again, field.name)
            if not (same(a, b) if isinstance(a, np.ndarray) or a is None else a == b):
                raise AssertionError(f"write_demo_file: scene {scene.name} image {image_id}: "
                                     f"field {field.name} reads back changed")


def _demo_fields(source, where: str) -> dict:
    """The arrays of a demo file, every field present, the format version checked."""
    try:
        with (open(source, "rb") if isinstance(source, (str, pathlib.Path)) else
              source.open("rb")) as handle:
            with np.load(handle, allow_pickle=False) as archive:
                fields = {key: archive[key] for key in archive.files}
    except (OSError, ValueError, EOFError) as err:
        raise BadSampleError(f"{where}: cannot read the demo scene: {err}") from err
    missing = [key for key in _DEMO_FIELDS if key not in fields]
    if missing:
        raise BadSampleError(f"{where}: missing field(s) {missing} (not a file of "
                             "write_demo_file)")
    if int(fields["format_version"]) != DEMO_FORMAT_VERSION:
        raise BadSampleError(f"{where}: field format_version is "
                             f"{fields['format_version'].item()!r}, expected "
                             f"{DEMO_FORMAT_VERSION}")
    count = len(fields["image_ids"])
    for key, total in (("keypoint_offsets", "keypoints"), ("tied_offsets", "tied_point_ids"),
                       ("observed_offsets", "observed_point_ids"), ("topk_offsets", "topk")):
        offsets = fields[key]
        if (offsets.shape != (count + 1,) or offsets[0] != 0 or np.any(np.diff(offsets) < 0)
                or offsets[-1] != len(fields[total])):
            raise BadSampleError(f"{where}: field {key} does not partition field {total} "
                                 f"({len(fields[total])} rows) over {count} images")
    return fields


def demo_dataset(path=None) -> Dataset:
    """The real scene shipped with the package: cyprus_arch (`a2gnn_jax/demo/README.md`),
    10 queries against 10 database images with their SIFT keypoints, descriptors and
    COLMAP 3D points; no image of it is in the shipped weights' training or validation.

    Args:
      path: a file written by `write_demo_file` (default: the shipped one, `demo_path()`).
    Returns the `Dataset` `load_released_dataset` gives for the prepared scene (with
    descriptors, so the SIFT baseline runs too).
    """
    source = demo_path() if path is None else pathlib.Path(path)
    where = str(source)
    fields = _demo_fields(source, where)
    image_ids = fields["image_ids"].tolist()
    has_descriptors = len(fields["descriptors"]) > 0

    def part(key: str, offsets: str, index: int) -> np.ndarray:
        start, stop = fields[offsets][index], fields[offsets][index + 1]
        return fields[key][start:stop]

    images = {}
    for index, image_id in enumerate(image_ids):
        descriptors = (part("descriptors", "keypoint_offsets", index).astype(np.float32)
                       if has_descriptors else None)
        images[image_id] = ImageRecord(
            image_id=image_id, name=str(fields["names"][index]),
            K=fields["K"][index].copy(), R=fields["R"][index].copy(),
            t=fields["t"][index].copy(),
            width=int(fields["size"][index, 0]), height=int(fields["size"][index, 1]),
            keypoints=part("keypoints", "keypoint_offsets", index).copy(),
            colors=part("colors", "keypoint_offsets", index).copy(),
            point_ids=(part("tied_point_ids", "tied_offsets", index).copy()
                       if fields["has_points"][index] else None),
            point_keypoint_index=(part("tied_keypoint_index", "tied_offsets", index).copy()
                                  if fields["has_points"][index] else None),
            topk=(part("topk", "topk_offsets", index).copy()
                  if fields["has_topk"][index] else None),
            descriptors=descriptors,
            observed_point_ids=(part("observed_point_ids", "observed_offsets", index).copy()
                                if fields["has_observed"][index] else None))
    query_ids = fields["query_ids"].tolist()
    unknown = [query_id for query_id in query_ids if query_id not in images]
    unknown += [int(image_id) for query_id in query_ids if query_id in images
                for image_id in images[query_id].topk if int(image_id) not in images]
    if unknown:
        raise BadSampleError(f"{where}: fields query_ids / topk name image id(s) "
                             f"{unknown[:5]} that are not in field image_ids")
    scene = Scene(name=str(fields["scene"]), point_ids=fields["point_ids"],
                  point_xyz=fields["point_xyz"], point_rgb=fields["point_rgb"],
                  images=images, query_ids=query_ids)
    return Dataset(name=f"demo:{scene.name}", scenes=[scene], has_descriptors=has_descriptors)


# ----------------------------------------------------------------------------- queries
@dataclasses.dataclass
class QueryItem:
    """The samples of one query (k for merge "after" / "mutual", one for "before") and their
    descriptors.

    `desc2d[i]` (M_i, D) / `desc3d[i]` (N_i, D) belong to `samples[i]` (None without
    descriptors). `error` holds why no sample could be built (then `samples` is empty).
    """

    scene: str
    name: str
    samples: list[Sample]
    desc2d: Optional[list[np.ndarray]] = None
    desc3d: Optional[list[np.ndarray]] = None
    error: str = ""


def _keypoint_rows(keypoints: np.ndarray, pixels: np.ndarray, where: str) -> np.ndarray:
    """Row of each sample pixel (float32 copy of a keypoint) among the image's keypoints."""
    lookup = {tuple(row): index for index, row in
              reversed(list(enumerate(np.asarray(keypoints, np.float32).tolist())))}
    try:
        return np.array([lookup[tuple(row)] for row in np.asarray(pixels, np.float32).tolist()],
                        dtype=np.int64)
    except KeyError as err:
        raise BadSampleError(f"{where}: sample keypoint {err} is not a keypoint of the image") from err


def _sample_descriptors(scene: Scene, query_id, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """(M, D) query descriptors and (N, D) 3D descriptors of a sample.

    A 3D point's descriptor is the one of the database keypoint it is tied to, in the
    database image it came from (`db_index` into the query's topk).
    """
    query = scene.images[query_id]
    where = f"scene {scene.name} query {query.name}"
    if query.descriptors is None:
        raise BadSampleError(f"{where}: no descriptors")
    desc2d = query.descriptors[_keypoint_rows(query.keypoints, sample.pts2d_pix, where)]
    desc3d = np.zeros((sample.num_3d, query.descriptors.shape[1]), np.float32)
    for position in np.unique(sample.db_index):
        database = scene.images[int(query.topk[position])]
        if database.descriptors is None:
            raise BadSampleError(f"{where}: database image {database.name} has no descriptors")
        rows = np.flatnonzero(sample.db_index == position)
        order = np.argsort(database.point_ids)
        at = np.searchsorted(database.point_ids, sample.point_ids[rows], sorter=order)
        keypoint = database.point_keypoint_index[order[at]]
        desc3d[rows] = database.descriptors[keypoint]
    return desc2d.astype(np.float32), desc3d
