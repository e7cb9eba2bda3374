"""`data.colmap` and `prepare colmap` on the shared fox scene (data/fox) and its released-format
conversion (released_format/fox), whose recipe the fixture README spells out.

The full 67-image OpenCV SIFT run (~20-40 s on 2 cores) happens once per session; the other
tests use subsets of a few images, linked into a temporary image directory.
"""
from __future__ import annotations

import os
import pathlib

import chex
import cv2
import numpy as np
import pycolmap
import pytest

from a2gnn_jax import prepare
from a2gnn_jax.data import colmap
from conftest import require_shared

FIXTURE_RECIPE = colmap.PrepareOptions(query_every=4, topk=10, features="sift",
                                       max_keypoints=1024, pixel_convention="opencv",
                                       undistort=False)
SUBSET = ["0001.jpg", "0002.jpg", "0003.jpg", "0004.jpg", "0044.jpg", "0045.jpg",
          "0046.jpg", "0049.jpg"]


@pytest.fixture(scope="session")
def fox_dir() -> pathlib.Path:
    return require_shared("data/fox")


@pytest.fixture(scope="session")
def released() -> dict:
    root = require_shared("released_format/fox/data_processed")
    data = np.load(root / "fox_2d3d_q17every4-covis10.npy", allow_pickle=True).item()["fox"]
    cache = np.load(root / "desc_cache/SIFT1024/fox.npy", allow_pickle=True).item()
    return {"ims": data["ims"], "qids": data["qids"], "cache": cache}


@pytest.fixture(scope="session")
def reconstruction(fox_dir) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(fox_dir / "sparse/0"))


@pytest.fixture(scope="session")
def fixture_recipe_scene(fox_dir):
    colmap.quiet_pycolmap()
    return colmap.build_scene(fox_dir / "sparse/0", fox_dir / "images", "fox", FIXTURE_RECIPE)


def link_images(fox_dir: pathlib.Path, target: pathlib.Path, names) -> pathlib.Path:
    target.mkdir(parents=True, exist_ok=True)
    for name in names:
        os.symlink(fox_dir / "images" / name, target / name)
    return target


@pytest.fixture(scope="module")
def default_subset_scene(fox_dir, tmp_path_factory):
    colmap.quiet_pycolmap()
    images = link_images(fox_dir, tmp_path_factory.mktemp("subset") / "images", SUBSET)
    options = colmap.PrepareOptions(query_names=tuple(SUBSET[::4]))
    return colmap.build_scene(fox_dir / "sparse/0", images, "fox", options)


def simple_radial_distort(camera: pycolmap.Camera, pixels: np.ndarray) -> np.ndarray:
    """COLMAP's SIMPLE_RADIAL forward model applied to pinhole pixels (f, cx, cy, k)."""
    f, cx, cy, k = camera.params
    normalised = (pixels - [cx, cy]) / f
    radius2 = np.sum(normalised ** 2, axis=1, keepdims=True)
    return normalised * (1 + k * radius2) * f + [cx, cy]


def pinhole_projection(scene, record, point_ids) -> np.ndarray:
    xyz = scene.point_xyz[scene.point_rows(point_ids)]
    camera_xyz = xyz @ record.R.T + record.t
    pixels = camera_xyz @ record.K.T
    return pixels[:, :2] / pixels[:, 2:]


def mutual_nearest_offsets(keypoints: np.ndarray, projections: np.ndarray, radius: float
                           ) -> np.ndarray:
    """keypoint - projection for mutual nearest neighbours closer than radius (brute force)."""
    distance = np.linalg.norm(keypoints[:, None] - projections[None], axis=-1)
    nearest_projection = distance.argmin(axis=1)
    nearest_keypoint = distance.argmin(axis=0)
    index = np.arange(len(keypoints))
    keep = (nearest_keypoint[nearest_projection] == index) & (
        distance[index, nearest_projection] < radius)
    return keypoints[keep] - projections[nearest_projection[keep]]


# (1) The fixture's recipe reproduces the released-format fixture.

