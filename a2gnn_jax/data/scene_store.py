"""Released-format scenes read lazily: one memory-mapped folder of arrays per scene.

The released format keeps all scenes of a split in two pickles (the data file and
`scene_points3d/<split>.npy`), so reading any scene reads them all, and holding the
scenes holds them all (memory grows with the number of scenes). `build_store` reads the
split once, scene after scene as `gomatch_format.iter_scenes` validates them (the same
checks, the same skipped items), and writes each scene as a folder of `.npy` arrays:
its points sorted by id, and its images' intrinsics, poses, keypoints, colours, tied
point ids and (queries) retrieved images, concatenated with offsets. `SceneStore` maps
those arrays read-only (the `open_scenes` most recently used scenes stay mapped) and
builds, for one query, a `Scene` holding only that query, its retrieved images and the
points they see: `samples.build_sample` reads nothing else, so it gives exactly the
sample it gives on the whole scene (tests/test_scene_store.py checks it).

Left out of the store (not used to build training / validation samples): keypoint
descriptors, `observed_point_ids`, and `topk` of images that are not queries.

The store lives under the cache folder (`$A2GNN_CACHE`, default
`$XDG_CACHE_HOME/a2gnn_jax` or `~/.cache/a2gnn_jax`), named by the split and a
fingerprint of the files it was built from (paths, sizes, modification times): a
changed file builds a new store. Folders are written under a temporary name and
renamed into place, so a reader never sees a half-written store.
"""
from __future__ import annotations

import collections
import hashlib
import json
import os
import pathlib
import shutil
import threading
import uuid
from typing import Optional

import numpy as np

from a2gnn_jax.data import gomatch_format
from a2gnn_jax.data.records import ImageRecord, Scene

FORMAT_VERSION = 1
STORE_FILE = "store.json"
SCENE_FILE = "scene.json"
# np.load parses .npy headers with ast.literal_eval, which CPython 3.11 does not make
# safe to call from several threads at once (SystemError "AST constructor recursion depth
# mismatch", seen with Grain's reader threads): maps are opened one at a time.
_HEADER_LOCK = threading.Lock()
_ARRAYS = ("point_ids", "point_xyz", "point_rgb", "K", "R", "t", "size", "keypoint_offsets",
           "keypoints", "colors", "colors_uint8", "tied_offsets", "tied_ids",
           "tied_keypoint", "has_points", "topk_offsets", "topk")


