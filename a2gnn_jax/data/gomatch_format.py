"""The released GoMatch / DGC-GNN preprocessed format: reader and writer.

This is the format users download for MegaDepth, 7-Scenes and Cambridge, and the one our
own preparation tools write; `docs/data_format.md` documents it. A dataset is an entry
of a `datasets.yml` plus, under `<data_root>/<data_processed_dir>/`:

- the data file (`data_file`): {scene: {"ims": {image_id: Namespace}, "qids": [...]}};
- `scene_points3d/<split>.npy` (or `.pkl`): {scene: {point_id: [x, y, z, r, g, b, ...]}},
  or for the 7-Scenes / Cambridge scene names one flat {point_id: [...]} of that scene;
- `desc_cache/<keypoints>/<scene>.npy`: {image_id: {"kpts", "color", optional "descs"}}.

Reading reproduces the reference loader (a2gnn/data/data_processing.py `load_scene_data`):
keypoints are de-duplicated with `np.unique(axis=0)` (hence sorted lexicographically by
(x, y)), keeping the colour of the first occurrence; each image's observed points are tied
to its keypoints by mutual nearest neighbours in pixels (`samples.align_database_points`).

Every stored value is checked before use: finite numbers (points, K, R, t, keypoints,
colours, descriptors), ranges (a non-singular K with positive focal lengths and last row
(0, 0, 1), rotations, positive integer image sizes), counts that agree (one colour and
descriptor per keypoint) and ids that resolve (observed points, queries, retrieval
lists). Bad input is reported by file, item, field and value: with `on_bad="raise"` as a
`BadSampleError`; with `on_bad="skip"` the item is left out and counted in a `SkipCounter`.
A file that cannot be read at all always raises.

Its length is one format's reader and writer, kept together so that what is written
is what is read (the tests round-trip it).
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import pathlib
from typing import Iterable, Iterator, Optional

import numpy as np
import yaml

from a2gnn_jax.checkpoints import safe_pickle
from a2gnn_jax.data.records import BadSampleError, ImageRecord, Scene
from a2gnn_jax.data.samples import align_database_points

# Scene ids whose points file is one flat {point_id: row} dict (the reference decides by name).
FLAT_POINT_SCENES = frozenset({
    "chess", "fire", "heads", "pumpkin", "redkitchen", "stairs", "office",
    "GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch"})
KEYPOINT_DIRS = {"SIFT1024": "SIFT1024", "sift": "SIFT1024",
                 "SuperPoint_r4": "SuperPoint_r4", "superpoint": "SuperPoint_r4"}
MIN_KEYPOINTS = 10
_IMAGE_FIELDS = ("name", "K", "R", "t", "w", "h", "pts3d")
_SINGULAR_CONDITION = 1e12
_K_TOLERANCE = 1e-6             # max |K[2] - (0, 0, 1)|
ROTATION_TOLERANCE = 1e-4       # max |R^T R - I| and |det R - 1| of a stored rotation


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """One entry of a `datasets.yml`.

    Attributes:
      name: the entry's key (e.g. "megadepth").
      data_dir: image directory, relative to the data root.
      data_processed_dir: preprocessed files, relative to the data root.
      data_file: the data file name inside `data_processed_dir`.
      splits: split name -> scene ids.
      source: the yml file it came from (for messages).
    """

    name: str
    data_dir: str
    data_processed_dir: str
    data_file: str
    splits: dict[str, tuple[str, ...]]
    source: str = ""


def read_dataset_config(datasets_yml, name: str) -> DatasetConfig:
    """Reads entry `name` of a datasets.yml (YAML anchors / merge keys allowed)."""
    path = pathlib.Path(datasets_yml)
    try:
        entries = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise BadSampleError(f"{path}: cannot read dataset config: {err}") from err
    if not isinstance(entries, dict) or name not in entries:
        known = sorted(entries) if isinstance(entries, dict) else []
        raise BadSampleError(f"{path}: no dataset {name!r}; entries: {known}")
    entry = entries[name]
    missing = [key for key in ("data_dir", "data_processed_dir", "data_file", "splits")
               if not isinstance(entry, dict) or key not in entry]
    if missing:
        raise BadSampleError(f"{path}: dataset {name!r}: missing field(s) {missing}")
    if not isinstance(entry["splits"], dict):
        raise BadSampleError(f"{path}: dataset {name!r}: field splits must be a mapping, "
                             f"got {entry['splits']!r}")
    splits = {}
    for split, scenes in entry["splits"].items():
        if not isinstance(scenes, (list, tuple)) or not scenes:
            raise BadSampleError(f"{path}: dataset {name!r}: splits.{split} must be a "
                                 f"non-empty list of scene ids, got {scenes!r}")
        splits[str(split)] = tuple(str(scene) for scene in scenes)
    return DatasetConfig(name=name, data_dir=str(entry["data_dir"]),
                         data_processed_dir=str(entry["data_processed_dir"]),
                         data_file=str(entry["data_file"]), splits=splits, source=str(path))


class UnsafeDataError(BadSampleError, safe_pickle.UnsafePickleError):
    """A data file's pickle names a global outside the allow-list (it could run code)."""


