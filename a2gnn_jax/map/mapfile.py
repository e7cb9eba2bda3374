"""The descriptor-free map file, `map.npz`: what localisation needs of a map, and no more.

A NumPy `.npz` archive (compressed) with exactly these arrays (P 3D points, I database
images, T keypoints tied to 3D points over all images):

- `header`        (H,) uint8    UTF-8 JSON: `format`, `version`, `detection` (how the
                                database keypoints were detected, so queries get theirs the
                                same way), `cameras` (model, width, height, params) and
                                `image_names` (I names, relative to the map's image folder);
- `point_ids`     (P,) int64    the COLMAP ids of the points (rows of `sparse/0`);
- `point_xyz`     (P, 3) float64 world coordinates;
- `point_rgb`     (P, 3) uint8  colours;
- `image_camera`  (I,) int32    index into the header's `cameras`;
- `image_R`       (I, 3, 3) float64, `image_t` (I, 3) float64: world-to-camera poses,
                                `x_cam = R @ X + t`;
- `tie_offsets`   (I + 1,) int64 image i's ties are rows `tie_offsets[i]:tie_offsets[i+1]`;
- `tie_xy`        (T, 2) float32 the tied keypoint (pixels, the detection's convention);
- `tie_point`     (T,) int32    row into the point arrays of the 3D point tied to it.

No keypoint descriptor, no feature track and no untied keypoint is stored: the writer
refuses any other array, and the reader any other array or header field. Both check the
content too (`validate`): finite coordinates, poses and keypoints, rotations that are
rotations, cameras of a known COLMAP model with that model's number of parameters,
indices in range and counts that agree; a `MapFormatError` names the file and field. Images keep only
their keypoints tied to a 3D point (how the matcher sees a database image: those points
projected into it), which is also what `prepare colmap` and `localize` compute from a
COLMAP model and its images.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
import tempfile
import zipfile
import zlib

import numpy as np
import pycolmap

from a2gnn_jax.data import colmap
from a2gnn_jax.data.records import ImageRecord, Scene

FORMAT = "a2gnn-map"
ROTATION_TOLERANCE = 1e-4       # max |R^T R - I| and |det R - 1| of a stored rotation
VERSION = 1
FILE_NAME = "map.npz"
HEADER_FIELDS = ("format", "version", "detection", "cameras", "image_names")
CAMERA_FIELDS = ("model", "width", "height", "params")
# name -> (dtype, trailing shape); the leading dimension is the count of its kind.
ARRAYS = {
    "header": (np.uint8, ()),
    "point_ids": (np.int64, ()),
    "point_xyz": (np.float64, (3,)),
    "point_rgb": (np.uint8, (3,)),
    "image_camera": (np.int32, ()),
    "image_R": (np.float64, (3, 3)),
    "image_t": (np.float64, (3,)),
    "tie_offsets": (np.int64, ()),
    "tie_xy": (np.float32, (2,)),
    "tie_point": (np.int32, ()),
}


class MapFormatError(ValueError):
    """A map file that breaks the format: the message names the file and the field."""


@dataclasses.dataclass
class MapFile:
    """The content of a map file (P points, I images, T ties); see the module docstring.

    Attributes:
      detection: `colmap.DETECTION_FIELDS` -> value.
      cameras: one dict per camera with `CAMERA_FIELDS`.
      image_names: (I,) names.
      the arrays: as listed in the module docstring.
    """

    detection: dict
    cameras: list[dict]
    image_names: list[str]
    point_ids: np.ndarray
    point_xyz: np.ndarray
    point_rgb: np.ndarray
    image_camera: np.ndarray
    image_R: np.ndarray
    image_t: np.ndarray
    tie_offsets: np.ndarray
    tie_xy: np.ndarray
    tie_point: np.ndarray

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def ties(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Image `index`'s tied keypoints (n, 2) and the rows (n,) of their 3D points."""
        start, stop = self.tie_offsets[index], self.tie_offsets[index + 1]
        return self.tie_xy[start:stop], self.tie_point[start:stop]

    def camera(self, index: int) -> pycolmap.Camera:
        """The pycolmap camera of image `index`."""
        fields = self.cameras[int(self.image_camera[index])]
        return pycolmap.Camera(model=fields["model"], width=int(fields["width"]),
                               height=int(fields["height"]), params=list(fields["params"]))


def camera_fields(camera: pycolmap.Camera) -> dict:
    return dict(model=camera.model.name, width=int(camera.width), height=int(camera.height),
                params=[float(value) for value in camera.params])


