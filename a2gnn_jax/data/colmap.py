"""A `Scene` from the user's own COLMAP reconstruction (model + images).

The recipe follows the one that built the released GoMatch/DGC-GNN files (and the shared
`released_format/fox` fixture): every registered image is both a database image and a
candidate query; its `observed_point_ids` are the model's 3D points it observes; 2D
keypoints are freshly detected SIFT keypoints (not COLMAP's own, which would make the
ground truth trivial) with the RGB colour of the pixel under them; queries retrieve
database images by co-visibility in the model or from an hloc-style pairs file. Tying
database points to detections is the reader's job (`data.gomatch_format`), as in the
reference loader.

Two choices differ from the released files by default, both switchable back:
- Pixel convention. COLMAP's intrinsics place the centre of the top-left pixel at
  (0.5, 0.5); OpenCV's keypoints place it at (0, 0). `pixel_convention="colmap"` (default)
  moves detections into COLMAP's convention so they agree with the model's K; "opencv"
  keeps OpenCV's raw keypoints, as the released files do. For OpenCV SIFT the move is
  +0.25 px, not +0.5: OpenCV SIFT detects on a 2x-upsampled image and halves the
  coordinates without undoing the upsampling's quarter-pixel offset, so its keypoints sit
  +0.25 px from the true location in its own convention (measured on synthetic blobs, and
  on the fox scene against COLMAP's projections: -0.24 px raw, see the tests).
- Lens distortion. `undistort=True` (default) maps keypoints through the camera model to
  the pinhole K (f, cx, cy), so K, keypoints and poses agree; `undistort=False` ignores the
  distortion terms, as the released files do.
Colours are always read at the detected (distorted) location, at the pixel that contains
it: `floor` of the coordinates in the chosen convention (in the "opencv" convention this is
the reference tool's truncation `int(x)`).

Its length is the whole COLMAP-to-`Scene` recipe (reading, detection, tying, retrieval,
the recorded detection options) in one place, so a dataset prepared here and a map
prepared in memory by `localize` cannot tie points differently.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Callable, Iterable, Optional, Sequence

import cv2
import numpy as np
import PIL.Image
import pycolmap

from a2gnn_jax.data.records import ImageRecord, Scene
from a2gnn_jax.data.samples import align_database_points

PIXEL_CONVENTIONS = ("colmap", "opencv")
# OpenCV SIFT keypoint -> COLMAP pixel convention: +0.5 for the convention, -0.25 for
# OpenCV's upsampling offset (module docstring).
OPENCV_SIFT_TO_COLMAP = 0.25
FEATURES = ("sift", "colmap-sift")
# COLMAP's focal-length prior for images without EXIF data, times max(width, height).
DEFAULT_FOCAL_FACTOR = 1.2
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


@dataclasses.dataclass(frozen=True)
class PrepareOptions:
    """How `build_scene` turns a COLMAP model into a `Scene`.

    Attributes:
      query_every: every n-th registered image, sorted by name (positions 0, n, 2n, ...),
        is a query; used when neither `query_names` nor `pairs` are given.
      query_names: explicit query image names (COLMAP names), in query order.
      topk: at most this many database images per query.
      features: "sift" (OpenCV SIFT, as the released files) or "colmap-sift" (pycolmap).
      max_keypoints: keep at most this many keypoints per image (highest response for
        OpenCV; COLMAP's first ones otherwise).
      pairs: query name -> ranked database names (hloc pairs file); replaces the
        co-visibility ranking, and gives the queries when `query_names` is None.
      pixel_convention: "colmap" (keypoints moved into COLMAP's convention, matching the
        model's K) or "opencv" (OpenCV's raw keypoints, as the released files).
      undistort: map keypoints to the pinhole K through the camera model.
    """

    query_every: int = 8
    query_names: Optional[tuple[str, ...]] = None
    topk: int = 10
    features: str = "sift"
    max_keypoints: int = 1024
    pairs: Optional[dict[str, list[str]]] = None
    pixel_convention: str = "colmap"
    undistort: bool = True

    def __post_init__(self):
        if self.query_every < 1:
            raise ValueError(f"PrepareOptions.query_every must be >= 1, got {self.query_every}")
        if self.topk < 1:
            raise ValueError(f"PrepareOptions.topk must be >= 1, got {self.topk}")
        if self.max_keypoints < 1:
            raise ValueError(f"PrepareOptions.max_keypoints must be >= 1, got {self.max_keypoints}")
        if self.features not in FEATURES:
            raise ValueError(f"PrepareOptions.features must be one of {FEATURES}, "
                             f"got {self.features!r}")
        if self.pixel_convention not in PIXEL_CONVENTIONS:
            raise ValueError(f"PrepareOptions.pixel_convention must be one of {PIXEL_CONVENTIONS}, "
                             f"got {self.pixel_convention!r}")


@dataclasses.dataclass
class ModelImage:
    """A registered image of a COLMAP model, as read from it.

    Attributes:
      image_id, name: COLMAP id and name (path relative to the image directory).
      camera: the pycolmap camera (model and distortion parameters).
      K: (3, 3) pinhole intrinsics of the camera (its focal lengths and principal point).
      R: (3, 3), t: (3,) world-to-camera pose, `x_cam = R @ X + t`.
      observed_point_ids: (o,) int64 3D point ids, unique, in keypoint order.
      observed_xy: (o, 2) float64 COLMAP keypoint (pixels, COLMAP convention, distorted)
        of each observed point (its first observation in this image).
    """

    image_id: int
    name: str
    camera: pycolmap.Camera
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    observed_point_ids: np.ndarray
    observed_xy: np.ndarray


@dataclasses.dataclass
class ColmapModel:
    """The registered images and 3D points of a COLMAP reconstruction.

    Attributes:
      images: image_id -> ModelImage, registered images only.
      unregistered_names: names of images present in the model without a pose.
      point_ids: (P,) int64; point_xyz: (P, 3) float64; point_rgb: (P, 3) uint8;
      point_error: (P,) float64 mean reprojection error in pixels.
    """

    images: dict[int, ModelImage]
    unregistered_names: list[str]
    point_ids: np.ndarray
    point_xyz: np.ndarray
    point_rgb: np.ndarray
    point_error: np.ndarray


@dataclasses.dataclass
class PrepareReport:
    """What `build_scene` did, for the summary the CLI prints.

    Attributes:
      missing_images: names of registered images whose file is missing or unreadable
        (left out of the scene).
      broken_images: name -> reason, for registered images whose file is truncated or
        corrupt (left out of the scene).
      unregistered_images: image files under the image directory, or images of the model,
        that have no pose in the model (ignored).
      dropped_queries: name -> reason, for requested queries that could not be used.
      unknown_pair_names: names in the pairs file that are not usable images.
      keypoints_per_image: image_id -> number of unique keypoints.
    """

    missing_images: list[str] = dataclasses.field(default_factory=list)
    broken_images: dict[str, str] = dataclasses.field(default_factory=dict)
    unregistered_images: list[str] = dataclasses.field(default_factory=list)
    dropped_queries: dict[str, str] = dataclasses.field(default_factory=dict)
    unknown_pair_names: list[str] = dataclasses.field(default_factory=list)
    keypoints_per_image: dict[int, int] = dataclasses.field(default_factory=dict)


def quiet_pycolmap() -> None:
    """Silences pycolmap's per-call info log (it announces every SIFT extractor)."""
    pycolmap.logging.minloglevel = 2


def read_colmap_model(model_dir: str | pathlib.Path) -> ColmapModel:
    """Reads a COLMAP model directory (cameras, images, points3D in .bin or .txt)."""
    model_dir = pathlib.Path(model_dir)
    if not model_dir.is_dir():
        raise FileNotFoundError(f"COLMAP model directory {model_dir} does not exist")
    try:
        reconstruction = pycolmap.Reconstruction(str(model_dir))
    except Exception as error:  # pycolmap raises bare RuntimeErrors (or ValueErrors) here
        raise ValueError(f"{model_dir}: not a readable COLMAP model ({error})") from error

    images = {}
    unregistered = []
    for image_id, image in sorted(reconstruction.images.items()):
        if not image.has_pose:
            unregistered.append(image.name)
            continue
        observed_ids, observed_xy, seen = [], [], set()
        for point2d in image.points2D:
            if point2d.has_point3D() and point2d.point3D_id not in seen:
                seen.add(point2d.point3D_id)
                observed_ids.append(point2d.point3D_id)
                observed_xy.append(point2d.xy)
        pose = image.cam_from_world()
        camera = reconstruction.cameras[image.camera_id]
        images[int(image_id)] = ModelImage(
            image_id=int(image_id),
            name=image.name,
            camera=camera,
            K=np.asarray(camera.calibration_matrix(), dtype=np.float64),
            R=np.asarray(pose.rotation.matrix(), dtype=np.float64),
            t=np.asarray(pose.translation, dtype=np.float64),
            observed_point_ids=np.asarray(observed_ids, dtype=np.int64),
            observed_xy=np.asarray(observed_xy, dtype=np.float64).reshape(-1, 2),
        )
    if not images:
        raise ValueError(f"{model_dir}: the COLMAP model has no registered image")

    point_ids = np.asarray(sorted(reconstruction.points3D), dtype=np.int64)
    points = [reconstruction.points3D[int(i)] for i in point_ids]
    return ColmapModel(
        images=images,
        unregistered_names=unregistered,
        point_ids=point_ids,
        point_xyz=np.asarray([p.xyz for p in points], dtype=np.float64).reshape(-1, 3),
        point_rgb=np.asarray([p.color for p in points], dtype=np.uint8).reshape(-1, 3),
        point_error=np.asarray([p.error for p in points], dtype=np.float64),
    )


def detect_opencv_sift(gray: np.ndarray, max_keypoints: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT, `nfeatures=max_keypoints`, default parameters.

    Args:
      gray: (H, W) uint8 greyscale image.
    Returns:
      keypoints (n, 2) float64 (x, y) in OpenCV's convention (top-left pixel centre at
      (0, 0)), in OpenCV's order; descriptors (n, 128) float32; n <= max_keypoints (OpenCV
      may return more on response ties: the strongest are kept, in their original order).
    """
    sift = cv2.SIFT_create(nfeatures=max_keypoints)
    cv_keypoints, descriptors = sift.detectAndCompute(gray, None)
    keypoints = np.asarray([kp.pt for kp in cv_keypoints], dtype=np.float64).reshape(-1, 2)
    descriptors = (np.zeros((0, 128), np.float32) if descriptors is None
                   else np.asarray(descriptors, dtype=np.float32))
    if len(keypoints) > max_keypoints:
        response = np.asarray([kp.response for kp in cv_keypoints])
        keep = np.sort(np.argsort(-response, kind="stable")[:max_keypoints])
        keypoints, descriptors = keypoints[keep], descriptors[keep]
    return keypoints, descriptors


def detect_colmap_sift(gray: np.ndarray, max_keypoints: int) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's SIFT through pycolmap (CPU), `max_num_features=max_keypoints`.

    Args:
      gray: (H, W) uint8 greyscale image.
    Returns:
      keypoints (n, 2) float64 (x, y) in COLMAP's convention (top-left pixel centre at
      (0.5, 0.5)); descriptors (n, 128) float32 (COLMAP's uint8 values); n <= max_keypoints
      (COLMAP's cap is per location, each may get several orientations: the first
      `max_keypoints` are kept).
    """
    options = pycolmap.FeatureExtractionOptions()
    options.use_gpu = False
    options.sift.max_num_features = max_keypoints
    extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)
    colmap_keypoints, colmap_descriptors = extractor.extract_from_uint8_array(
        np.ascontiguousarray(gray))
    keypoints = np.asarray(pycolmap.keypoints_to_matrix(colmap_keypoints),
                           dtype=np.float64).reshape(-1, 4)[:, :2]
    descriptors = np.asarray(colmap_descriptors.data, dtype=np.float32).reshape(-1, 128)
    return keypoints[:max_keypoints], descriptors[:max_keypoints]


