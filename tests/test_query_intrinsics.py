"""Where a query's intrinsics come from (`localize` step 2): the map image's camera,
`--focal`, the photo's EXIF focal, the map's camera of the photo's size, or the focal
estimated from its matches; and the status table's `intrinsics` column that says which.

References are closed forms: EXIF focal = f35 / 36 * max(w, h) or FocalLength *
FocalPlaneXResolution / unit; the estimated focal against the focal that projected a
synthetic scene; poses against the pose that projected it.
"""
from __future__ import annotations

import csv
import pathlib

import cv2
import numpy as np
import PIL.Image
import pycolmap
import pytest
from PIL.ExifTags import IFD, Base

from a2gnn_jax import localize
from a2gnn_jax.data import colmap, exif
from a2gnn_jax.inference import focal as focal_lib
from a2gnn_jax.inference.recipe import get_recipe

WIDTH, HEIGHT = 800, 600
DETECTION = colmap.PrepareOptions(max_keypoints=256)


def write_photo(path: pathlib.Path, tags: dict | None = None, size=(WIDTH, HEIGHT),
                seed: int = 0) -> pathlib.Path:
    """A textured JPEG (SIFT finds keypoints on it) with these Exif sub-IFD tags."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (size[1] // 8, size[0] // 8, 3)).astype(np.uint8)
    image = PIL.Image.fromarray(cv2.resize(noise, size, interpolation=cv2.INTER_CUBIC))
    metadata = PIL.Image.Exif()
    for tag, value in (tags or {}).items():
        metadata.get_ifd(IFD.Exif)[tag] = value
    image.save(path, exif=metadata)
    return path


def camera(focal: float, size=(WIDTH, HEIGHT), k: float = 0.0) -> pycolmap.Camera:
    return pycolmap.Camera(model="SIMPLE_RADIAL", width=size[0], height=size[1],
                           params=[focal, size[0] / 2, size[1] / 2, k])


def a_map(cameras: dict, image_root=None) -> localize.LocalizationMap:
    return localize.LocalizationMap(name="m", database=[], cameras=cameras,
                                    detection=DETECTION, image_root=image_root)


# ------------------------------------------------------------------------------ EXIF
@pytest.mark.parametrize("tags,expected", [
    ({Base.FocalLengthIn35mmFilm: 28}, 28 / 36 * WIDTH),
    ({Base.FocalLengthIn35mmFilm: 50, Base.FocalLength: 4.0,          # the 35 mm tag first
      Base.FocalPlaneXResolution: 1000.0, Base.FocalPlaneResolutionUnit: 3}, 50 / 36 * WIDTH),
    ({Base.FocalLength: 4.0, Base.FocalPlaneXResolution: 1000.0,      # 100 px / mm
      Base.FocalPlaneResolutionUnit: 3}, 400.0),
    ({Base.FocalLength: 4.0, Base.FocalPlaneXResolution: 2540.0}, 400.0),   # inch, default
    ({Base.FocalLength: 4.0, Base.FocalPlaneXResolution: 250.0,
      Base.FocalPlaneResolutionUnit: 4}, 1000.0),                      # mm
    ({Base.FocalLength: 4.0}, None),                                    # no pixel pitch
    ({Base.FocalLengthIn35mmFilm: 0}, None),                            # zero: unknown
    ({}, None),
])
def test_exif_focal_from_written_tags(tmp_path, tags, expected):
    path = write_photo(tmp_path / "photo.jpg", tags)
    found = exif.focal_from_exif(path, WIDTH, HEIGHT)
    if expected is None:
        assert found is None
    else:
        assert found is not None and found.focal_px == pytest.approx(expected, rel=1e-9)


def test_exif_focal_of_a_portrait_photo_uses_its_long_side(tmp_path):
    path = write_photo(tmp_path / "portrait.jpg", {Base.FocalLengthIn35mmFilm: 26},
                       size=(HEIGHT, WIDTH))
    assert exif.focal_from_exif(path, HEIGHT, WIDTH).focal_px == pytest.approx(26 / 36 * WIDTH)


def test_exif_of_a_file_pillow_cannot_read_is_none(tmp_path):
    path = tmp_path / "not_an_image.jpg"
    path.write_bytes(b"no image here")
    assert exif.focal_from_exif(path, WIDTH, HEIGHT) is None


# ------------------------------------------------------------------ map camera by size
def test_map_camera_of_size_agreeing_cameras_give_the_median():
    cameras = {"a.jpg": camera(1000.0), "b.jpg": camera(1004.0), "c.jpg": camera(1008.0),
               "other.jpg": camera(500.0, size=(640, 480))}
    found, label = focal_lib.map_camera_of_size(cameras, WIDTH, HEIGHT)
    assert found.params[0] == 1004.0
    assert label == f"map camera {WIDTH}x{HEIGHT} (3 images)"


@pytest.mark.parametrize("size,fragment", [((WIDTH, HEIGHT), "disagree"), ((640, 480), "")])
def test_map_camera_of_size_none_when_they_disagree_or_none_has_it(size, fragment):
    cameras = {"a.jpg": camera(1000.0), "b.jpg": camera(1030.0)}   # 3 % apart
    found, label = focal_lib.map_camera_of_size(cameras, *size)
    assert found is None and fragment in label and (fragment or label == "")


# ------------------------------------------------------------------------ precedence
@pytest.mark.parametrize("case,expected_focal,label", [
    ("map image", 900.0, "map"),
    ("--focal", 777.0, "--focal"),
    ("exif", 28 / 36 * WIDTH, "exif (FocalLengthIn35mmFilm 28 mm)"),
    ("map camera", 1010.0, f"map camera {WIDTH}x{HEIGHT} (2 images)"),
    ("disagreeing map cameras", 1.2 * WIDTH, "prior 1.2*max(w,h) (map cameras of 800x600 "
                                             "disagree (f 1010.0..1100.0))"),
    ("no map camera by size", 1.2 * WIDTH, "prior 1.2*max(w,h)"),
])
def test_intrinsics_precedence(tmp_path, case, expected_focal, label):
    """map image > --focal > EXIF > map camera of the size > prior (to be estimated)."""
    with_exif = case in ("map image", "--focal", "exif")
    path = write_photo(tmp_path / "query.jpg",
                       {Base.FocalLengthIn35mmFilm: 28} if with_exif else None)
    cameras = {"m1.jpg": camera(1010.0), "m2.jpg": camera(1010.0)}
    if case == "map image":
        cameras["query.jpg"] = camera(900.0)
    if case == "disagreeing map cameras":
        cameras["m2.jpg"] = camera(1100.0)
    focal = 777.0 if case in ("map image", "--focal") else None
    query = localize.prepare_query(path, a_map(cameras, tmp_path), focal, max_points=256,
                                   map_camera_by_size=case != "no map camera by size")
    assert query.intrinsics == label
    np.testing.assert_allclose(query.K, [[expected_focal, 0, WIDTH / 2],
                                         [0, expected_focal, HEIGHT / 2], [0, 0, 1]])
    assert query.prior_focal == label.startswith("prior")


# -------------------------------------------------------------------- focal estimation
def synthetic_matches(rng, focal: float, R: np.ndarray, t: np.ndarray, num_inliers: int,
                      num_outliers: int, size=(1600, 1200), noise_px: float = 0.5):
    """Pixels (N, 2) and points (N, 3) of a camera of `focal` (principal point at the
    centre, x = K (R X + t)): inliers projected (with noise), outliers random pairs."""
    width, height = size
    centre = np.array([width / 2, height / 2])
    pixels = rng.uniform([0, 0], [width, height], (num_inliers, 2))
    depth = rng.uniform(3, 8, num_inliers)
    in_camera = np.column_stack([(pixels - centre) / focal * depth[:, None], depth])
    world = (in_camera - t) @ R                     # R^T (x - t), row by row
    pixels = pixels + rng.normal(0, noise_px, pixels.shape)
    outlier_world = rng.uniform(world.min(0), world.max(0), (num_outliers, 3))
    outlier_pixels = rng.uniform([0, 0], [width, height], (num_outliers, 2))
    return np.r_[pixels, outlier_pixels], np.r_[world, outlier_world]


def rotation(seed: int) -> np.ndarray:
    return cv2.Rodrigues(np.random.default_rng(seed).normal(0, 0.3, 3))[0]


@pytest.mark.parametrize("true_focal,num_inliers,num_outliers", [
    (1000.0, 150, 50), (1400.0, 60, 140), (2400.0, 40, 160), (900.0, 25, 175)])
def test_estimated_focal_recovers_the_focal_of_the_scene(true_focal, num_inliers,
                                                         num_outliers):
    rng = np.random.default_rng(int(true_focal))
    pixels, xyz = synthetic_matches(rng, true_focal, rotation(1), np.array([0.3, -0.1, 5.0]),
                                    num_inliers, num_outliers)
    order = rng.permutation(len(pixels))
    estimate = focal_lib.estimate_focal(pixels[order], xyz[order], 1600, 1200)
    assert estimate.success, estimate.reason
    assert abs(estimate.focal / true_focal - 1) < 0.02
    assert estimate.num_inliers >= 0.9 * num_inliers


def test_focal_of_a_few_right_matches_among_many_wrong_ones_is_estimated():
    """10 right matches of 100 (the fewest a default estimate may rest on is 8)."""
    rng = np.random.default_rng(11)
    pixels, xyz = synthetic_matches(rng, 1100.0, rotation(2), np.array([0.1, 0.2, 5.0]),
                                    10, 90)
    estimate = focal_lib.estimate_focal(pixels, xyz, 1600, 1200)
    assert estimate.success, estimate.reason
    assert abs(estimate.focal / 1100.0 - 1) < 0.05 and estimate.num_inliers >= 8
    strict = focal_lib.estimate_focal(pixels, xyz, 1600, 1200,
                                      focal_lib.FocalEstimation(min_inliers=11))
    assert not strict.success and "fewer than 11" in strict.reason


@pytest.mark.parametrize("fields,name", [
    (dict(support_radius_factors=(4.0, 0.0)), "support_radius_factors"),
    (dict(support_radius_factors=(float("nan"),)), "support_radius_factors"),
    (dict(max_error=-0.004), "max_error"),
    (dict(min_factor=5.0, max_factor=0.2), "min_factor"),
])
def test_focal_estimation_settings_are_checked(fields, name):
    with pytest.raises(ValueError, match=name):
        focal_lib.FocalEstimation(**fields)


def test_support_radius_factors_are_kept_as_a_tuple_of_floats():
    settings = focal_lib.FocalEstimation(support_radius_factors=[2, 1])
    assert settings.support_radius_factors == (2.0, 1.0)
    assert all(type(factor) is float for factor in settings.support_radius_factors)


def test_focal_of_random_matches_is_not_estimated():
    rng = np.random.default_rng(0)
    pixels = rng.uniform([0, 0], [1600, 1200], (200, 2))
    estimate = focal_lib.estimate_focal(pixels, rng.normal(size=(200, 3)) + [0, 0, 5],
                                        1600, 1200)
    assert not estimate.success and estimate.focal is None and estimate.reason


# --------------------------------------------------------------- localize, status row
TRUE_FOCAL = 620.0      # the prior 1.2 * 800 = 960 is 55 % too long


class IdentityMatcher:
    """Stands in for the network: keypoint j <-> the database image's point j, for the
    keypoints `accepted` picks (all by default)."""

    def __init__(self, accepted=None):
        self.accepted = accepted

    def __call__(self, query, databases):
        cells = [np.eye(len(image.point_ids), query.num_keypoints) * 0.9 for image in databases]
        if self.accepted is not None:
            cells = [cell * self.accepted[None, :] for cell in cells]
        return cells


def localize_synthetic(tmp_path, monkeypatch, source: str, R, t, seed: int = 7,
                       accept=None, focal_estimation=focal_lib.FocalEstimation(),
                       **recipe_fields):
    """A synthetic query whose keypoints (monkeypatched detection) are the map's points
    seen by a camera of focal TRUE_FOCAL at (R, t) (150 right pairs, 50 wrong ones),
    matched by `IdentityMatcher` (`accept(pixels)`: the (M,) keypoints it accepts; all
    when None), localised with its intrinsics from `source` and written out: (its
    `Localization`, its status row, the pose file)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    pixels, xyz = synthetic_matches(rng, TRUE_FOCAL, R, t, 150, 50, size=(WIDTH, HEIGHT))
    keypoints = pixels.copy()
    monkeypatch.setattr(colmap, "detect_image", lambda path, camera, options: (
        keypoints, np.zeros((len(keypoints), 3), np.uint8), None))
    tags = {Base.FocalLengthIn35mmFilm: TRUE_FOCAL / WIDTH * 36} if source == "exif" else None
    path = write_photo(tmp_path / "query.jpg", tags)
    n = len(xyz)
    database = localize.DatabaseImage(image_id=1, name="db.jpg", point_ids=np.arange(n),
                                      pts3d=np.zeros((n, 2), np.float32),
                                      xyz=xyz.astype(np.float32),
                                      color3d=np.zeros((n, 3), np.float32))
    cameras = {"db.jpg": camera(TRUE_FOCAL)} if source == "map camera" else {}
    localization_map = localize.LocalizationMap(name="m", database=[database], cameras=cameras,
                                                detection=DETECTION)
    matcher = IdentityMatcher(None if accept is None else accept(pixels))
    result = localize.localize_query(path, localization_map, matcher,
                                     get_recipe("default", topk=1, **recipe_fields),
                                     focal=TRUE_FOCAL if source == "--focal" else None,
                                     estimate_focal=source != "prior",
                                     focal_estimation=focal_estimation)
    out = tmp_path / "poses.txt"
    localize.write_results(out, [result])
    with open(localize.status_path(out), newline="") as stream:
        (row,) = list(csv.DictReader(stream, delimiter="\t"))
    return result, row, out