def from_scene(scene: Scene, cameras: dict[int, pycolmap.Camera],
               detection: colmap.PrepareOptions) -> MapFile:
    """The map file of a scene whose points are tied (`colmap.tie_database_points`).

    Args:
      scene: images with `point_ids` / `point_keypoint_index` set.
      cameras: image id -> its COLMAP camera (distortion model included).
      detection: how the scene's keypoints were detected.
    """
    records = sorted(scene.images.values(), key=lambda record: record.name)
    camera_list, camera_index, image_camera = [], {}, []
    for record in records:
        fields = camera_fields(cameras[record.image_id])
        key = json.dumps(fields, sort_keys=True)
        if key not in camera_index:
            camera_index[key] = len(camera_list)
            camera_list.append(fields)
        image_camera.append(camera_index[key])
    tie_xy, tie_point, offsets = [], [], [0]
    for record in records:
        ids = np.zeros(0, np.int64) if record.point_ids is None else record.point_ids
        index = (np.zeros(0, np.int64) if record.point_keypoint_index is None
                 else record.point_keypoint_index)
        tie_xy.append(np.asarray(record.keypoints, np.float64)[index].reshape(-1, 2))
        tie_point.append(scene.point_rows(np.asarray(ids, np.int64)))
        offsets.append(offsets[-1] + len(ids))
    return MapFile(
        detection={field: getattr(detection, field) for field in colmap.DETECTION_FIELDS},
        cameras=camera_list,
        image_names=[record.name for record in records],
        point_ids=np.asarray(scene.point_ids, np.int64),
        point_xyz=np.asarray(scene.point_xyz, np.float64).reshape(-1, 3),
        point_rgb=np.asarray(scene.point_rgb, np.uint8).reshape(-1, 3),
        image_camera=np.asarray(image_camera, np.int32),
        image_R=np.asarray([record.R for record in records], np.float64).reshape(-1, 3, 3),
        image_t=np.asarray([record.t for record in records], np.float64).reshape(-1, 3),
        tie_offsets=np.asarray(offsets, np.int64),
        tie_xy=np.concatenate(tie_xy).astype(np.float32) if tie_xy else np.zeros((0, 2), np.float32),
        tie_point=(np.concatenate(tie_point) if tie_point else np.zeros(0)).astype(np.int32),
    )


def export_model(model_dir: str | pathlib.Path, image_dir: str | pathlib.Path,
                 detection: colmap.PrepareOptions = colmap.PrepareOptions(),
                 progress=None) -> tuple[MapFile, colmap.PrepareReport]:
    """The map file of a COLMAP model and its images.

    Keypoints are detected with `detection` on every registered image and the model's
    points tied to them, as `prepare colmap` and `localize --map MODEL` do; images whose
    file is missing or unreadable are left out (listed in the report).
    """
    options = dataclasses.replace(detection, query_names=(), pairs=None)
    scene, report = colmap.build_scene(model_dir, image_dir, "map", options, progress)
    colmap.tie_database_points(scene)
    model = colmap.read_colmap_model(model_dir)
    cameras = {image_id: image.camera for image_id, image in model.images.items()}
    return from_scene(scene, cameras, detection), report


def _header_bytes(map_file: MapFile) -> np.ndarray:
    header = dict(format=FORMAT, version=VERSION, detection=map_file.detection,
                  cameras=map_file.cameras, image_names=map_file.image_names)
    return np.frombuffer(json.dumps(header).encode("utf-8"), np.uint8)


def _arrays(map_file: MapFile) -> dict[str, np.ndarray]:
    arrays = {name: getattr(map_file, name) for name in ARRAYS if name != "header"}
    arrays["header"] = _header_bytes(map_file)
    return arrays


@functools.lru_cache(maxsize=None)
def camera_param_count(model: str) -> int | None:
    """How many parameters a COLMAP camera model takes (None for an unknown model)."""
    model_id = pycolmap.CameraModelId.__members__.get(str(model))
    if model_id is None or model_id.value < 0:
        return None
    return len(pycolmap.Camera.create_from_model_id(0, model_id, 1.0, 1, 1).params)


def _check_finite(arrays: dict[str, np.ndarray], name: str, where: str) -> None:
    array = arrays[name]
    bad_rows = (~np.isfinite(array)).reshape(len(array), -1).any(axis=1)
    if bad_rows.any():
        row = int(np.flatnonzero(bad_rows)[0])
        raise MapFormatError(f"{where}: field '{name}' row {row} is not finite: "
                             f"{array[row].tolist()} ({int(bad_rows.sum())} row(s) in all)")