class SkipCounter:
    """What a lenient read left out: counts per reason and the first messages of each."""

    def __init__(self, max_examples: int = 5):
        self.counts: collections.Counter = collections.Counter()
        self.examples: dict[str, list[str]] = collections.defaultdict(list)
        self._max_examples = max_examples

    def add(self, reason: str, message: str) -> None:
        self.counts[reason] += 1
        if len(self.examples[reason]) < self._max_examples:
            self.examples[reason].append(message)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

    def __str__(self) -> str:
        if not self.counts:
            return "nothing skipped"
        lines = [f"{count} x {reason}: e.g. {self.examples[reason][0]}"
                 for reason, count in sorted(self.counts.items())]
        return "skipped " + "; ".join(lines)


class _Problems:
    """Raises or counts, depending on `on_bad`."""

    def __init__(self, on_bad: str, counter: Optional[SkipCounter]):
        if on_bad not in ("raise", "skip"):
            raise ValueError(f"on_bad={on_bad!r}: expected 'raise' or 'skip'")
        self.strict = on_bad == "raise"
        self.counter = counter if counter is not None else SkipCounter()

    def report(self, reason: str, message: str) -> None:
        if self.strict:
            raise BadSampleError(message)
        self.counter.add(reason, message)


def _namespace_state(namespace: argparse.Namespace, state) -> None:
    if not isinstance(state, dict) or not all(isinstance(key, str) for key in state):
        raise TypeError(f"a Namespace needs a dict of str -> value, got {type(state).__name__}")
    vars(namespace).update(state)


# What the released files hold: plain containers, numpy arrays and argparse Namespaces.
_DATA_GLOBALS = {**safe_pickle.PLAIN_GLOBALS, **safe_pickle.NUMPY_GLOBALS,
                 ("argparse", "Namespace"): argparse.Namespace}
_DATA_BUILD_RULES = {**safe_pickle.NUMPY_BUILD_RULES, argparse.Namespace: _namespace_state}


def _npy_pickle(path: pathlib.Path, handle) -> Optional[int]:
    """The offset of the pickle inside a `.npy` file of one object array (None: a plain array)."""
    try:
        version = np.lib.format.read_magic(handle)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"unsupported .npy format version {version}")
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read_header(handle)
    except Exception as err:  # noqa: BLE001 - numpy parses the header with ast / tokenize
        raise BadSampleError(f"{path}: unreadable or truncated .npy file "
                             f"({type(err).__name__}: {err})") from err
    if dtype != object:
        return None
    if shape != ():
        raise BadSampleError(f"{path}: holds an object array of shape {shape}, expected one "
                             "pickled object (shape ())")
    return handle.tell()


