"""`python -m a2gnn_jax.map` (build, export, view), the map file, and `localize` against it.

The photos: seven consecutive fox images downscaled to 320 px (SfM on them takes seconds);
`--query-every 8` holds the first out as the query. References are independent of the
code under test: the COLMAP model as pycolmap reads it, the SIFT descriptors of the
COLMAP database and of OpenCV, `localize`'s existing COLMAP-model path, closed forms.
"""
from __future__ import annotations

import csv
import json
import pathlib
import zipfile

import cv2
import numpy as np
import pycolmap
import pytest

from a2gnn_jax import localize, outputs, viz
from a2gnn_jax.data import colmap
from a2gnn_jax.map import __main__ as map_cli
from a2gnn_jax.map import build, mapfile
from a2gnn_jax.map.retrieval import rank_by_prior_pose, visible_in_view
from conftest import require_shared
from helpers import downscaled_photos
from small_model import save_random_checkpoint

PHOTO_SIZE = 320
FIRST_PHOTO, NUM_PHOTOS = 9, 7
MAX_KEYPOINTS = 512
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> pathlib.Path:
    return downscaled_photos(require_shared("data/fox/images"), tmp_path_factory.mktemp("photos"),
                             FIRST_PHOTO, NUM_PHOTOS, PHOTO_SIZE)