def _check_cameras(cameras, where: str) -> None:
    if not isinstance(cameras, list):
        raise MapFormatError(f"{where}: header field 'cameras' must be a list, got "
                             f"{type(cameras).__name__}")
    for index, camera in enumerate(cameras):
        field = f"header field 'cameras[{index}]'"
        if not isinstance(camera, dict) or sorted(camera) != sorted(CAMERA_FIELDS):
            raise MapFormatError(f"{where}: {field} {camera!r}; expected the fields "
                                 f"{CAMERA_FIELDS}")
        count = camera_param_count(camera["model"]) if isinstance(camera["model"], str) else None
        if count is None:
            raise MapFormatError(f"{where}: {field} model {camera['model']!r} is not a COLMAP "
                                 "camera model")
        for size in ("width", "height"):
            value = camera[size]
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise MapFormatError(f"{where}: {field} {size} must be a positive integer "
                                     f"(pixels), got {value!r}")
        params = camera["params"]
        if (not isinstance(params, list) or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) for v in params)):
            raise MapFormatError(f"{where}: {field} params must be a list of numbers, got "
                                 f"{params!r}")
        if len(params) != count:
            raise MapFormatError(f"{where}: {field} params has {len(params)} values; the "
                                 f"{camera['model']} model takes {count}: {params}")
        if not np.all(np.isfinite(np.asarray(params, np.float64))):
            raise MapFormatError(f"{where}: {field} params is not finite: {params}")


def validate(arrays: dict[str, np.ndarray], header: dict, where: str) -> None:
    """Raises MapFormatError (a ValueError) naming the array or field that breaks the
    format: names, dtypes and shapes, counts that agree, indices in range, finite values,
    rotations, and cameras of a known model with its number of parameters."""
    unknown = sorted(set(arrays) - set(ARRAYS))
    missing = sorted(set(ARRAYS) - set(arrays))
    if unknown or missing:
        raise MapFormatError(f"{where}: arrays {sorted(arrays)}; expected exactly "
                             f"{sorted(ARRAYS)} (unknown {unknown}, missing {missing})")
    for name, (dtype, trailing) in ARRAYS.items():
        array = arrays[name]
        if array.dtype != dtype or array.ndim != 1 + len(trailing) or array.shape[1:] != trailing:
            raise MapFormatError(f"{where}: array {name} is {array.dtype} {array.shape}; "
                                 f"expected {np.dtype(dtype).name} "
                                 f"(n, {', '.join(map(str, trailing))})".replace(", )", ")"))
    if sorted(header) != sorted(HEADER_FIELDS):
        raise MapFormatError(f"{where}: header fields {sorted(header)}; expected "
                             f"{sorted(HEADER_FIELDS)}")
    if header["format"] != FORMAT:
        raise MapFormatError(f"{where}: header format {header['format']!r}, expected {FORMAT!r}")
    if header["version"] != VERSION:
        raise MapFormatError(f"{where}: header version {header['version']!r}; this reader "
                             f"knows version {VERSION}")
    if not isinstance(header["detection"], dict) or \
            sorted(header["detection"]) != sorted(colmap.DETECTION_FIELDS):
        raise MapFormatError(f"{where}: header detection {header['detection']!r}; expected "
                             f"the fields {colmap.DETECTION_FIELDS}")
    _check_cameras(header["cameras"], where)
    names = header["image_names"]
    if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
        raise MapFormatError(f"{where}: header field 'image_names' must be a list of "
                             "non-empty strings")
    if len(set(names)) != len(names):
        repeated = sorted(n for n in set(names) if names.count(n) > 1)
        raise MapFormatError(f"{where}: header field 'image_names' repeats {repeated[:5]}")
    num_points, num_images = len(arrays["point_ids"]), len(names)
    for name in ("point_xyz", "point_rgb"):
        if len(arrays[name]) != num_points:
            raise MapFormatError(f"{where}: {name} has {len(arrays[name])} rows for "
                                 f"{num_points} points")
    if len(np.unique(arrays["point_ids"])) != num_points:
        raise MapFormatError(f"{where}: field 'point_ids' repeats an id")
    for name in ("image_camera", "image_R", "image_t"):
        if len(arrays[name]) != num_images:
            raise MapFormatError(f"{where}: {name} has {len(arrays[name])} rows for "
                                 f"{num_images} image_names")
    camera = arrays["image_camera"]
    if num_images and (camera.min() < 0 or camera.max() >= len(header["cameras"])):
        row = int(np.flatnonzero((camera < 0) | (camera >= len(header["cameras"])))[0])
        raise MapFormatError(f"{where}: field 'image_camera' row {row} is {int(camera[row])}, "
                             f"outside 0..{len(header['cameras']) - 1}")
    offsets = arrays["tie_offsets"]
    num_ties = len(arrays["tie_xy"])
    if (len(offsets) != num_images + 1 or offsets[0] != 0 or offsets[-1] != num_ties
            or np.any(np.diff(offsets) < 0)):
        raise MapFormatError(f"{where}: tie_offsets must rise from 0 to {num_ties} over "
                             f"{num_images + 1} entries, got {offsets[:5].tolist()}...")
    if len(arrays["tie_point"]) != num_ties:
        raise MapFormatError(f"{where}: tie_point has {len(arrays['tie_point'])} rows for "
                             f"{num_ties} ties")
    tie_point = arrays["tie_point"]
    if num_ties and (tie_point.min() < 0 or tie_point.max() >= num_points):
        row = int(np.flatnonzero((tie_point < 0) | (tie_point >= num_points))[0])
        raise MapFormatError(f"{where}: field 'tie_point' row {row} is {int(tie_point[row])}, "
                             f"outside 0..{num_points - 1}")
    for name in ("point_xyz", "image_R", "image_t", "tie_xy"):
        _check_finite(arrays, name, where)
    rotations = arrays["image_R"]
    if num_images:
        off = np.abs(np.einsum("nji,njk->nik", rotations, rotations) - np.eye(3)).max(axis=(1, 2))
        det = np.abs(np.linalg.det(rotations) - 1.0)
        bad = (off > ROTATION_TOLERANCE) | (det > ROTATION_TOLERANCE)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise MapFormatError(
                f"{where}: field 'image_R' row {row} is not a rotation (max |R^T R - I| = "
                f"{off[row]:.3g}, |det R - 1| = {det[row]:.3g}; tolerance "
                f"{ROTATION_TOLERANCE:g}): {rotations[row].tolist()}")