def load_pickle(path) -> object:
    """The object of a `.npy` pickle (as `np.load(allow_pickle=True).item()`) or a `.pkl`.

    Read with the allow-list unpickler (`safe_pickle`): a data file cannot run code. It
    may hold dicts, lists, tuples, sets, str, bytes, numbers, None, argparse Namespaces
    and numpy arrays / scalars of plain dtypes; anything else is refused by name.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise BadSampleError(f"{path}: file not found")
    try:
        with path.open("rb") as handle:
            offset = 0 if path.suffix == ".pkl" else _npy_pickle(path, handle)
            if offset is None:
                return np.load(path, allow_pickle=False)
            handle.seek(offset)
            data = handle.read()
    except OSError as err:
        raise BadSampleError(f"{path}: cannot read ({err})") from err
    unpickler = safe_pickle.RestrictedUnpickler(
        data, str(path), _DATA_GLOBALS, _DATA_BUILD_RULES, unsafe_error=UnsafeDataError,
        describe="containers, numbers, strings, Namespaces and numpy arrays of plain dtypes")
    try:
        loaded = unpickler.load()
    except UnsafeDataError:
        raise
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise BadSampleError(f"{path}: unreadable or truncated pickle "
                             f"({type(err).__name__}: {err})") from err
    safe_pickle.check_depth(loaded, str(path), BadSampleError)
    if offset:       # a .npy file: the pickled object array of shape ()
        if not isinstance(loaded, np.ndarray) or loaded.shape != () or loaded.dtype != object:
            raise BadSampleError(f"{path}: the .npy header announces one object, the pickle "
                                 f"holds a {type(loaded).__name__}")
        loaded = loaded.item()
    return loaded


def _as_dict(value, path, what: str) -> dict:
    if not isinstance(value, dict):
        raise BadSampleError(f"{path}: {what} must be a dict, got {type(value).__name__}")
    return value


def points_file(data_root, config: DatasetConfig, split: str) -> pathlib.Path:
    """`scene_points3d/<split>.npy`, or the `.pkl` version when there is no `.npy`."""
    base = pathlib.Path(data_root) / config.data_processed_dir / "scene_points3d"
    npy = base / f"{split}.npy"
    return npy if npy.exists() else base / f"{split}.pkl"


def _scene_point_dict(all_points: dict, scene: str, path) -> Optional[dict]:
    """The {point_id: row} dict of a scene in either layout, or None when absent."""
    nested = all_points.get(scene)
    if isinstance(nested, dict):
        return nested
    if scene in FLAT_POINT_SCENES:
        return all_points
    return None


def _point_table(points: dict, where: str, problems: _Problems
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (P,) int64, xyz (P, 3) float64, rgb (P, 3)) of the well-formed points."""
    ids, rows = [], []
    for point_id, row in points.items():
        row = np.asarray(row, dtype=np.float64) if _is_numeric(row) else None
        if row is None or row.ndim != 1 or row.shape[0] < 6:
            problems.report("bad point row", f"{where}: point {point_id!r}: expected "
                            f"[x, y, z, r, g, b, ...], got {points[point_id]!r}")
            continue
        if not np.all(np.isfinite(row[:6])):
            problems.report("non-finite point", f"{where}: point {point_id!r}: "
                            f"non-finite xyz/rgb {row[:6].tolist()}")
            continue
        ids.append(point_id)
        rows.append(row[:6])
    try:
        point_ids = np.asarray(ids, dtype=np.int64)
    except (TypeError, ValueError) as err:
        raise BadSampleError(f"{where}: point ids must be integers ({err})") from err
    table = np.stack(rows) if rows else np.zeros((0, 6))
    return point_ids, table[:, :3].copy(), _colors(table[:, 3:6])