@pytest.fixture(scope="module")
def built(photos, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("built") / "map"
    argv = ["build", "--images", str(photos), "--out", str(out), "--query-every", "8",
            "--max-keypoints", str(MAX_KEYPOINTS), "--keep-work", "--no-progress"]
    assert map_cli.main(argv) == 0
    held_out = (out / map_cli.HELD_OUT).read_text().split()
    return dict(out=out, work=out.with_name("map-work"), held_out=held_out, argv=argv)


@pytest.fixture(scope="module")
def model(built) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(built["out"] / "sparse/0"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> pathlib.Path:
    """Random weights of a small model, saved as the CLI reads them (poses not checked)."""
    directory = save_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "small")
    return directory


# ------------------------------------------------------------------------------ build
def test_build_registers_the_photos_and_writes_the_map(built, photos, model):
    out = built["out"]
    names = sorted(path.name for path in photos.iterdir())
    assert built["held_out"] == names[:1]              # position 0 of every 8th
    registered = sorted(model.images[i].name for i in model.reg_image_ids())
    assert registered == names[1:]                     # every map photo, not the held-out one
    assert model.num_points3D() > 100
    assert model.compute_mean_reprojection_error() < 2.0
    assert (out / map_cli.TOP_VIEW).read_bytes()[:8] == PNG_MAGIC
    assert (built["work"] / build.DATABASE_NAME).is_file()     # --keep-work
    assert sorted(path.name for path in out.iterdir()) == sorted(
        ["sparse", mapfile.FILE_NAME, map_cli.TOP_VIEW, map_cli.HELD_OUT, outputs.MARKER])
    assert len(model.cameras) == 1      # --camera-mode auto: one size, one camera


def test_map_file_holds_the_model(built, model):
    """Points, cameras and poses as pycolmap reads them; ties on the model's observations."""
    map_file = mapfile.read(built["out"])
    ids = sorted(model.points3D)
    np.testing.assert_array_equal(np.sort(map_file.point_ids), ids)
    order = np.argsort(map_file.point_ids)
    np.testing.assert_allclose(map_file.point_xyz[order],
                               [model.points3D[i].xyz for i in ids], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(map_file.point_rgb[order], [model.points3D[i].color for i in ids])
    by_name = {image.name: image for image in model.images.values() if image.has_pose}
    assert map_file.image_names == sorted(by_name)
    medians = []
    for index, name in enumerate(map_file.image_names):
        image = by_name[name]
        pose = image.cam_from_world()
        np.testing.assert_allclose(map_file.image_R[index], pose.rotation.matrix(), atol=1e-12)
        np.testing.assert_allclose(map_file.image_t[index], pose.translation, atol=1e-12)
        camera = model.cameras[image.camera_id]
        assert map_file.camera(index).params.tolist() == camera.params.tolist()
        xy, rows = map_file.ties(index)
        observed = {p.point3D_id for p in image.points2D if p.has_point3D()}
        assert set(map_file.point_ids[rows].tolist()) <= observed
        assert len(rows) > 0.2 * len(observed)
        # Ties are undistorted keypoints (pinhole K) near their point's projection.
        camera_xyz = map_file.point_xyz[rows] @ map_file.image_R[index].T + map_file.image_t[index]
        K = camera.calibration_matrix()
        projected = (camera_xyz @ K.T)[:, :2] / camera_xyz[:, 2:]
        medians.append(np.median(np.linalg.norm(projected - xy, axis=1)))
    assert np.median(medians) < 1.5, medians


def test_map_file_holds_no_descriptor(built, photos):
    """Only the format's arrays; none shaped like descriptors; no SIFT vector of the COLMAP
    database or of OpenCV anywhere in its bytes."""
    path = built["out"] / mapfile.FILE_NAME
    with zipfile.ZipFile(path) as archive:
        names = sorted(archive.namelist())
    assert names == sorted(f"{name}.npy" for name in mapfile.ARRAYS)
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    for name, array in arrays.items():
        assert 128 not in array.shape[1:], (name, array.shape)
        assert array.dtype != object
    header = json.loads(arrays["header"].tobytes())
    assert sorted(header) == sorted(mapfile.HEADER_FIELDS)
    blobs = [array.tobytes() for array in arrays.values()]

    descriptors = []
    with pycolmap.Database.open(str(built["work"] / build.DATABASE_NAME)) as database:
        for image in database.read_all_images():
            descriptors.append(np.asarray(database.read_descriptors(image.image_id).data,
                                          np.uint8).reshape(-1, 128))
    sift = cv2.SIFT_create(nfeatures=MAX_KEYPOINTS)
    for name in header["image_names"]:
        gray = cv2.imread(str(photos / name), cv2.IMREAD_GRAYSCALE)
        _, found = sift.detectAndCompute(gray, None)
        descriptors.append(found.astype(np.uint8))
        descriptors.append(found.astype(np.float32))    # OpenCV's own dtype
    vectors = {row.tobytes() for block in descriptors for row in block if row.any()}
    assert len(vectors) > 1000
    found_in = [vector for vector in vectors if any(vector in blob for blob in blobs)]
    assert not found_in


def test_localize_map_file_equals_the_colmap_model_path(built, photos):
    """The database `localize` reads from map.npz is the one it makes from the model."""
    from_file = localize.load_map_file(built["out"], {})
    from_model = localize.load_colmap_map(built["out"] / "sparse/0", photos,
                                          colmap.PrepareOptions(max_keypoints=MAX_KEYPOINTS))
    assert from_file.detection == from_model.detection
    assert [image.name for image in from_file.database] == \
        [image.name for image in from_model.database]
    for ours, theirs in zip(from_file.database, from_model.database):
        np.testing.assert_array_equal(ours.point_ids, theirs.point_ids)
        np.testing.assert_allclose(ours.pts3d, theirs.pts3d, atol=1e-6)
        np.testing.assert_allclose(ours.xyz, theirs.xyz, atol=1e-6)
        np.testing.assert_array_equal(ours.color3d, theirs.color3d)
    assert sorted(from_file.cameras) == sorted(from_model.cameras)
    for name, camera in from_file.cameras.items():
        assert camera.params.tolist() == from_model.cameras[name].params.tolist()
        assert camera.model == from_model.cameras[name].model
    assert sorted(from_file.poses) == sorted(from_model.poses)


def read_status(path: pathlib.Path) -> dict[str, dict]:
    with open(path, newline="") as stream:
        return {row["name"]: row for row in csv.DictReader(stream, delimiter="\t")}


def test_localize_cli_against_the_map_with_pictures(built, photos, checkpoint, tmp_path):
    """Build -> localise the held-out photo with a prior pose (+ a map photo without one)
    -> hloc poses, status table, pictures; `map view` draws the poses. One network call
    size (--max-points 128: one padding bucket, one compilation)."""
    query = photos / built["held_out"][0]
    map_file = mapfile.read(built["out"])
    prior_name = map_file.image_names[0]          # the held-out photo's neighbour's pose
    prior = tmp_path / "prior.txt"
    quaternion = localize.rotation_to_quaternion(map_file.image_R[0])
    prior.write_text(" ".join([query.name, *map(repr, quaternion.tolist()),
                               *map(repr, map_file.image_t[0].tolist())]) + "\n")
    out = tmp_path / "poses.txt"
    code = localize.main([
        "--map", str(built["out"]), "--checkpoint", str(checkpoint), "--max-points", "128",
        "--max-keypoints", str(MAX_KEYPOINTS), "--match-threshold", "0", "--topk", "2",
        "--queries", str(query), str(photos / prior_name), "--out", str(out),
        "--prior-poses", str(prior), "--viz", str(tmp_path / "viz"),
        "--no-map-camera-by-size", "--no-estimate-focal"])      # the prior camera's K below

    status = read_status(localize.status_path(out))
    # Random weights: exit 1 (nothing useful produced) exactly when no query was localised.
    assert code == (0 if any(row["status"] == "localized" for row in status.values()) else 1)
    assert list(status) == [query.as_posix(), (photos / prior_name).as_posix()]
    row = status[query.as_posix()]
    assert row["intrinsics"].startswith("prior") and int(row["matches"]) > 0
    width, height = cv2.imread(str(query)).shape[1::-1]
    focal = colmap.DEFAULT_FOCAL_FACTOR * max(width, height)      # the query's prior camera
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    database = localize.load_map_file(built["out"], {}, max_points=128).database
    assert row["database"].split(",") == rank_by_reference_visibility(
        database, K, map_file.image_R[0], map_file.image_t[0], width, height, topk=2)
    row = status[(photos / prior_name).as_posix()]
    assert row["intrinsics"] == "map"                 # found in the map by file name
    assert row["reason"] == "no line for this query in the prior pose file"
    pictures = sorted(path.name for path in (tmp_path / "viz").iterdir())
    assert pictures == sorted([f"{query.name}.matches.png", "top_view.png"])
    assert all((tmp_path / "viz" / name).read_bytes()[:8] == PNG_MAGIC for name in pictures)
    poses = localize.read_poses(out)
    assert set(poses) == {name for name, row in status.items() if row["status"] == "localized"}

    view = tmp_path / "view.png"
    assert map_cli.main(["view", "--map", str(built["out"]), "--poses", str(out),
                         "--out", str(view)]) == 0
    assert view.read_bytes()[:8] == PNG_MAGIC


def rank_by_reference_visibility(database, K, R, t, width, height, topk: int) -> list[str]:
    """Brute force: database images ranked by their points seen by a pinhole camera."""
    counts = []
    for image in database:
        inside = 0
        for xyz in image.xyz.astype(np.float64):
            x, y, z = K @ (R @ xyz + t)
            inside += z > 0 and 0 <= x / z <= width and 0 <= y / z <= height
        if inside:
            counts.append((-inside, image.name))
    return [name for _, name in sorted(counts)[:topk]]


# ------------------------------------------------------------------------------ bad input
def test_existing_map_is_not_overwritten(built, photos, tmp_path, capsys):
    out = tmp_path / "map"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    assert map_cli.main(["build", "--images", str(photos), "--out", str(out),
                         "--no-progress"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert [path.name for path in out.iterdir()] == ["mine.txt"]
    existing = built["out"] / mapfile.FILE_NAME
    before = existing.read_bytes()
    assert map_cli.main(["export", "--model", str(built["out"] / "sparse/0"), "--images",
                         str(photos), "--out", str(built["out"])]) == 2
    assert existing.read_bytes() == before


def test_export_rewrites_the_built_map_file(built, photos, tmp_path):
    """`export` of the built model gives the arrays `build` wrote (same detection)."""
    assert map_cli.main(["export", "--model", str(built["out"] / "sparse/0"), "--images",
                         str(photos), "--out", str(tmp_path), "--max-keypoints",
                         str(MAX_KEYPOINTS), "--no-progress"]) == 0
    ours, theirs = mapfile.read(tmp_path), mapfile.read(built["out"])
    for name in mapfile.ARRAYS:
        if name != "header":
            np.testing.assert_array_equal(getattr(ours, name), getattr(theirs, name), name)
    assert ours.image_names == theirs.image_names and ours.cameras == theirs.cameras


@pytest.mark.parametrize("case", ["too_few", "unreadable_only", "not_a_folder"])
def test_bad_photo_folders_are_named(case, photos, tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    if case == "too_few":
        for name in sorted(path.name for path in photos.iterdir())[:2]:
            (folder / name).write_bytes((photos / name).read_bytes())
    elif case == "unreadable_only":
        for index in range(4):
            (folder / f"broken{index}.jpg").write_bytes(b"not a jpeg")
    else:
        folder = tmp_path / "missing"
    code = map_cli.main(["build", "--images", str(folder), "--out", str(tmp_path / "map"),
                         "--no-progress"])
    error = capsys.readouterr().err
    assert code == 2 and str(folder) in error
    assert {"too_few": "2 readable photo(s)", "unreadable_only": "4 unreadable",
            "not_a_folder": "no such folder"}[case] in error
    assert not (tmp_path / "map").exists()


def test_photos_that_do_not_register_are_an_error(tmp_path, capsys):
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for index in range(3):
        cv2.imwrite(str(folder / f"{index}.png"),
                    rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 truncated")
    out = tmp_path / "map"
    code = map_cli.main(["build", "--images", str(folder), "--out", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert code == 1 and "did not register" in captured.err
    assert "1 unreadable file(s) skipped" in captured.out
    assert not out.exists() and not (tmp_path / "map-work").exists()
    assert [path.name for path in tmp_path.iterdir()] == ["noise"]     # no staging left


# ------------------------------------------------------------------------------ the file
def test_map_file_reader_refuses_extra_arrays_and_other_versions(built, tmp_path):
    with np.load(built["out"] / mapfile.FILE_NAME) as archive:
        arrays = {name: archive[name] for name in archive.files}
    extra = tmp_path / "extra.npz"
    np.savez(extra, descriptors=np.zeros((4, 128), np.uint8), **arrays)
    with pytest.raises(ValueError, match="unknown \\['descriptors'\\]"):
        mapfile.read(extra)
    header = json.loads(arrays["header"].tobytes())
    header["version"] = mapfile.VERSION + 1
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    newer = tmp_path / "newer.npz"
    np.savez(newer, **arrays)
    with pytest.raises(ValueError, match=f"header version {mapfile.VERSION + 1}"):
        mapfile.read(newer)
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable map file"):
        mapfile.read(tmp_path / "bad.npz")


# ------------------------------------------------------------------------------ geometry
def test_prior_pose_ranking_counts_points_in_view():
    """Closed form: a camera at the origin looking down +z, 100 x 80 image, f = 50."""
    K = np.array([[50.0, 0, 50], [0, 50.0, 40], [0, 0, 1]])
    R, t = np.eye(3), np.zeros(3)
    inside = np.array([[0, 0, 5.0], [0.5, 0.5, 2], [-0.9, -0.7, 1]])   # u, v within bounds
    outside = np.array([[0, 0, -5.0], [3, 0, 1], [0, 2, 1]])           # behind / beyond
    np.testing.assert_array_equal(visible_in_view(np.concatenate([inside, outside]), K, R, t,
                                                  100, 80), [1, 1, 1, 0, 0, 0])
    ranked = rank_by_prior_pose(["b", "a", "c", "d"],
                                [inside[:2], np.concatenate([inside[:2], outside]), outside,
                                 inside], K, R, t, 100, 80, topk=3)
    assert ranked == ["d", "a", "b"]        # 3, then 2 and 2 by name; "c" sees none


def test_top_view_up_is_against_the_cameras_down_axis():
    """Cameras with image-down along world -z: up is +z; the ground axes span x, y."""
    rotation = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])    # camera y = world -z
    R = np.stack([rotation, rotation])
    points = np.random.default_rng(0).normal(size=(50, 3)) * [10, 3, 1]
    up = viz.up_direction(R, points)
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-12)
    axes = viz.ground_axes(up, points)
    np.testing.assert_allclose(axes @ axes.T, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(np.abs(axes[0]), [1, 0, 0], atol=0.05)   # the main spread
    np.testing.assert_allclose(np.cross(axes[0], axes[1]), up, atol=1e-12)   # from above


@pytest.mark.parametrize("num_images, matching", [(3, "exhaustive"), (100, "exhaustive"),
                                                  (101, "sequential")])
def test_auto_matching_switches_above_the_exhaustive_limit(num_images, matching):
    assert build.BuildOptions().matching_for(num_images) == matching
    assert build.BuildOptions(matching="sequential").matching_for(3) == "sequential"


@pytest.mark.parametrize("field, value", [("camera_model", "PINHOL"), ("camera_mode", "rig"),
                                          ("matching", "vocab_tree"), ("sequential_overlap", 0)])
def test_build_options_name_the_bad_field(field, value):
    with pytest.raises(ValueError, match=f"BuildOptions.{field}"):
        build.BuildOptions(**{field: value})


FOX_SIZE = (320, 180)


@pytest.mark.parametrize("mode, cameras, expected", [
    ("auto", {"a": (320, 180, ""), "b": (320, 180, "")}, "single"),
    ("auto", {"a": (320, 180, "Canon X"), "b": (320, 180, "Canon X")}, "single"),
    ("auto", {"a": (320, 180, ""), "b": (180, 320, "")}, "per-image"),          # portrait
    ("auto", {"a": (320, 180, "Canon X"), "b": (320, 180, "Nikon Y")}, "per-image"),
    ("per-image", {"a": (320, 180, ""), "b": (320, 180, "")}, "per-image"),
    ("single", {"a": (320, 180, "Canon X"), "b": (320, 180, "Nikon Y")}, "single"),
])
def test_camera_mode_for_the_photos(mode, cameras, expected):
    assert build.BuildOptions(camera_mode=mode).camera_mode_for(cameras) == expected


def test_single_camera_is_refused_for_photos_of_two_sizes():
    cameras = {"b.jpg": (640, 480, ""), "a.jpg": (320, 180, ""), "c.jpg": (640, 480, "")}
    with pytest.raises(ValueError, match=r"2 sizes \(a.jpg is 320x180, b.jpg 640x480\)"):
        build.BuildOptions(camera_mode="single").camera_mode_for(cameras)


@pytest.mark.parametrize("orientation, make, model", [(None, None, None), (1, "Canon", "X"),
                                                       (6, "Apple", "iPhone 7"), (8, "", "Z")])
def test_photo_camera_reads_the_upright_size_and_the_exif_camera(tmp_path, orientation, make,
                                                                 model):
    import PIL.Image
    from PIL.ExifTags import Base
    exif = PIL.Image.Exif()
    for tag, value in ((Base.Orientation, orientation), (Base.Make, make), (Base.Model, model)):
        if value is not None:
            exif[tag] = value
    path = tmp_path / "photo.jpg"
    PIL.Image.new("RGB", FOX_SIZE).save(path, exif=exif.tobytes())
    width, height = FOX_SIZE[::-1] if orientation in (6, 8) else FOX_SIZE
    device = " ".join(v for v in (make, model) if v) if (make or model) else ""
    assert build.photo_camera(path) == (width, height, device)
    if orientation == 6:      # OpenCV shows it the same way
        assert cv2.imread(str(path)).shape[:2] == (height, width)


@pytest.mark.parametrize("name, expected", [("a/b.jpg", "a__b.jpg"), ("b.jpg", "b.jpg"),
                                            ("/x/y/b.jpg", "b.jpg"), ("../d/b.jpg", "b.jpg")])
def test_picture_names_stay_visible_files(name, expected):
    assert localize.viz_name(name) == expected