def write(path: str | pathlib.Path, map_file: MapFile) -> pathlib.Path:
    """Writes the map file atomically (a temporary file beside it, then renamed)."""
    path = pathlib.Path(path)
    arrays = _arrays(map_file)
    validate(arrays, json.loads(arrays["header"].tobytes()), str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez_compressed(stream, **arrays)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(staging, 0o666 & ~mask)      # mkstemp's file is private; the map is not
        os.replace(staging, path)
    finally:
        if os.path.exists(staging):
            os.remove(staging)
    return path


def resolve_path(path: str | pathlib.Path) -> pathlib.Path:
    """A map folder (holding `map.npz`) or the file itself -> the file."""
    path = pathlib.Path(path)
    return path / FILE_NAME if path.is_dir() else path


def is_map(path: str | pathlib.Path) -> bool:
    """Whether `path` is a map file or a folder holding one."""
    path = pathlib.Path(path)
    return (path.is_file() and path.suffix == ".npz") or (path / FILE_NAME).is_file()


def read(path: str | pathlib.Path) -> MapFile:
    """Reads and checks a map file (or the `map.npz` of a map folder)."""
    path = resolve_path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as error:
        raise MapFormatError(f"{path}: not a readable map file ({error})") from error
    if "header" not in arrays:
        raise MapFormatError(f"{path}: no header array; not an {FORMAT} file")
    try:
        header = json.loads(arrays["header"].tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MapFormatError(f"{path}: header is not UTF-8 JSON ({error})") from error
    if not isinstance(header, dict):
        raise MapFormatError(f"{path}: header is {type(header).__name__}, expected a JSON "
                             "object")
    validate(arrays, header, str(path))
    return MapFile(detection=header["detection"], cameras=header["cameras"],
                   image_names=list(header["image_names"]),
                   **{name: arrays[name] for name in ARRAYS if name != "header"})


def to_scene(map_file: MapFile, name: str = "map") -> Scene:
    """The map as a `Scene` whose images hold only their tied keypoints (tied in order).

    Keypoint colours are their 3D points' colours (the file keeps no per-keypoint colour).
    """
    records = {}
    for index, image_name in enumerate(map_file.image_names):
        xy, rows = map_file.ties(index)
        camera = map_file.camera(index)
        records[index] = ImageRecord(
            image_id=index, name=image_name,
            K=np.asarray(camera.calibration_matrix(), np.float64),
            R=map_file.image_R[index].copy(), t=map_file.image_t[index].copy(),
            width=int(camera.width), height=int(camera.height),
            keypoints=xy.astype(np.float64), colors=map_file.point_rgb[rows],
            point_ids=map_file.point_ids[rows].copy(),
            point_keypoint_index=np.arange(len(rows), dtype=np.int64))
    return Scene(name=name, point_ids=map_file.point_ids, point_xyz=map_file.point_xyz,
                 point_rgb=map_file.point_rgb, images=records, query_ids=[])