def test_fixture_recipe_reproduces_data_file(fixture_recipe_scene, released):
    scene, report = fixture_recipe_scene
    assert scene.query_ids == released["qids"]
    assert sorted(scene.images) == sorted(released["ims"])
    assert report.missing_images == [] and report.unregistered_images == []
    for image_id, expected in released["ims"].items():
        record = scene.images[image_id]
        assert f"fox/images/{record.name}" == expected.name
        np.testing.assert_allclose(record.K, expected.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(record.R, expected.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(record.t, expected.t, rtol=0, atol=1e-9)
        assert (record.width, record.height) == (expected.w, expected.h)
        np.testing.assert_array_equal(record.observed_point_ids, expected.pts3d)
        if hasattr(expected, "topk"):
            np.testing.assert_array_equal(record.topk, expected.topk)
        else:
            assert record.topk is None


def test_fixture_recipe_reproduces_desc_cache(fixture_recipe_scene, released):
    scene, _ = fixture_recipe_scene
    for image_id, cached in released["cache"].items():
        record = scene.images[image_id]
        # Records hold unique keypoints the way the reference loader makes them on load.
        unique, first = np.unique(cached["kpts"], axis=0, return_index=True)
        chex.assert_shape(record.keypoints, (len(unique), 2))
        np.testing.assert_array_equal(record.keypoints, unique)
        np.testing.assert_array_equal(record.colors, cached["color"][first])
        # OpenCV's SIFT picks its SIMD code path by CPU (AVX-512 on the machine that made
        # the fixture, AVX2 on an AMD Zen 3): a descriptor entry that sits on a rounding
        # boundary can come out one unit apart (measured: 1 of 112000 entries).
        difference = np.abs(record.descriptors.astype(np.int64)
                            - cached["descs"][first].astype(np.int64))
        assert difference.max() <= 1
        assert np.count_nonzero(difference) <= max(1, difference.size // 10000)
        assert record.colors.dtype == np.uint8


@pytest.mark.parametrize("name", ["0001.jpg", "0049.jpg"])
def test_opencv_detection_equals_cached_raw_keypoints(fox_dir, released, name):
    image_id = next(i for i, im in released["ims"].items() if im.name.endswith(name))
    bgr = cv2.imread(str(fox_dir / "images" / name))
    keypoints, descriptors = colmap.detect_opencv_sift(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), 1024)
    cached = released["cache"][image_id]
    np.testing.assert_array_equal(keypoints, cached["kpts"])
    np.testing.assert_array_equal(descriptors, cached["descs"])
    colors = colmap.keypoint_colors(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), keypoints)
    np.testing.assert_array_equal(colors, cached["color"])


def test_covisibility_overlaps_match_released_ovs(reconstruction, released):
    model_observed = {i: im.pts3d for i, im in released["ims"].items()}
    names = {i: im.name for i, im in released["ims"].items()}
    for query_id in released["qids"][:5]:
        ranked, overlaps = colmap.covisibility_ranking(model_observed, names, query_id,
                                                       sorted(names), 10)
        np.testing.assert_array_equal(ranked, released["ims"][query_id].topk)
        np.testing.assert_allclose(overlaps, released["ims"][query_id].ovs, rtol=0, atol=1e-12)


def test_covisibility_ties_broken_by_name_and_zero_left_out():
    observed = {1: np.array([10, 11, 12]), 2: np.array([10, 11]), 3: np.array([12, 11]),
                4: np.array([99]), 5: np.array([10, 11, 12])}
    names = {1: "q.jpg", 2: "b.jpg", 3: "a.jpg", 4: "c.jpg", 5: "z.jpg"}
    ranked, overlaps = colmap.covisibility_ranking(observed, names, 1, [1, 2, 3, 4, 5], 10)
    np.testing.assert_array_equal(ranked, [5, 3, 2])
    np.testing.assert_allclose(overlaps, [1.0, 2 / 3, 2 / 3])
    ranked, _ = colmap.covisibility_ranking(observed, names, 1, [1, 2, 3, 4, 5], 2)
    np.testing.assert_array_equal(ranked, [5, 3])


# (2) Ground truth is sound.

def test_gt_pose_projects_observed_points_onto_colmap_keypoints(fixture_recipe_scene,
                                                                reconstruction):
    scene, _ = fixture_recipe_scene
    errors = []
    for image_id, record in scene.images.items():
        image = reconstruction.images[image_id]
        by_point = {}
        for point2d in image.points2D:
            if point2d.has_point3D():
                by_point.setdefault(point2d.point3D_id, point2d.xy)
        observed_xy = np.array([by_point[i] for i in record.observed_point_ids])
        camera = reconstruction.cameras[image.camera_id]
        projected = simple_radial_distort(
            camera, pinhole_projection(scene, record, record.observed_point_ids))
        errors.append(np.linalg.norm(projected - observed_xy, axis=1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 1.0
    assert np.percentile(errors, 95) < 3.0


@pytest.mark.parametrize("grid", [5, 17])
def test_undistorted_keypoints_redistort_to_the_input(reconstruction, grid):
    camera = reconstruction.cameras[1]
    u, v = np.meshgrid(np.linspace(0, camera.width, grid), np.linspace(0, camera.height, grid))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    undistorted = colmap.undistort_keypoints(camera, pixels)
    chex.assert_shape(undistorted, pixels.shape)
    np.testing.assert_allclose(simple_radial_distort(camera, undistorted), pixels, atol=1e-6)
    # k > 0 pulls the corners inwards (the fixture's 1.6 px at the corners), not the centre.
    shift = np.linalg.norm(undistorted - pixels, axis=1)
    assert 1.0 < shift.max() < 2.0


def test_default_keypoints_sit_on_projections(default_subset_scene, fixture_recipe_scene,
                                              reconstruction):
    """COLMAP convention + undistortion: detections agree with the pinhole K and the GT pose.
    The fixture's raw OpenCV keypoints sit a quarter pixel off even against the full camera
    model, and further off (distortion ignored) against the pinhole K."""
    scene, _ = default_subset_scene
    fixture_scene, _ = fixture_recipe_scene
    camera = reconstruction.cameras[1]
    default_offsets, fixture_offsets, fixture_distorted_offsets = [], [], []
    for image_id, record in scene.images.items():
        projections = pinhole_projection(scene, record, record.observed_point_ids)
        fixture_keypoints = fixture_scene.images[image_id].keypoints
        default_offsets.append(mutual_nearest_offsets(record.keypoints, projections, 2.0))
        fixture_offsets.append(mutual_nearest_offsets(fixture_keypoints, projections, 2.0))
        fixture_distorted_offsets.append(mutual_nearest_offsets(
            fixture_keypoints, simple_radial_distort(camera, projections), 2.0))
    default_offsets = np.concatenate(default_offsets)
    fixture_offsets = np.concatenate(fixture_offsets)
    assert len(default_offsets) > 300 * len(scene.images)
    assert np.all(np.abs(np.median(default_offsets, axis=0)) < 0.05)
    fixture_bias = np.median(np.concatenate(fixture_distorted_offsets), axis=0)
    assert np.all((-0.32 < fixture_bias) & (fixture_bias < -0.18)), fixture_bias
    default_distance = np.median(np.linalg.norm(default_offsets, axis=1))
    fixture_distance = np.median(np.linalg.norm(fixture_offsets, axis=1))
    assert default_distance < fixture_distance - 0.1, (default_distance, fixture_distance)


@pytest.mark.parametrize("seed", [0, 1])
def test_opencv_sift_offset_on_synthetic_blobs(seed):
    rng = np.random.default_rng(seed)
    size, spacing = 256, 64
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
    # Blob centres in OpenCV's convention (pixel (i, j) centred at (j, i)).
    centres = np.array([(spacing / 2 + spacing * j + rng.uniform(-0.5, 0.5),
                         spacing / 2 + spacing * i + rng.uniform(-0.5, 0.5))
                        for i in range(4) for j in range(4)])
    image = np.full((size, size), 40.0)
    for x, y in centres:
        image += 180 * np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * 4.0 ** 2))
    keypoints, _ = colmap.detect_opencv_sift(np.clip(image, 0, 255).astype(np.uint8), 1024)
    colmap_centres = centres + 0.5
    offsets = mutual_nearest_offsets(keypoints + colmap.OPENCV_SIFT_TO_COLMAP, colmap_centres, 1.5)
    assert len(offsets) == len(centres)
    assert np.all(np.abs(np.median(offsets, axis=0)) < 0.06)


def test_colmap_sift_reproduces_model_keypoints(fox_dir, reconstruction):
    colmap.quiet_pycolmap()
    image = next(im for im in reconstruction.images.values() if im.name == "0001.jpg")
    gray = pycolmap.Bitmap.read(str(fox_dir / "images/0001.jpg"), False).to_array()
    keypoints, descriptors = colmap.detect_colmap_sift(gray, 512)
    chex.assert_shape(keypoints, (512, 2))
    chex.assert_shape(descriptors, (512, 128))
    model_xy = np.array([p.xy for p in image.points2D])
    distance = np.abs(keypoints[:, None] - model_xy[None]).max(axis=-1).min(axis=1)
    assert np.all(distance < 1e-3)


@pytest.mark.parametrize("keypoints, expected_rows_cols", [
    (np.array([[0.0, 0.0], [0.99, 0.99], [1.0, 2.5]]), [(0, 0), (0, 0), (2, 1)]),
    (np.array([[-0.2, 3.9], [4.7, -1.0], [9.0, 9.0]]), [(3, 0), (0, 4), (3, 4)]),
])
def test_keypoint_colors_take_the_containing_pixel(keypoints, expected_rows_cols):
    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    expected = np.array([rgb[r, c] for r, c in expected_rows_cols])
    np.testing.assert_array_equal(colmap.keypoint_colors(rgb, keypoints), expected)


# (3) A pairs file is honoured.

def test_pairs_file_gives_queries_and_ranking(fox_dir, tmp_path):
    images = link_images(fox_dir, tmp_path / "images", SUBSET[:5])
    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("# hloc pairs\n"
                          "0044.jpg 0003.jpg\n0044.jpg 0001.jpg\n0044.jpg 0003.jpg\n"
                          "0044.jpg 0044.jpg\n0044.jpg 0099.jpg\n0044.jpg nonexistent.jpg\n"
                          "0044.jpg 0002.jpg\n"
                          "0002.jpg 0004.jpg\n")
    pairs = colmap.read_pairs(pairs_file)
    assert list(pairs) == ["0044.jpg", "0002.jpg"]
    colmap.quiet_pycolmap()
    options = colmap.PrepareOptions(pairs=pairs, topk=2)
    scene, report = colmap.build_scene(fox_dir / "sparse/0", images, "fox", options)
    ids = {record.name: image_id for image_id, record in scene.images.items()}
    assert scene.query_ids == [ids["0044.jpg"], ids["0002.jpg"]]
    np.testing.assert_array_equal(scene.images[ids["0044.jpg"]].topk,
                                  [ids["0003.jpg"], ids["0001.jpg"]])
    np.testing.assert_array_equal(scene.images[ids["0002.jpg"]].topk, [ids["0004.jpg"]])
    # 0099.jpg is registered but its file is not linked; nonexistent.jpg is not in the model.
    assert report.unknown_pair_names == ["0099.jpg", "nonexistent.jpg"]


def test_malformed_pairs_line_is_named(tmp_path):
    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("a.jpg b.jpg\na.jpg b.jpg c.jpg\n")
    with pytest.raises(ValueError, match=r"pairs.txt:2"):
        colmap.read_pairs(pairs_file)


# (4) Refusal to overwrite.

def test_refuses_to_overwrite_existing_out(fox_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    code = prepare.main(["colmap", "--model", str(fox_dir / "sparse/0"),
                         "--images", str(fox_dir / "images"), "--out", str(out)])
    assert code != 0
    assert "--overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert (out / "keep.txt").read_text() == "user data"


# (5) Missing or unreadable images are skipped and counted.

def test_missing_and_unreadable_images_are_skipped(default_subset_scene):
    scene, report = default_subset_scene
    assert sorted(record.name for record in scene.images.values()) == SUBSET
    assert len(report.missing_images) == 67 - len(SUBSET)
    assert "0005.jpg" in report.missing_images and "0001.jpg" not in report.missing_images
    assert all(record.topk is None or set(record.topk) <= set(scene.images)
               for record in scene.images.values())


def test_corrupt_and_unregistered_files_reported(fox_dir, tmp_path):
    images = link_images(fox_dir, tmp_path / "images", SUBSET[:3])
    (images / "0004.jpg").write_bytes(b"not a jpeg")
    (images / "extra.png").write_bytes(b"not in the model either")
    colmap.quiet_pycolmap()
    options = colmap.PrepareOptions(query_names=("0001.jpg", "0004.jpg", "extra.png"))
    scene, report = colmap.build_scene(fox_dir / "sparse/0", images, "fox", options)
    assert sorted(record.name for record in scene.images.values()) == SUBSET[:3]
    assert "0004.jpg" in report.missing_images
    assert report.unregistered_images == ["extra.png"]
    assert report.dropped_queries == {"0004.jpg": "image file missing or unreadable",
                                      "extra.png": "not registered in the model"}
    assert [scene.images[i].name for i in scene.query_ids] == ["0001.jpg"]
    lines = "\n".join(prepare.summary_lines(scene, report))
    assert "extra.png" in lines and "0004.jpg" in lines


def test_truncated_image_is_refused_not_half_used(fox_dir, tmp_path):
    images = link_images(fox_dir, tmp_path / "images", ["0001.jpg"])
    data = (fox_dir / "images" / "0002.jpg").read_bytes()
    (images / "0002.jpg").write_bytes(data[:len(data) // 2])   # OpenCV decodes the top half
    colmap.quiet_pycolmap()
    options = colmap.PrepareOptions(query_names=("0001.jpg", "0002.jpg"))
    scene, report = colmap.build_scene(fox_dir / "sparse/0", images, "fox", options)
    assert [record.name for record in scene.images.values()] == ["0001.jpg"]
    assert list(report.broken_images) == ["0002.jpg"]
    assert "0002.jpg: truncated or corrupt image file" in report.broken_images["0002.jpg"]
    assert report.dropped_queries["0002.jpg"] == report.broken_images["0002.jpg"]
    assert "skipped image 0002.jpg: " in "\n".join(prepare.summary_lines(scene, report))


def test_image_size_mismatch_is_an_error(fox_dir, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "0001.jpg"), np.zeros((10, 20, 3), np.uint8))
    with pytest.raises(ValueError, match=r"0001.jpg: image is 20x10"):
        colmap.build_scene(fox_dir / "sparse/0", images, "fox",
                           colmap.PrepareOptions(query_names=("0001.jpg",)))


# End to end: prepare -> the released-format reader -> samples.

def test_prepare_then_load_gives_sound_ground_truth(fox_dir, tmp_path, capsys):
    from a2gnn_jax.data import gomatch_format, samples

    images = link_images(fox_dir, tmp_path / "images", SUBSET)
    queries_file = tmp_path / "queries.txt"
    queries_file.write_text("0001.jpg\n0044.jpg\n")
    out = tmp_path / "dataset"
    code = prepare.main(["colmap", "--model", str(fox_dir / "sparse/0"), "--images", str(images),
                         "--out", str(out), "--queries", str(queries_file), "--topk", "3",
                         "--scene", "fox"])
    printed = capsys.readouterr().out
    assert code == 0
    assert "2 queries, 8 database images" in printed and "tied to detections" in printed
    config = gomatch_format.read_dataset_config(out / "datasets.yml", "fox")
    (scene,) = gomatch_format.load_scenes(out, config, "test")
    assert [scene.images[i].name for i in scene.query_ids] == ["0001.jpg", "0044.jpg"]
    assert all((out / config.data_dir / record.name).is_file()
               for record in scene.images.values())
    # The detection settings are recorded beside the keypoints (localize reads them).
    keypoint_file = out / config.data_processed_dir / "desc_cache/SIFT1024/fox.npy"
    assert colmap.read_detection_options(keypoint_file) == dict(
        features="sift", max_keypoints=1024, pixel_convention="colmap", undistort=True)
    for query_id in scene.query_ids:
        sample = samples.build_sample(scene, query_id, topk=1)
        gt_3d, gt_2d = np.nonzero(sample.matches_bin[:-1, :-1])
        camera_xyz = sample.pts3d_world[gt_3d] @ sample.R.T + sample.t
        reprojected = camera_xyz[:, :2] / camera_xyz[:, 2:]
        error = np.linalg.norm(reprojected - sample.pts2d[gt_2d], axis=1)
        assert np.all(error < 0.001 + 1e-6)
        # An independent count: brute-force mutual nearest neighbours within 0.001.
        camera_all = sample.pts3d_world @ sample.R.T + sample.t
        projected = camera_all[:, :2] / camera_all[:, 2:]
        distance = np.linalg.norm(sample.pts2d[:, None] - projected[None], axis=-1)
        distance[:, camera_all[:, 2] <= 0] = np.inf
        nearest_3d, nearest_2d = distance.argmin(axis=1), distance.argmin(axis=0)
        index = np.arange(len(sample.pts2d))
        mutual = (nearest_2d[nearest_3d] == index) & (distance[index, nearest_3d] < 0.001)
        assert sample.num_gt_matches == int(mutual.sum())
        assert sample.num_gt_matches > 100, (scene.images[query_id].name, sample.num_gt_matches)


def test_fixture_recipe_through_reader_gives_official_samples(fixture_recipe_scene, tmp_path):
    from a2gnn_jax.data import gomatch_format, samples

    official = np.load(require_shared("released_format/fox/official_samples.npz"))
    scene, _ = fixture_recipe_scene
    yml = gomatch_format.write_released_format(tmp_path, "fox", [scene], "test")
    (loaded,) = gomatch_format.load_scenes(
        tmp_path, gomatch_format.read_dataset_config(yml, "fox"), "test")
    assert len(loaded.query_ids) == len(official["query_names"])
    for query_id, name in zip(loaded.query_ids, official["query_names"]):
        sample = samples.build_sample(loaded, query_id, topk=1)
        assert loaded.images[query_id].name == str(name)
        np.testing.assert_array_equal(sample.pts2d_pix, official[f"{name}/pts2d_pix"])
        np.testing.assert_array_equal(sample.matches_bin, official[f"{name}/matches_bin"])