def default_cache_dir() -> pathlib.Path:
    if os.environ.get("A2GNN_CACHE"):
        return pathlib.Path(os.environ["A2GNN_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base).expanduser() / "a2gnn_jax"


def _file_identity(path: pathlib.Path) -> list:
    stat = path.stat()
    return [str(path.resolve()), stat.st_size, stat.st_mtime_ns]


def store_key(data_root, dataset_config: gomatch_format.DatasetConfig, split: str,
              keypoints: str, on_bad: str) -> str:
    """`<dataset>-<split>-<keypoints>-<hash>` of everything the store is built from."""
    if split not in dataset_config.splits:
        raise gomatch_format.BadSampleError(
            f"{dataset_config.source}: dataset {dataset_config.name!r} has no split "
            f"{split!r}; splits: {sorted(dataset_config.splits)}")
    processed = pathlib.Path(data_root) / dataset_config.data_processed_dir
    files = [processed / dataset_config.data_file,
             gomatch_format.points_file(data_root, dataset_config, split)]
    feature_dir = processed / "desc_cache" / gomatch_format.KEYPOINT_DIRS.get(keypoints,
                                                                             keypoints)
    files += [feature_dir / f"{scene}.npy" for scene in dataset_config.splits[split]]
    identity = [FORMAT_VERSION, split, keypoints, on_bad, list(dataset_config.splits[split]),
                [_file_identity(path) if path.exists() else [str(path), None]
                 for path in files]]
    digest = hashlib.sha256(json.dumps(identity).encode()).hexdigest()[:16]
    return f"{dataset_config.name}-{split}-{gomatch_format.KEYPOINT_DIRS.get(keypoints, keypoints)}-{digest}"


def _save_array(folder: pathlib.Path, name: str, array: np.ndarray) -> None:
    np.save(folder / f"{name}.npy", np.ascontiguousarray(array), allow_pickle=False)


def _concat(parts: list, shape_tail: tuple, dtype) -> tuple[np.ndarray, np.ndarray]:
    """(concatenation, offsets (len + 1,)) of a list of arrays (None counts as empty)."""
    parts = [np.zeros((0,) + shape_tail, dtype) if part is None else np.asarray(part, dtype)
             for part in parts]
    offsets = np.cumsum([0] + [len(part) for part in parts]).astype(np.int64)
    joined = np.concatenate(parts) if parts else np.zeros((0,) + shape_tail, dtype)
    return joined, offsets


def write_scene(folder: pathlib.Path, scene: Scene) -> dict:
    """Writes one validated scene's arrays and `scene.json`; returns its summary."""
    folder.mkdir(parents=True)
    order = np.argsort(scene.point_ids, kind="stable")
    _save_array(folder, "point_ids", np.asarray(scene.point_ids, np.int64)[order])
    _save_array(folder, "point_xyz", np.asarray(scene.point_xyz, np.float64)[order])
    _save_array(folder, "point_rgb", np.asarray(scene.point_rgb)[order])
    records = list(scene.images.values())
    position = {record.image_id: index for index, record in enumerate(records)}
    queries = set(scene.query_ids)
    _save_array(folder, "K", np.stack([r.K for r in records]).astype(np.float64))
    _save_array(folder, "R", np.stack([r.R for r in records]).astype(np.float64))
    _save_array(folder, "t", np.stack([np.reshape(r.t, 3) for r in records]).astype(np.float64))
    _save_array(folder, "size", np.array([[r.width, r.height] for r in records], np.int64))
    keypoints, keypoint_offsets = _concat([r.keypoints for r in records], (2,), np.float64)
    colors_uint8 = np.array([np.asarray(r.colors).dtype == np.uint8 for r in records])
    colors, _ = _concat([r.colors for r in records], (3,),
                        np.uint8 if colors_uint8.all() else np.float64)
    tied_ids, tied_offsets = _concat([r.point_ids for r in records], (), np.int64)
    tied_keypoint, _ = _concat([r.point_keypoint_index for r in records], (), np.int64)
    topk, topk_offsets = _concat(
        [[position[i.item() if isinstance(i, np.generic) else i] for i in r.topk]
         if r.image_id in queries and r.topk is not None else None for r in records],
        (), np.int64)
    for name, array in (("keypoint_offsets", keypoint_offsets), ("keypoints", keypoints),
                        ("colors", colors), ("colors_uint8", colors_uint8),
                        ("tied_offsets", tied_offsets), ("tied_ids", tied_ids),
                        ("tied_keypoint", tied_keypoint),
                        ("has_points", np.array([r.point_ids is not None for r in records])),
                        ("topk_offsets", topk_offsets), ("topk", topk)):
        _save_array(folder, name, array)
    ids = [r.image_id.item() if isinstance(r.image_id, np.generic) else r.image_id
           for r in records]
    summary = dict(name=scene.name, image_ids=ids, names=[r.name for r in records],
                   query_ids=[position[q] for q in scene.query_ids],
                   topk_str=any(r.topk is not None and np.asarray(r.topk).dtype.kind in "OUS"
                                for r in records if r.image_id in queries))
    (folder / SCENE_FILE).write_text(json.dumps(summary))
    return summary


def build_store(data_root, dataset_config: gomatch_format.DatasetConfig, split: str,
                keypoints: str = "SIFT1024", *, on_bad: str = "skip",
                cache_dir: Optional[pathlib.Path] = None) -> pathlib.Path:
    """The store folder of a split, built first when there is none (see the module doc).

    Building reads the split's two pickles whole (its memory is theirs, once); a
    `SkipCounter` summary of what validation left out is kept in `store.json`.
    """
    cache_dir = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = cache_dir / "scene_store" / store_key(data_root, dataset_config, split,
                                                   keypoints, on_bad)
    if (folder / STORE_FILE).exists():
        return folder
    staging = folder.with_name(f".{folder.name}.tmp-{uuid.uuid4().hex[:8]}")
    skipped = gomatch_format.SkipCounter()
    try:
        scenes = []
        for index, scene in enumerate(gomatch_format.iter_scenes(
                data_root, dataset_config, split, keypoints, on_bad=on_bad,
                skipped=skipped)):
            summary = write_scene(staging / f"{index:05d}", scene)
            scenes.append(dict(folder=f"{index:05d}", name=summary["name"],
                               num_queries=len(summary["query_ids"])))
        (staging / STORE_FILE).write_text(json.dumps(dict(
            format=FORMAT_VERSION, dataset=dataset_config.name, split=split,
            keypoints=keypoints, scenes=scenes, skipped=skipped.summary(),
            skipped_text=str(skipped) if skipped.total else "")))
        try:
            os.rename(staging, folder)
        except OSError:
            if not (folder / STORE_FILE).exists():   # not another process's finished store
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return folder


class _ImageView:
    """What query selection reads of an image (`sources.select_queries`)."""

    def __init__(self, image_id, name: str):
        self.image_id, self.name = image_id, name


class SceneIndex:
    """A scene's image ids, names and query ids, without its arrays (query selection)."""

    def __init__(self, summary: dict):
        self.name = summary["name"]
        self.image_ids = summary["image_ids"]
        self.names = summary["names"]
        self.images = {image_id: _ImageView(image_id, name)
                       for image_id, name in zip(summary["image_ids"], summary["names"])}
        self.query_ids = [self.image_ids[position] for position in summary["query_ids"]]
        self.position = {image_id: index for index, image_id in enumerate(self.image_ids)}
        self.topk_str = bool(summary["topk_str"])


class SceneStore:
    """Lazy access to the scenes of a store folder (`build_store`).

    `query_scene(scene_index, query_id)` is the `Scene` of one query (module doc). The
    arrays of the `open_scenes` most recently used scenes stay memory-mapped; others
    are unmapped. Thread-safe; pickles without its open maps (Grain worker processes).
    """

    def __init__(self, folder, open_scenes: int = 8):
        self.folder = pathlib.Path(folder)
        path = self.folder / STORE_FILE
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise gomatch_format.BadSampleError(f"{path}: unreadable scene store "
                                                f"({err})") from err
        if meta.get("format") != FORMAT_VERSION:
            raise gomatch_format.BadSampleError(f"{path}: field format={meta.get('format')!r}, "
                                                f"expected {FORMAT_VERSION}")
        self.meta = meta
        self.scene_folders = [self.folder / scene["folder"] for scene in meta["scenes"]]
        self.scenes = [SceneIndex(json.loads((folder / SCENE_FILE).read_text()))
                       for folder in self.scene_folders]
        if open_scenes < 1:
            raise ValueError(f"open_scenes={open_scenes}: expected >= 1")
        self.open_scenes = int(open_scenes)
        self._open: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_open"], state["_lock"] = collections.OrderedDict(), None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.scenes)

    @property
    def num_mapped(self) -> int:
        return len(self._open)

    def _arrays(self, scene_index: int) -> dict:
        with self._lock:
            arrays = self._open.get(scene_index)
            if arrays is not None:
                self._open.move_to_end(scene_index)
                return arrays
        folder = self.scene_folders[scene_index]
        with _HEADER_LOCK:
            arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in _ARRAYS}
        with self._lock:
            self._open[scene_index] = arrays
            while len(self._open) > self.open_scenes:
                self._open.popitem(last=False)   # unmapped once no sample holds a view
        return arrays

    def _record(self, index: SceneIndex, arrays: dict, position: int) -> ImageRecord:
        k0, k1 = arrays["keypoint_offsets"][position:position + 2]
        p0, p1 = arrays["tied_offsets"][position:position + 2]
        q0, q1 = arrays["topk_offsets"][position:position + 2]
        colors = np.array(arrays["colors"][k0:k1])
        if arrays["colors_uint8"][position]:
            colors = colors.astype(np.uint8)
        has_points = bool(arrays["has_points"][position])
        topk = None
        if q1 > q0:
            ids = [index.image_ids[p] for p in arrays["topk"][q0:q1]]
            topk = np.asarray(ids, object if index.topk_str else np.int64)
        width, height = (int(v) for v in arrays["size"][position])
        return ImageRecord(
            image_id=index.image_ids[position], name=index.names[position],
            K=np.array(arrays["K"][position]), R=np.array(arrays["R"][position]),
            t=np.array(arrays["t"][position]), width=width, height=height,
            keypoints=np.array(arrays["keypoints"][k0:k1]), colors=colors,
            point_ids=np.array(arrays["tied_ids"][p0:p1]) if has_points else None,
            point_keypoint_index=(np.array(arrays["tied_keypoint"][p0:p1]) if has_points
                                  else None),
            topk=topk)

    def query_scene(self, scene_index: int, query_id) -> Scene:
        """The query's `Scene`: the query, its retrieved images, the points they see."""
        index = self.scenes[scene_index]
        if query_id not in index.position:
            raise gomatch_format.BadSampleError(
                f"{self.scene_folders[scene_index]}: scene {index.name!r} has no image "
                f"{query_id!r}")
        arrays = self._arrays(scene_index)
        query_position = index.position[query_id]
        q0, q1 = arrays["topk_offsets"][query_position:query_position + 2]
        positions = [query_position] + [int(p) for p in arrays["topk"][q0:q1]
                                        if int(p) != query_position]
        images = {}
        for position in positions:
            record = self._record(index, arrays, position)
            images[record.image_id] = record
        seen = [record.point_ids for record in images.values() if record.point_ids is not None]
        ids = np.unique(np.concatenate(seen)) if seen else np.zeros(0, np.int64)
        all_ids = arrays["point_ids"]
        rows = np.searchsorted(all_ids, ids)
        return Scene(name=index.name, point_ids=ids,
                     point_xyz=np.array(arrays["point_xyz"][rows]),
                     point_rgb=np.array(arrays["point_rgb"][rows]),
                     images=images, query_ids=[query_id])