@pytest.mark.parametrize("source,label", [
    ("estimated", "estimated (f="),
    ("exif", "exif (FocalLengthIn35mmFilm"),
    ("map camera", "map camera 800x600 (1 image)"),
    ("--focal", "--focal"),
    ("prior", "prior 1.2*max(w,h)"),
])
def test_status_row_names_the_source_of_the_intrinsics(tmp_path, monkeypatch, source, label):
    """Each source gives the synthetic query the focal TRUE_FOCAL (the prior does not, and
    its pose is off), and the status table says which."""
    R, t = rotation(3), np.array([0.2, 0.1, 4.0])
    result, row, _ = localize_synthetic(tmp_path, monkeypatch, source, R, t)
    assert row["intrinsics"].startswith(label) and row["intrinsics"] == result.intrinsics
    assert row["status"] == "localized", row["reason"]
    focal = result.K[0, 0]
    centre_error = np.linalg.norm(result.R.T @ result.t - R.T @ t)
    # 150 inliers of 0.5 px noise at ~4 units: standard errors of a few thousandths
    if source != "estimated":
        assert row["focal_std"] == ""
    if source != "prior":
        assert 0 < float(row["centre_std"]) < 0.005 * np.linalg.norm(t)
    if source == "prior":
        assert focal == 1.2 * WIDTH and centre_error > 0.1 * np.linalg.norm(t)
        return
    assert abs(focal / TRUE_FOCAL - 1) < 0.02
    if source == "estimated":
        assert row["intrinsics"] == f"estimated (f={focal:.1f})"
        assert 0 < float(row["focal_std"]) < 0.005
    rotation_error = np.degrees(np.arccos(np.clip((np.trace(R @ result.R.T) - 1) / 2, -1, 1)))
    assert rotation_error < 0.5 and centre_error < 0.02 * np.linalg.norm(t)