def _is_numeric(row) -> bool:
    try:
        np.asarray(row, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return True


def _colors(values: np.ndarray) -> np.ndarray:
    """uint8 when the colours are integers in 0..255 (the usual case), else float64 as read."""
    values = np.asarray(values)
    if values.dtype == np.uint8:
        return values
    if values.size and (np.any(values != np.round(values)) or values.min() < 0
                        or values.max() > 255):
        return values.astype(np.float64)
    return values.astype(np.uint8)


class _PointLookup:
    """Maps point ids to rows of a scene's point table (one sort per scene)."""

    def __init__(self, point_ids: np.ndarray):
        self._order = np.argsort(point_ids, kind="stable")
        self._sorted = point_ids[self._order]

    def rows(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, found) for each id."""
        if len(self._sorted) == 0:
            return np.zeros(len(ids), np.int64), np.zeros(len(ids), bool)
        pos = np.clip(np.searchsorted(self._sorted, ids), 0, len(self._sorted) - 1)
        return self._order[pos], self._sorted[pos] == ids


def _matrix(value, shape, where: str, field: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise BadSampleError(f"{where}: field {field} is not numeric: {value!r}") from err
    if array.shape != shape:
        raise BadSampleError(f"{where}: field {field} has shape {array.shape}, "
                             f"expected {shape}: {value!r}")
    if not np.all(np.isfinite(array)):
        raise BadSampleError(f"{where}: field {field} is not finite: {array.tolist()}")
    return array


def _rotation(R: np.ndarray, where: str) -> np.ndarray:
    """R itself when it is a rotation (orthonormal, det +1) within ROTATION_TOLERANCE."""
    off_orthonormal = float(np.abs(R.T @ R - np.eye(3)).max())
    determinant = float(np.linalg.det(R))
    if off_orthonormal > ROTATION_TOLERANCE or abs(determinant - 1.0) > ROTATION_TOLERANCE:
        raise BadSampleError(
            f"{where}: field R is not a rotation (max |R^T R - I| = {off_orthonormal:.3g}, "
            f"det = {determinant:.6g}; tolerance {ROTATION_TOLERANCE:g}): {R.tolist()}")
    return R


def _image_size(value, where: str, field: str) -> int:
    """A width / height: a positive integer (an integral float is accepted)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)) or not float(value).is_integer() \
            or value < 1:
        raise BadSampleError(f"{where}: field {field} must be a positive integer (pixels), "
                             f"got {value!r}")
    return int(value)


def _check_finite_rows(values: np.ndarray, where: str, field: str) -> None:
    """Raises naming the first row of `values` (n, c) that is not numbers or not finite."""
    try:
        numbers = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise BadSampleError(f"{where}: field {field} is not numeric ({err})") from err
    finite = np.isfinite(numbers).all(axis=1)
    if not finite.all():
        row = int(np.argmin(finite))
        raise BadSampleError(f"{where}: field {field} row {row} has non-finite values: "
                             f"{numbers[row][:8].tolist()}")


