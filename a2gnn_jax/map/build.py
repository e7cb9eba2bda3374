"""Structure from motion on a folder of photos with pycolmap: the map's COLMAP model.

Steps (all on the CPU): COLMAP SIFT extraction into a database in a work folder (one
camera for all photos, or one per photo: by default one when every photo has the same
size and EXIF camera, as one device's photos do, and one per photo otherwise, as an
internet photo collection needs), matching (every pair up to
`BuildOptions.exhaustive_max_images` photos, else each photo against its neighbours in
name order: no retrieval, no vocabulary tree), incremental mapping, and the model with
the most registered photos kept. The SIFT database lives only in the work folder; the
descriptor-free map file is made from the model afterwards (`mapfile.export_model`).
"""
from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Optional, Sequence

import cv2
import PIL.Image
import pycolmap
import tqdm
from PIL.ExifTags import Base

from a2gnn_jax.data import colmap

MATCHING = ("auto", "exhaustive", "sequential")
CAMERA_MODES = ("auto", "single", "per-image")
# EXIF orientations whose upright image swaps the stored width and height.
TRANSPOSING_ORIENTATIONS = (5, 6, 7, 8)
# Fewer photos cannot make a model worth localising against (COLMAP needs two to start).
MIN_IMAGES = 3
DATABASE_NAME = "database.db"
# Keypoints per photo below which no query can be localised: `localize` accepts a pose
# with 8 inliers at the least (MIN_INLIERS, its default acceptance rule).
MIN_KEYPOINTS = 8


@dataclasses.dataclass(frozen=True)
class BuildOptions:
    """How `run_sfm` reconstructs a folder of photos.

    Attributes:
      camera_model: a COLMAP camera model name (e.g. SIMPLE_RADIAL, PINHOLE, OPENCV).
      camera_mode: "single" (one camera for every photo: the same device and zoom),
        "per-image" (each photo its own intrinsics) or "auto" (`camera_mode_for`: single
        when every photo has the same size and EXIF camera, else per-image).
      matching: "exhaustive", "sequential" (each photo against the `sequential_overlap`
        next ones in name order, plus quadratic steps), or "auto": exhaustive up to
        `exhaustive_max_images` photos, sequential above.
      exhaustive_max_images: the "auto" switch (pairs grow as n^2: 100 photos are 4950
        pairs, about 3 min on 2 cores).
      sequential_overlap: neighbours per photo in sequential matching.
      max_num_features: COLMAP SIFT features per photo at most.
      min_model_size: the mapper keeps models of at least this many photos.
    """

    camera_model: str = "SIMPLE_RADIAL"
    camera_mode: str = "auto"
    matching: str = "auto"
    exhaustive_max_images: int = 100
    sequential_overlap: int = 10
    max_num_features: int = 8192
    min_model_size: int = MIN_IMAGES

    def __post_init__(self):
        if self.camera_model not in pycolmap.CameraModelId.__members__ or \
                self.camera_model == "INVALID":
            raise ValueError(f"BuildOptions.camera_model {self.camera_model!r} is not a COLMAP "
                             f"camera model")
        if self.camera_mode not in CAMERA_MODES:
            raise ValueError(f"BuildOptions.camera_mode must be one of {CAMERA_MODES}, got "
                             f"{self.camera_mode!r}")
        if self.matching not in MATCHING:
            raise ValueError(f"BuildOptions.matching must be one of {MATCHING}, got "
                             f"{self.matching!r}")
        for field in ("exhaustive_max_images", "sequential_overlap", "max_num_features",
                      "min_model_size"):
            if getattr(self, field) < 1:
                raise ValueError(f"BuildOptions.{field} must be >= 1, got {getattr(self, field)}")

    def camera_mode_for(self, cameras: dict[str, tuple[int, int, str]]) -> str:
        """"single" or "per-image" for photos with these `photo_camera`s (name ->
        (width, height, EXIF camera)). "auto" is single when they all agree; "single"
        is refused for photos of different sizes, which one COLMAP camera cannot hold."""
        sizes = {}
        for name, (width, height, _) in sorted(cameras.items()):
            sizes.setdefault((width, height), name)
        if self.camera_mode == "single" and len(sizes) > 1:
            (size_a, name_a), (size_b, name_b) = list(sizes.items())[:2]
            raise ValueError(f"--camera-mode single: the photos are of {len(sizes)} sizes "
                             f"({name_a} is {size_a[0]}x{size_a[1]}, {name_b} "
                             f"{size_b[0]}x{size_b[1]}); one camera cannot hold them: use "
                             f"--camera-mode per-image (or auto)")
        if self.camera_mode != "auto":
            return self.camera_mode
        return "single" if len(set(cameras.values())) <= 1 else "per-image"

    def matching_for(self, num_images: int) -> str:
        """The matching `run_sfm` uses for `num_images` photos."""
        if self.matching != "auto":
            return self.matching
        return "exhaustive" if num_images <= self.exhaustive_max_images else "sequential"