@pytest.mark.parametrize("seed", [3, 5])
def test_the_focal_of_a_few_central_matches_is_pinned_by_the_poses_support(
        tmp_path, monkeypatch, seed):
    """The network's matches only near the image centre (10-11 right ones, and 20 wrong):
    their focal is loose (0.3-0.4 % off here); estimated again on the pairs the pose
    explains over the whole image (`FocalEstimation.support_radius_factors`), it is
    within 0.2 % of the focal that made the keypoints, under half the error."""
    R, t = rotation(3), np.array([0.2, 0.1, 4.0])
    centre, half = np.array([WIDTH / 2, HEIGHT / 2]), 0.12 * np.array([WIDTH, HEIGHT])

    def accept(pixels):
        accepted = np.zeros(len(pixels))
        accepted[:150] = np.all(np.abs(pixels[:150] - centre) < half, axis=1)
        accepted[150:170] = 1.0          # 20 of the wrong pairs (after the right ones)
        return accepted

    errors = {}
    for factors in [(), (4.0, 2.0, 1.0)]:
        result, row, _ = localize_synthetic(
            tmp_path / str(len(factors)), monkeypatch, "estimated", R, t, seed=seed,
            accept=accept,
            focal_estimation=focal_lib.FocalEstimation(support_radius_factors=factors))
        assert result.success and row["intrinsics"].startswith("estimated (f="), row["reason"]
        errors[factors] = abs(result.K[0, 0] / TRUE_FOCAL - 1)
    assert errors[(4.0, 2.0, 1.0)] < 0.002
    assert errors[(4.0, 2.0, 1.0)] < 0.5 * errors[()]