def keypoint_colors(rgb: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """RGB of the pixel containing each keypoint.

    Args:
      rgb: (H, W, 3) uint8 image.
      keypoints: (n, 2) pixels in a convention where pixel (i, j) spans [j, j+1) x [i, i+1)
        (COLMAP's; for OpenCV coordinates this is the reference tool's truncation).
    Returns:
      (n, 3) uint8.
    """
    height, width = rgb.shape[:2]
    cols = np.clip(np.floor(keypoints[:, 0]).astype(np.int64), 0, width - 1)
    rows = np.clip(np.floor(keypoints[:, 1]).astype(np.int64), 0, height - 1)
    return rgb[rows, cols].astype(np.uint8)


def undistort_keypoints(camera: pycolmap.Camera, keypoints: np.ndarray) -> np.ndarray:
    """Maps distorted pixels to the pixels of the camera's pinhole K (same f, cx, cy).

    Args:
      keypoints: (n, 2) pixels, in the convention of the camera's principal point.
    Returns:
      (n, 2) float64 `K @ cam_from_img(keypoints)`.
    """
    if len(keypoints) == 0:
        return np.zeros((0, 2), np.float64)
    normalised = np.asarray(camera.cam_from_img(np.asarray(keypoints, dtype=np.float64)),
                            dtype=np.float64)
    if not np.all(np.isfinite(normalised)):
        raise ValueError(f"camera {camera.camera_id} ({camera.model.name}): keypoints outside "
                         f"the domain of its distortion model")
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    return normalised @ K[:2, :2].T + K[:2, 2]


def unique_keypoints(keypoints: np.ndarray, *per_keypoint: np.ndarray
                     ) -> tuple[np.ndarray, ...]:
    """Removes exact duplicate keypoints (SIFT gives one per orientation).

    Keypoints come out sorted lexicographically by (x, y), the other arrays taken at each
    keypoint's first occurrence: what the reference loader's `np.unique` does on load.
    """
    unique, first = np.unique(keypoints, axis=0, return_index=True)
    return (unique,) + tuple(array[first] for array in per_keypoint)


def covisibility_ranking(observed: dict[int, np.ndarray], names: dict[int, str],
                         query_id: int, candidates: Iterable[int], topk: int
                         ) -> tuple[np.ndarray, list[float]]:
    """Database images ranked by the number of 3D points they share with the query.

    Ties are broken by image name; images sharing no point and the query itself are left
    out. Returns the top `topk` image ids (int64) and, for each, the shared count divided
    by the query's number of observed points (the released files' `ovs`).
    """
    query_points = observed[query_id]
    scored = []
    for image_id in candidates:
        if image_id == query_id:
            continue
        shared = len(np.intersect1d(query_points, observed[image_id], assume_unique=True))
        if shared > 0:
            scored.append((-shared, names[image_id], image_id))
    scored.sort()
    top = scored[:topk]
    ranked = np.asarray([image_id for _, _, image_id in top], dtype=np.int64)
    overlaps = [-negative / len(query_points) for negative, _, _ in top]
    return ranked, overlaps


# The detection settings a prepared scene was made with, beside its keypoint file, so
# that images localised against it later get their keypoints the same way.
DETECTION_FIELDS = ("features", "max_keypoints", "pixel_convention", "undistort")


def detection_options_path(keypoint_file: str | pathlib.Path) -> pathlib.Path:
    """`desc_cache/<kind>/<scene>.npy` -> `desc_cache/<kind>/<scene>.detection.json`."""
    keypoint_file = pathlib.Path(keypoint_file)
    return keypoint_file.with_name(keypoint_file.stem + ".detection.json")


def write_detection_options(keypoint_file: str | pathlib.Path, options: PrepareOptions
                            ) -> pathlib.Path:
    """Records `options`' detection fields beside a scene's keypoint file."""
    path = detection_options_path(keypoint_file)
    fields = {field: getattr(options, field) for field in DETECTION_FIELDS}
    path.write_text(json.dumps(fields, indent=2) + "\n")
    return path


def read_detection_options(keypoint_file: str | pathlib.Path) -> Optional[dict]:
    """The detection fields recorded beside a keypoint file, or None when there are none
    (released datasets)."""
    path = detection_options_path(keypoint_file)
    if not path.is_file():
        return None
    try:
        fields = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable detection settings ({error})") from error
    unknown = sorted(set(fields) - set(DETECTION_FIELDS)) if isinstance(fields, dict) else None
    if unknown is None or unknown:
        raise ValueError(f"{path}: expected a JSON object with fields {DETECTION_FIELDS}, "
                         f"got {fields!r}")
    return fields


def read_name_list(path: str | pathlib.Path) -> list[str]:
    """Image names, one per line; blank lines and `#` comments skipped, order kept."""
    names = []
    for line in pathlib.Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    return names


def read_pairs(path: str | pathlib.Path) -> dict[str, list[str]]:
    """An hloc pairs file, `query_name db_name` per line, ranked best first.

    Returns query name -> database names in file order (repeats removed); queries in
    order of first appearance.
    """
    path = pathlib.Path(path)
    pairs: dict[str, list[str]] = {}
    for line_number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(f"{path}:{line_number}: a pairs line must be 'query_name db_name', "
                             f"got {line!r}")
        query, database = fields
        ranked = pairs.setdefault(query, [])
        if database not in ranked:
            ranked.append(database)
    return pairs


def every_nth_query(names: Sequence[str], every: int) -> list[str]:
    """The names at positions 0, every, 2 * every, ... of the sorted names."""
    return sorted(names)[::every]


def list_image_files(image_dir: pathlib.Path) -> list[str]:
    """Image files under `image_dir` (recursive), as paths relative to it, sorted."""
    return sorted(str(path.relative_to(image_dir)).replace("\\", "/")
                  for path in image_dir.rglob("*")
                  if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)


def pinhole_prior_camera(width: int, height: int, focal: Optional[float] = None
                         ) -> pycolmap.Camera:
    """A SIMPLE_PINHOLE camera for an image without known intrinsics.

    The focal length defaults to COLMAP's prior for images without EXIF data,
    1.2 * max(width, height); the principal point is the image centre (w / 2, h / 2) in
    COLMAP's pixel convention.
    """
    if width < 1 or height < 1:
        raise ValueError(f"pinhole_prior_camera: image size must be positive, got "
                         f"{width}x{height}")
    focal = DEFAULT_FOCAL_FACTOR * max(width, height) if focal is None else float(focal)
    if not focal > 0:
        raise ValueError(f"pinhole_prior_camera: focal length must be positive, got {focal}")
    return pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(width), height=int(height),
                           params=[focal, width / 2, height / 2])