def _read_image(image_id, info, features: dict, lookup: _PointLookup, xyz: np.ndarray,
                where: str, feature_path, load_descriptors: bool,
                problems: _Problems) -> Optional[ImageRecord]:
    """One image: validated, keypoints de-duplicated, observed points tied to keypoints."""
    fields = vars(info) if isinstance(info, argparse.Namespace) else info
    if not isinstance(fields, dict):
        raise BadSampleError(f"{where}: expected an argparse.Namespace, got "
                             f"{type(info).__name__}")
    missing = [field for field in _IMAGE_FIELDS if field not in fields]
    if missing:
        raise BadSampleError(f"{where}: missing field(s) {missing}")
    K = _matrix(fields["K"], (3, 3), where, "K")
    condition = np.linalg.cond(K)
    if not np.isfinite(condition) or condition > _SINGULAR_CONDITION:
        raise BadSampleError(f"{where}: field K is singular (condition {condition:.3g}): "
                             f"{K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > _K_TOLERANCE:
        raise BadSampleError(f"{where}: field K is not an intrinsic matrix (positive focal "
                             f"lengths, last row [0, 0, 1]): {K.tolist()}")
    if not isinstance(fields["name"], str) or not fields["name"]:
        raise BadSampleError(f"{where}: field name must be a non-empty string, got "
                             f"{fields['name']!r}")
    R = _rotation(_matrix(fields["R"], (3, 3), where, "R"), where)
    t = _matrix(fields["t"], (3,), where, "t")
    width, height = _image_size(fields["w"], where, "w"), _image_size(fields["h"], where, "h")

    feature_where = f"{feature_path}: image {image_id!r}"
    if image_id not in features:
        raise BadSampleError(f"{feature_where}: no keypoints for this image")
    feature = features[image_id]
    for field in ("kpts", "color") + (("descs",) if load_descriptors else ()):
        if not isinstance(feature, dict) or field not in feature:
            raise BadSampleError(f"{feature_where}: missing field {field!r}")
    raw_keypoints = np.asarray(feature["kpts"], dtype=np.float64)
    if raw_keypoints.ndim != 2 or raw_keypoints.shape[1] != 2:
        raise BadSampleError(f"{feature_where}: field kpts has shape "
                             f"{raw_keypoints.shape}, expected (n, 2)")
    if not np.all(np.isfinite(raw_keypoints)):
        bad = raw_keypoints[~np.all(np.isfinite(raw_keypoints), axis=1)][:3]
        raise BadSampleError(f"{feature_where}: field kpts has non-finite values, e.g. "
                             f"{bad.tolist()}")
    raw_colors = np.asarray(feature["color"])
    if raw_colors.shape != (len(raw_keypoints), 3):
        raise BadSampleError(f"{feature_where}: field color has shape {raw_colors.shape}, "
                             f"expected ({len(raw_keypoints)}, 3)")
    _check_finite_rows(raw_colors, feature_where, "color")
    if load_descriptors:
        raw_descriptors = np.asarray(feature["descs"])
        if raw_descriptors.ndim != 2 or len(raw_descriptors) != len(raw_keypoints):
            raise BadSampleError(f"{feature_where}: field descs has shape "
                                 f"{raw_descriptors.shape}, expected ({len(raw_keypoints)}, D)")
        _check_finite_rows(raw_descriptors, feature_where, "descs")
    keypoints, first = np.unique(raw_keypoints, axis=0, return_index=True)
    if len(keypoints) < MIN_KEYPOINTS:
        raise BadSampleError(f"{feature_where}: field kpts has {len(keypoints)} unique "
                             f"keypoints, fewer than {MIN_KEYPOINTS}")
    descriptors = (np.asarray(feature["descs"], np.float32)[first] if load_descriptors
                   else None)

    observed = fields["pts3d"]
    point_ids = point_keypoint_index = None
    if observed is not None:
        observed = np.asarray(observed)
        if observed.size and observed.dtype.kind not in "iu":
            raise BadSampleError(f"{where}: field pts3d must hold integer point ids, got "
                                 f"dtype {observed.dtype}: {observed.reshape(-1)[:5].tolist()}")
        observed = observed.astype(np.int64).reshape(-1)
        rows, found = lookup.rows(observed)
        if not np.all(found):
            problems.report("unknown 3D point id", f"{where}: field pts3d names "
                            f"{int((~found).sum())} unknown point id(s), e.g. "
                            f"{observed[~found][:5].tolist()}")
            observed, rows = observed[found], rows[found]
        keypoint_index, observed_index = align_database_points(keypoints, K, R, t, xyz[rows])
        point_ids = observed[observed_index]
        point_keypoint_index = keypoint_index

    topk = fields.get("topk")
    if topk is not None:
        topk = np.asarray(topk)
        if topk.dtype.kind in "iu":
            topk = topk.astype(np.int64)
    return ImageRecord(
        image_id=image_id, name=str(fields["name"]), K=K, R=R, t=t,
        width=width, height=height, keypoints=keypoints,
        colors=_colors(raw_colors[first]), point_ids=point_ids,
        point_keypoint_index=point_keypoint_index, topk=topk, descriptors=descriptors,
        observed_point_ids=observed)


def _read_scene(scene_id: str, entry, scene_points: dict, feature_path: pathlib.Path,
                data_path, points_path, load_descriptors: bool,
                problems: _Problems) -> Scene:
    where = f"{data_path}: scene {scene_id!r}"
    if not isinstance(entry, dict) or "ims" not in entry or "qids" not in entry:
        raise BadSampleError(f"{where}: expected a dict with keys 'ims' and 'qids', got "
                             f"{sorted(entry) if isinstance(entry, dict) else type(entry)}")
    image_infos = _as_dict(entry["ims"], data_path, f"scene {scene_id!r} field ims")
    point_ids, xyz, rgb = _point_table(scene_points, f"{points_path}: scene {scene_id!r}",
                                       problems)
    lookup = _PointLookup(point_ids)
    features = _as_dict(load_pickle(feature_path), feature_path, "the keypoint file")

    images = {}
    for image_id, info in image_infos.items():
        image_where = f"{where} image {image_id!r}"
        try:
            record = _read_image(image_id, info, features, lookup, xyz, image_where,
                                 feature_path, load_descriptors, problems)
        except BadSampleError as err:
            problems.report("bad image", str(err))
            continue
        images[image_id] = record

    query_ids = []
    for query_id in entry["qids"]:
        query_where = f"{where} query {query_id!r}"
        if query_id not in images:
            reason = "unknown" if query_id not in image_infos else "skipped"
            problems.report("bad query", f"{query_where}: image is {reason}")
            continue
        query = images[query_id]
        if query.topk is None or len(query.topk) == 0:
            problems.report("empty topk", f"{query_where}: field topk is {query.topk!r}")
            continue
        usable = [image_id in images and images[image_id].point_ids is not None
                  for image_id in query.topk.tolist()]
        if not all(usable):
            problems.report("unusable topk image", f"{query_where}: field topk names images "
                            f"without known 3D points: "
                            f"{query.topk[~np.asarray(usable)][:5].tolist()}")
            query.topk = query.topk[np.asarray(usable)]
            if len(query.topk) == 0:
                continue
        query_ids.append(query_id)
    return Scene(name=scene_id, point_ids=point_ids, point_xyz=xyz, point_rgb=rgb,
                 images=images, query_ids=query_ids)


def iter_scenes(data_root, dataset_config: DatasetConfig, split: str,
                keypoints: str = "SIFT1024", *, on_bad: str = "raise",
                skipped: Optional[SkipCounter] = None,
                load_descriptors: bool = False) -> Iterator[Scene]:
    """The scenes of a split, read lazily one at a time (the data and points files once).

    Args:
      data_root: the folder `data_processed_dir` of the config is relative to.
      dataset_config: from `read_dataset_config`.
      split: a key of `dataset_config.splits`.
      keypoints: "SIFT1024" / "SuperPoint_r4" (or "sift" / "superpoint").
      on_bad: "raise" (default) or "skip"; skipped items are counted in `skipped`.
      load_descriptors: also read the "descs" of each image (baseline use only).
    """
    if split not in dataset_config.splits:
        raise BadSampleError(f"{dataset_config.source}: dataset {dataset_config.name!r} has "
                             f"no split {split!r}; splits: {sorted(dataset_config.splits)}")
    if keypoints not in KEYPOINT_DIRS:
        raise ValueError(f"keypoints={keypoints!r}: expected one of {sorted(KEYPOINT_DIRS)}")
    problems = _Problems(on_bad, skipped)
    processed = pathlib.Path(data_root) / dataset_config.data_processed_dir
    data_path = processed / dataset_config.data_file
    data = _as_dict(load_pickle(data_path), data_path, "the data file")
    points_path = points_file(data_root, dataset_config, split)
    all_points = _as_dict(load_pickle(points_path), points_path, "the points file")
    feature_dir = processed / "desc_cache" / KEYPOINT_DIRS[keypoints]

    for scene_id in dataset_config.splits[split]:
        if scene_id not in data:
            problems.report("missing scene", f"{data_path}: no scene {scene_id!r} "
                            f"(split {split!r} of {dataset_config.source})")
            continue
        scene_points = _scene_point_dict(all_points, scene_id, points_path)
        if scene_points is None:
            problems.report("missing scene", f"{points_path}: no points for scene "
                            f"{scene_id!r}")
            continue
        feature_path = feature_dir / f"{scene_id}.npy"
        if not feature_path.exists():
            problems.report("missing keypoint file", f"{feature_path}: file not found "
                            f"(keypoints of scene {scene_id!r})")
            continue
        yield _read_scene(scene_id, data[scene_id], scene_points, feature_path, data_path,
                          points_path, load_descriptors, problems)


def load_scenes(data_root, dataset_config: DatasetConfig, split: str,
                keypoints: str = "SIFT1024", **kwargs) -> list[Scene]:
    """All scenes of a split at once (`iter_scenes` as a list)."""
    return list(iter_scenes(data_root, dataset_config, split, keypoints, **kwargs))


# ------------------------------------------------------------------------------ writer
def _image_namespace(record: ImageRecord) -> argparse.Namespace:
    observed = (record.observed_point_ids if record.observed_point_ids is not None
                else record.point_ids)
    fields = dict(
        name=record.name, K=np.asarray(record.K, np.float64),
        R=np.asarray(record.R, np.float64), t=np.asarray(record.t, np.float64).reshape(3),
        w=int(record.width), h=int(record.height),
        pts3d=None if observed is None else np.asarray(observed, np.int64))
    if record.topk is not None:
        topk = np.asarray(record.topk)
        fields["topk"] = topk.astype(np.int64) if topk.dtype.kind in "iu" else topk
    return argparse.Namespace(**fields)


def _point_rows(scene: Scene) -> dict:
    table = np.concatenate([np.asarray(scene.point_xyz, np.float64),
                            np.asarray(scene.point_rgb, np.float64)], axis=1)
    return {int(point_id): row for point_id, row in zip(scene.point_ids, table)}


def _save_pickle(path: pathlib.Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.asarray(value, dtype=object), allow_pickle=True)


def write_released_format(out_dir, name: str, scenes: Iterable[Scene], split: str, *,
                          keypoints: str = "SIFT1024", data_file: Optional[str] = None,
                          data_dir: str = ".", data_processed_dir: str = "data_processed",
                          points_layout: str = "per_scene") -> pathlib.Path:
    """Writes scenes in the released layout under `out_dir` (the data root).

    Files: `<out_dir>/datasets.yml` (entry `name`, split `split` listing the scenes),
    `<out_dir>/<data_processed_dir>/<data_file>` (default `<name>_2d3d.npy`),
    `scene_points3d/<split>.npy` and `desc_cache/<keypoints>/<scene>.npy`. Writing more
    splits of the same dataset into the same folder adds to the data file and yml entry.

    Each image's `pts3d` is its `observed_point_ids`, or its `point_ids` when those are
    unknown (reading re-ties them to the same keypoints, so they come back unchanged).
    Point rows are [x, y, z, r, g, b] (the released files add an error column that no
    reader uses). `points_layout="flat"` writes the 7-Scenes / Cambridge layout: one scene,
    whose name must be one of `FLAT_POINT_SCENES` since readers decide by name.

    Returns the path of the datasets.yml.
    """
    scenes = list(scenes)
    if points_layout not in ("per_scene", "flat"):
        raise ValueError(f"points_layout={points_layout!r}: expected 'per_scene' or 'flat'")
    if points_layout == "flat" and (len(scenes) != 1 or scenes[0].name not in FLAT_POINT_SCENES):
        raise ValueError(f"points_layout='flat' needs exactly one scene named as one of "
                         f"{sorted(FLAT_POINT_SCENES)}; got {[s.name for s in scenes]}")
    if keypoints not in KEYPOINT_DIRS:
        raise ValueError(f"keypoints={keypoints!r}: expected one of {sorted(KEYPOINT_DIRS)}")
    out_dir = pathlib.Path(out_dir)
    processed = out_dir / data_processed_dir
    data_file = data_file or f"{name}_2d3d.npy"
    data_path = processed / data_file
    data = load_pickle(data_path) if data_path.exists() else {}
    points_path = processed / "scene_points3d" / f"{split}.npy"
    points = load_pickle(points_path) if points_path.exists() else {}

    for scene in scenes:
        data[scene.name] = dict(
            ims={image_id: _image_namespace(record) for image_id, record in scene.images.items()},
            qids=list(scene.query_ids))
        features = {}
        for image_id, record in scene.images.items():
            feature = dict(kpts=np.asarray(record.keypoints, np.float64),
                           color=np.asarray(record.colors))
            if record.descriptors is not None:
                feature["descs"] = np.asarray(record.descriptors, np.float32)
            features[image_id] = feature
        _save_pickle(processed / "desc_cache" / KEYPOINT_DIRS[keypoints] / f"{scene.name}.npy",
                     features)
        if points_layout == "flat":
            points = _point_rows(scene)
        else:
            points[scene.name] = _point_rows(scene)
    _save_pickle(data_path, data)
    _save_pickle(points_path, points)

    yml_path = out_dir / "datasets.yml"
    entries = yaml.safe_load(yml_path.read_text()) if yml_path.exists() else {}
    entry = entries.get(name) or {}
    splits = dict(entry.get("splits") or {})
    splits[split] = [scene.name for scene in scenes]
    entries[name] = dict(data_dir=data_dir, data_processed_dir=data_processed_dir,
                         data_file=data_file, splits=splits)
    yml_path.write_text(yaml.safe_dump(entries, sort_keys=False))
    return yml_path
