"""The scenes a run evaluates and the samples of one query.

`Dataset`: scenes to evaluate, from `load_released_dataset` (the released GoMatch format:
a folder's `datasets.yml` and its data) or `synthetic_dataset` (the built-in synthetic
benchmark). `QueryItem`: the samples of one query (built by `run.iter_queries`) and their
descriptors, looked up here for the SIFT baseline (`_sample_descriptors`: a 3D point's
descriptor is the one of the database keypoint it is tied to).
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Optional

import numpy as np
import yaml

from a2gnn_jax.data import gomatch_format
from a2gnn_jax.data.records import BadSampleError, Sample, Scene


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