@dataclasses.dataclass
class SfmReport:
    """What `run_sfm` did, for the summary.

    Attributes:
      images: the photos given to COLMAP (readable ones); unreadable: those skipped.
      registered: names of the photos with a pose in the kept model; other_models: number
        of photos in each other (smaller) model COLMAP made.
      matching: "exhaustive" or "sequential"; seconds: stage -> wall time.
      num_points, mean_reprojection_error (px), mean_track_length: of the kept model.
      cameras: its cameras, one line each (model, size, parameters).
      camera_mode: "single" or "per-image", as extraction used it; camera_groups: the
        number of distinct (size, EXIF camera) among the photos.
    """

    images: list[str]
    unreadable: list[str]
    registered: list[str] = dataclasses.field(default_factory=list)
    other_models: list[int] = dataclasses.field(default_factory=list)
    matching: str = ""
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    num_points: int = 0
    mean_reprojection_error: float = float("nan")
    mean_track_length: float = float("nan")
    cameras: list[str] = dataclasses.field(default_factory=list)
    camera_mode: str = ""
    camera_groups: int = 0

    @property
    def unregistered(self) -> list[str]:
        registered = set(self.registered)
        return [name for name in self.images if name not in registered]


def readable_images(image_dir: pathlib.Path) -> tuple[list[str], dict[str, str]]:
    """Image files under `image_dir` (by suffix, recursive, sorted) that decode in full, and
    those that do not (name -> reason: a truncated file decodes only in part)."""
    readable, unreadable = [], {}
    for name in colmap.list_image_files(image_dir):
        try:
            colmap.check_image_complete(image_dir / name)
        except colmap.BrokenImageError:
            unreadable[name] = "truncated or corrupt image file"
            continue
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_REDUCED_GRAYSCALE_8)
        if image is not None and image.size:
            readable.append(name)
        else:
            unreadable[name] = "not a readable image"
    return readable, unreadable


def photo_camera(path: pathlib.Path) -> tuple[int, int, str]:
    """(width, height, EXIF "Make Model") of a photo as it is shown upright (EXIF
    orientation applied, as OpenCV and COLMAP read it); "" without EXIF camera tags. A
    photo Pillow cannot open (OpenCV could: `readable_images`) gets OpenCV's size."""
    try:
        with PIL.Image.open(path) as image:
            width, height = image.size
            exif = image.getexif()
    except (OSError, ValueError, SyntaxError, PIL.Image.DecompressionBombError):
        height, width = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2]
        return int(width), int(height), ""
    if exif.get(Base.Orientation) in TRANSPOSING_ORIENTATIONS:
        width, height = height, width
    device = " ".join(str(exif.get(tag, "")).strip().strip("\x00")
                      for tag in (Base.Make, Base.Model)).strip()
    return int(width), int(height), device