class BrokenImageError(ValueError):
    """An image file that is truncated or cannot be decoded in full."""


def check_image_complete(path: pathlib.Path) -> None:
    """Refuses a truncated or corrupt image file by decoding it in full with Pillow, which
    raises where OpenCV only warns and returns the rows it could read.

    A format Pillow does not know is left to OpenCV.

    Raises:
      BrokenImageError: naming the file and the decoder's reason.
    """
    try:
        with PIL.Image.open(path) as image:
            image.load()
    except PIL.UnidentifiedImageError:
        return
    except (OSError, SyntaxError, ValueError, PIL.Image.DecompressionBombError) as error:
        raise BrokenImageError(f"{path}: truncated or corrupt image file ({error})") from error


def detect_image(path: str | pathlib.Path, camera: pycolmap.Camera, options: PrepareOptions
                 ) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Keypoints of one image as the scenes of `build_scene` hold them.

    Detection with `options.features` (at most `options.max_keypoints`), coordinates in
    `options.pixel_convention`, undistorted through `camera` when `options.undistort`
    (and the camera has distortion), duplicates removed.

    Returns:
      keypoints (n, 2) float64 pixels sorted by (x, y), colours (n, 3) uint8 (read at the
      detected location), descriptors (n, 128) float32; None when the file is missing or
      unreadable.
    Raises:
      BrokenImageError: the file is truncated or corrupt (`check_image_complete`).
      ValueError: the image size differs from the camera's.
    """
    path = pathlib.Path(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if bgr is None:
        return None
    check_image_complete(path)
    height, width = bgr.shape[:2]
    if (width, height) != (camera.width, camera.height):
        raise ValueError(f"{path}: image is {width}x{height} but its camera {camera.camera_id} "
                         f"in the model is {camera.width}x{camera.height} (wrong --images "
                         f"directory, e.g. undistorted images for a distorted model?)")
    if options.features == "sift":
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        keypoints, descriptors = detect_opencv_sift(gray, options.max_keypoints)
        shift_to_convention = (OPENCV_SIFT_TO_COLMAP if options.pixel_convention == "colmap"
                               else 0.0)
    else:
        # COLMAP's own grey conversion, so the keypoints equal those its database would hold.
        gray = pycolmap.Bitmap.read(str(path), False).to_array()
        keypoints, descriptors = detect_colmap_sift(gray, options.max_keypoints)
        shift_to_convention = 0.0 if options.pixel_convention == "colmap" else -0.5
    keypoints = keypoints + shift_to_convention
    colors = keypoint_colors(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), keypoints)
    if options.undistort and not camera.is_undistorted():
        keypoints = undistort_keypoints(camera, keypoints)
    return unique_keypoints(keypoints, colors, descriptors)


def tie_database_points(scene: Scene) -> None:
    """Ties each image's observed points to its keypoints, in place, as the reader does.

    Sets `point_ids` / `point_keypoint_index` of every image with `observed_point_ids`
    by mutual nearest neighbours in pixels (`samples.align_database_points`), so a scene
    from `build_scene` is used in memory exactly as it would be after writing it in the
    released format and reading it back with `data.gomatch_format`.
    """
    for record in scene.images.values():
        if record.observed_point_ids is None:
            continue
        observed = np.asarray(record.observed_point_ids, np.int64)
        xyz = scene.point_xyz[scene.point_rows(observed)]
        keypoint_index, observed_index = align_database_points(
            np.asarray(record.keypoints, np.float64), record.K, record.R, record.t, xyz)
        record.point_ids = observed[observed_index]
        record.point_keypoint_index = keypoint_index


def _choose_queries(model: ColmapModel, available: dict[str, int], options: PrepareOptions,
                    report: PrepareReport) -> list[int]:
    """Query image ids in query order; requested but unusable ones go to the report."""
    registered = {image.name for image in model.images.values()}
    if options.query_names is not None:
        requested = list(dict.fromkeys(options.query_names))
    elif options.pairs is not None:
        requested = list(options.pairs)
    else:
        requested = every_nth_query(list(registered), options.query_every)
    query_ids = []
    for name in requested:
        if name not in registered:
            report.dropped_queries[name] = "not registered in the model"
        elif name not in available:
            report.dropped_queries[name] = report.broken_images.get(
                name, "image file missing or unreadable")
        else:
            query_ids.append(available[name])
    return query_ids


def build_scene(model_dir: str | pathlib.Path, image_dir: str | pathlib.Path, scene_name: str,
                options: PrepareOptions = PrepareOptions(),
                progress: Optional[Callable[[Iterable], Iterable]] = None
                ) -> tuple[Scene, PrepareReport]:
    """Builds a `Scene` from a COLMAP model and its images.

    Every registered image whose file can be read becomes an `ImageRecord` (database
    image); the chosen queries additionally get `topk`. `point_ids` and
    `point_keypoint_index` stay None: the reader ties points to detections on load.

    Args:
      model_dir: COLMAP model (cameras, images, points3D).
      image_dir: directory the model's image names are relative to.
      scene_name: the scene's id in the written dataset.
      options: see `PrepareOptions`.
      progress: optional wrapper around the per-image loop (e.g. `tqdm.tqdm`).
    Returns:
      the scene and a `PrepareReport`.
    """
    image_dir = pathlib.Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"image directory {image_dir} does not exist")
    model = read_colmap_model(model_dir)
    report = PrepareReport()
    registered_names = {image.name for image in model.images.values()}
    report.unregistered_images = sorted(
        set(model.unregistered_names)
        | {name for name in list_image_files(image_dir) if name not in registered_names})

    ordered = sorted(model.images.values(), key=lambda image: image.name)
    records: dict[int, ImageRecord] = {}
    for model_image in (progress(ordered) if progress is not None else ordered):
        try:
            detected = detect_image(image_dir / model_image.name, model_image.camera, options)
        except BrokenImageError as error:
            report.broken_images[model_image.name] = str(error)
            continue
        if detected is None:
            report.missing_images.append(model_image.name)
            continue
        keypoints, colors, descriptors = detected
        records[model_image.image_id] = ImageRecord(
            image_id=model_image.image_id,
            name=model_image.name,
            K=model_image.K.copy(),
            R=model_image.R.copy(),
            t=model_image.t.copy(),
            width=int(model_image.camera.width),
            height=int(model_image.camera.height),
            keypoints=keypoints,
            colors=colors,
            descriptors=descriptors,
            observed_point_ids=model_image.observed_point_ids.copy(),
        )
        report.keypoints_per_image[model_image.image_id] = len(keypoints)

    available = {record.name: image_id for image_id, record in records.items()}
    query_ids = []
    for query_id in _choose_queries(model, available, options, report):
        topk = _rank_database(model, records, available, query_id, options, report)
        if len(topk) == 0:
            report.dropped_queries[records[query_id].name] = "no database image"
            continue
        records[query_id].topk = topk
        query_ids.append(query_id)
    report.unknown_pair_names = sorted(set(report.unknown_pair_names))

    scene = Scene(name=scene_name, point_ids=model.point_ids, point_xyz=model.point_xyz,
                  point_rgb=model.point_rgb, images=records, query_ids=query_ids)
    return scene, report


def _rank_database(model: ColmapModel, records: dict[int, ImageRecord],
                   available: dict[str, int], query_id: int, options: PrepareOptions,
                   report: PrepareReport) -> np.ndarray:
    """The query's ranked database image ids: from the pairs file, else by co-visibility."""
    query_name = records[query_id].name
    if options.pairs is not None:
        ranked = []
        for name in options.pairs.get(query_name, []):
            if name not in available:
                report.unknown_pair_names.append(name)
            elif name != query_name:
                ranked.append(available[name])
        return np.asarray(ranked[:options.topk], dtype=np.int64)
    observed = {image_id: image.observed_point_ids for image_id, image in model.images.items()}
    names = {image_id: image.name for image_id, image in model.images.items()}
    ranked, _ = covisibility_ranking(observed, names, query_id, sorted(records), options.topk)
    return ranked