@pytest.mark.parametrize("source", ["--focal", "estimated"])
def test_a_pose_less_certain_than_the_limit_is_refused(tmp_path, monkeypatch, source):
    """`max_position_uncertainty`: the same query refused under a limit half its centre's
    relative standard error (failed, the reason naming both, no pose written, the
    uncertainty kept), localised to the same pose under twice it."""
    R, t = rotation(3), np.array([0.2, 0.1, 4.0])
    free, _, _ = localize_synthetic(tmp_path / "free", monkeypatch, source, R, t)
    relative = free.uncertainty.relative_centre_std
    assert free.success and 0 < relative < 0.01
    refused, row, out = localize_synthetic(tmp_path / "strict", monkeypatch, source, R, t,
                                           max_position_uncertainty=relative / 2)
    assert not refused.success and refused.R is None and refused.t is None
    assert row["status"] == "failed" and out.read_text() == ""
    assert f"uncertain by {relative:.2%}" in row["reason"]
    assert f"--max-position-uncertainty {relative / 2:g}" in row["reason"]
    assert refused.uncertainty == free.uncertainty and float(row["centre_std"]) > 0
    kept, row, _ = localize_synthetic(tmp_path / "loose", monkeypatch, source, R, t,
                                      max_position_uncertainty=2 * relative)
    assert kept.success and row["status"] == "localized"
    np.testing.assert_array_equal(kept.R, free.R)
    np.testing.assert_array_equal(kept.t, free.t)