def check_photos(image_dir: pathlib.Path) -> tuple[list[str], dict[str, str]]:
    """The readable photos of `image_dir` and the unreadable files (name -> reason).

    Raises:
      FileNotFoundError: no such folder; ValueError: fewer than `MIN_IMAGES` readable.
    """
    if not image_dir.is_dir():
        raise FileNotFoundError(f"--images {image_dir}: no such folder")
    readable, unreadable = readable_images(image_dir)
    if len(readable) < MIN_IMAGES:
        detail = f" ({len(unreadable)} unreadable: {', '.join(list(unreadable)[:5])})" \
            if unreadable else ""
        raise ValueError(f"--images {image_dir}: {len(readable)} readable photo(s){detail}; "
                         f"a map needs at least {MIN_IMAGES}")
    return readable, unreadable


def _extract(database: pathlib.Path, image_dir: pathlib.Path, names: list[str],
             options: BuildOptions, show_progress: bool, chunk: int = 8) -> None:
    """COLMAP SIFT into the database, `chunk` photos per call (for the progress bar)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.sift.max_num_features = options.max_num_features
    mode = (pycolmap.CameraMode.SINGLE if options.camera_mode == "single"
            else pycolmap.CameraMode.PER_IMAGE)
    with tqdm.tqdm(total=len(names), desc="SIFT extraction", unit="photo",
                   disable=not show_progress) as bar:
        for start in range(0, len(names), chunk):
            part = names[start:start + chunk]
            pycolmap.extract_features(database, image_dir, image_names=part, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
            if mode == pycolmap.CameraMode.SINGLE and start == 0:
                # Later calls add their photos to the first call's camera.
                with pycolmap.Database.open(str(database)) as opened:
                    reader.existing_camera_id = opened.read_all_cameras()[0].camera_id
            bar.update(len(part))


def _match(database: pathlib.Path, matching: str, options: BuildOptions, num_images: int,
           show_progress: bool) -> None:
    pairs = (num_images * (num_images - 1) // 2 if matching == "exhaustive"
             else num_images * options.sequential_overlap)
    with tqdm.tqdm(total=1, desc=f"{matching} matching (~{pairs} pairs)", unit="stage",
                   disable=not show_progress) as bar:
        if matching == "exhaustive":
            pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = options.sequential_overlap
            pairing.loop_detection = False      # needs a vocabulary tree: retrieval
            pycolmap.match_sequential(database, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
        bar.update(1)


def _map(database: pathlib.Path, image_dir: pathlib.Path, out_dir: pathlib.Path,
         options: BuildOptions, num_images: int, show_progress: bool
         ) -> dict[int, pycolmap.Reconstruction]:
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.min_model_size = options.min_model_size
    out_dir.mkdir(parents=True, exist_ok=True)
    with tqdm.tqdm(total=num_images, desc="incremental mapping", unit="photo",
                   disable=not show_progress) as bar:
        registered = [0]

        def on_initial_pair():
            registered[0] = 2
            bar.update(2)

        def on_next_image():
            if registered[0] < num_images:      # a new model starts counting again
                registered[0] += 1
                bar.update(1)
        return pycolmap.incremental_mapping(database, image_dir, out_dir, options=pipeline,
                                            initial_image_pair_callback=on_initial_pair,
                                            next_image_callback=on_next_image)


def run_sfm(image_dir: pathlib.Path, names: Sequence[str], unreadable: Sequence[str],
            work_dir: pathlib.Path, options: BuildOptions = BuildOptions(),
            show_progress: bool = True) -> tuple[pycolmap.Reconstruction, SfmReport]:
    """Reconstructs the photos `names` of `image_dir`; the database goes to `work_dir`.

    Returns:
      the model with the most registered photos and the report.
    Raises:
      ValueError: no model (the photos did not register: too little overlap or texture).
    """
    colmap.quiet_pycolmap()
    names = sorted(names)
    cameras = {name: photo_camera(image_dir / name) for name in names}
    options = dataclasses.replace(options, camera_mode=options.camera_mode_for(cameras))
    report = SfmReport(images=list(names), unreadable=list(unreadable),
                       matching=options.matching_for(len(names)),
                       camera_mode=options.camera_mode,
                       camera_groups=len(set(cameras.values())))
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / DATABASE_NAME
    if database.exists():
        database.unlink()

    start = time.perf_counter()
    _extract(database, image_dir, names, options, show_progress)
    report.seconds["extraction"] = time.perf_counter() - start
    start = time.perf_counter()
    _match(database, report.matching, options, len(names), show_progress)
    report.seconds["matching"] = time.perf_counter() - start
    start = time.perf_counter()
    models = _map(database, image_dir, work_dir / "sparse", options, len(names), show_progress)
    report.seconds["mapping"] = time.perf_counter() - start

    if not models:
        raise ValueError(f"--images {image_dir}: the {len(names)} photos did not register into "
                         f"any model of {options.min_model_size} or more photos (too little "
                         f"overlap or texture between them, or too few photos)")
    sizes = sorted(((model.num_reg_images(), index) for index, model in models.items()),
                   reverse=True)
    best = models[sizes[0][1]]
    report.other_models = [size for size, _ in sizes[1:]]
    report.registered = sorted(best.images[image_id].name for image_id in best.reg_image_ids())
    report.num_points = best.num_points3D()
    report.mean_reprojection_error = float(best.compute_mean_reprojection_error())
    report.mean_track_length = float(best.compute_mean_track_length())
    report.cameras = [f"{camera.model.name} {camera.width}x{camera.height} "
                      f"{camera.params_info}: "
                      + ", ".join(f"{value:.6g}" for value in camera.params)
                      for camera in best.cameras.values()]
    return best, report


def summary_lines(report: SfmReport) -> list[str]:
    """The human-readable summary of a reconstruction."""
    total = len(report.images) + len(report.unreadable)
    lines = [
        f"registered {len(report.registered)} / {total} photos ({report.matching} matching); "
        f"{report.num_points} 3D points, mean reprojection error "
        f"{report.mean_reprojection_error:.3f} px, mean track length "
        f"{report.mean_track_length:.2f}",
        "time: " + ", ".join(f"{stage} {seconds:.1f} s"
                             for stage, seconds in report.seconds.items()),
    ]
    if report.camera_mode:
        lines.append(f"camera mode: {report.camera_mode} ({report.camera_groups} distinct "
                     f"photo size(s) and EXIF camera(s) among the photos)")
    shown = report.cameras[:3]
    lines += [f"camera: {line}" for line in shown]
    if len(report.cameras) > len(shown):
        lines.append(f"... {len(report.cameras) - len(shown)} more cameras")
    if report.unreadable:
        lines.append(f"skipped {len(report.unreadable)} unreadable file(s): "
                     f"{', '.join(report.unreadable[:10])}")
    unregistered = report.unregistered
    if unregistered:
        lines.append(f"not registered ({len(unregistered)}): {', '.join(unregistered[:10])}"
                     + (" ..." if len(unregistered) > 10 else ""))
    if report.other_models:
        lines.append(f"other, smaller models left out (photos each): {report.other_models}")
    return lines


def binary_model_bytes(model_dir: pathlib.Path) -> int:
    """Total size of a model's cameras / images / points3D .bin files."""
    return sum((model_dir / f"{stem}.bin").stat().st_size
               for stem in ("cameras", "images", "points3D")
               if (model_dir / f"{stem}.bin").is_file())


def database_counts(database: pathlib.Path) -> dict[str, int]:
    """Images, keypoints and descriptors held in a COLMAP database (for the size table)."""
    with pycolmap.Database.open(str(database)) as opened:
        images = opened.read_all_images()
        keypoints = sum(opened.num_keypoints_for_image(image.image_id) for image in images)
        descriptors = sum(opened.num_descriptors_for_image(image.image_id) for image in images)
    return dict(images=len(images), keypoints=int(keypoints), descriptors=int(descriptors))


def held_out_names(names: Sequence[str], every: Optional[int]) -> list[str]:
    """Every `every`-th photo by name (positions 0, every, ...), as `--query-every`."""
    return [] if not every else colmap.every_nth_query(list(names), every)

