"""The query side of `localize`: a photo's name in the outputs, its intrinsics and its
keypoints (steps 1 and 2 of the package docstring), ready to match (`QueryImage`)."""
from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Optional

import cv2
import numpy as np
import pycolmap

from a2gnn_jax.network import geometry
from a2gnn_jax.data import colmap
from a2gnn_jax.data import exif
from a2gnn_jax.data.samples import EVAL_NPTS
from a2gnn_jax.map.database import MIN_POINTS, LocalizationMap, colors_to_unit_range
from a2gnn_jax.inference import focal as focal_lib


def unwritable_name_reason(name: str) -> str:
    """Why a query name cannot go into the pose file ("" when it can)."""
    if any(character.isspace() for character in name):
        return "name contains white space, which the hloc pose format cannot hold"
    return ""


class QueryFailure(Exception):
    """A query that cannot be localised; the message is the reason written out."""


@dataclasses.dataclass
class QueryImage:
    """A query image ready to match (M keypoints).

    Attributes:
      name: the name written to the pose file.
      map_name: the name of the same image in the map, if it is one (its intrinsics were
        used; it is left out of its own database).
      K: (3, 3) float64 pinhole intrinsics of the keypoints.
      intrinsics: where K came from ("map", "--focal", "exif (...)", "map camera ...",
        "estimated (f=...)", "prior 1.2*max(w,h)"; package doc, step 2).
      pts2d: (M, 2) float32 bearing vectors; color2d: (M, 3) float32 in [-1, 1].
      image_size: (width, height) in pixels.
      prior_focal: K's focal is COLMAP's prior, no source gave one (`localize_query`
        estimates it).
    """

    name: str
    map_name: Optional[str]
    K: np.ndarray
    intrinsics: str
    pts2d: np.ndarray
    color2d: np.ndarray
    image_size: tuple[int, int] = (0, 0)
    prior_focal: bool = False

    @property
    def num_keypoints(self) -> int:
        return len(self.pts2d)

    def pixels(self, index: Optional[np.ndarray] = None) -> np.ndarray:
        """(P, 2) float64 keypoints in pixels of K (undistorted), those of `index` or all."""
        bearings = self.pts2d if index is None else self.pts2d[index]
        return bearings.astype(np.float64) @ self.K[:2, :2].T + self.K[:2, 2]

    def with_focal(self, focal: float, intrinsics: str) -> "QueryImage":
        """The same keypoints under a pinhole K of another focal length (same principal
        point), with the bearing vectors that K gives them."""
        K = self.K.copy()
        K[0, 0] = K[1, 1] = focal
        bearings = (self.pixels() - K[:2, 2]) / focal
        return dataclasses.replace(self, K=K, intrinsics=intrinsics, prior_focal=False,
                                   pts2d=bearings.astype(np.float32))


def query_name(path: pathlib.Path, image_root: Optional[pathlib.Path]) -> str:
    """The image's path relative to the map's image folder when it lies under it (the
    name COLMAP and the pairs files use), else the path as given."""
    if image_root is not None:
        # Absolute paths first: an image folder of symbolic links is still that folder.
        for inside, root in ((pathlib.Path(os.path.abspath(path)),
                              pathlib.Path(os.path.abspath(image_root))),
                             (path.resolve(), image_root.resolve())):
            try:
                return inside.relative_to(root).as_posix()
            except ValueError:
                continue
    return path.as_posix()


def image_size(path: pathlib.Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise QueryFailure("image file missing or unreadable")
    return int(image.shape[1]), int(image.shape[0])


PRIOR_INTRINSICS = f"prior {colmap.DEFAULT_FOCAL_FACTOR:g}*max(w,h)"


def query_camera(path: pathlib.Path, localization_map: LocalizationMap,
                 map_name: Optional[str], focal: Optional[float] = None,
                 map_camera_by_size: bool = True) -> tuple[pycolmap.Camera, str, bool]:
    """The query's camera by the precedence of the package doc (step 2, a-d).

    Returns:
      the camera, where it came from (the status table's `intrinsics`), and whether its
      focal is COLMAP's prior (no source gave one: to be estimated).
    """
    if map_name is not None:
        return localization_map.cameras[map_name], "map", False
    width, height = image_size(path)
    if focal is not None:
        return colmap.pinhole_prior_camera(width, height, focal), "--focal", False
    from_exif = exif.focal_from_exif(path, width, height)
    if from_exif is not None:
        return (colmap.pinhole_prior_camera(width, height, from_exif.focal_px),
                f"exif ({from_exif.source})", False)
    note = ""
    if map_camera_by_size:
        camera, note = focal_lib.map_camera_of_size(localization_map.cameras, width, height)
        if camera is not None:
            return camera, note, False
    intrinsics = PRIOR_INTRINSICS + (f" ({note})" if note else "")
    return colmap.pinhole_prior_camera(width, height), intrinsics, True


def prepare_query(path: str | pathlib.Path, localization_map: LocalizationMap,
                  focal: Optional[float] = None, max_points: int = EVAL_NPTS[1],
                  seed: int = 0, map_camera_by_size: bool = True) -> QueryImage:
    """Detects the query's keypoints as the map's and gives it intrinsics
    (`query_camera`; a prior focal is estimated later, by `localize_query`).

    Raises:
      QueryFailure: unreadable image, image size unlike its camera in the map, or fewer
        keypoints than the network needs.
    """
    path = pathlib.Path(path)
    name = query_name(path, localization_map.image_root)
    map_name = localization_map.find_camera_name(name)
    camera, intrinsics, prior_focal = query_camera(path, localization_map, map_name, focal,
                                                   map_camera_by_size)
    try:
        detected = colmap.detect_image(path, camera, localization_map.detection)
    except ValueError as error:
        raise QueryFailure(str(error)) from error
    if detected is None:
        raise QueryFailure("image file missing or unreadable")
    keypoints, colors, _ = detected
    if len(keypoints) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(keypoints), max_points,
                                                          replace=False))
        keypoints, colors = keypoints[keep], colors[keep]
    if len(keypoints) < MIN_POINTS:
        raise QueryFailure(f"{len(keypoints)} keypoints, fewer than {MIN_POINTS}")
    K = np.asarray(camera.calibration_matrix(), np.float64)
    return QueryImage(name=name, map_name=map_name, K=K, intrinsics=intrinsics,
                      pts2d=geometry.bearing_vectors_from_pixels(keypoints, K).astype(
                          np.float32),
                      color2d=colors_to_unit_range(colors),
                      image_size=(int(camera.width), int(camera.height)),
                      prior_focal=prior_focal)
