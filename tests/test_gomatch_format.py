"""Released GoMatch/DGC-GNN format: reader vs the reference loader's state, writer round trip,
bad input."""
from __future__ import annotations

import argparse
import pathlib

import numpy as np
import pytest

from a2gnn_jax.data import gomatch_format as gf
from a2gnn_jax.data.records import BadSampleError, ImageRecord, Scene
from conftest import REPO_ROOT, require_shared


# ------------------------------------------------------------------ independent references
def brute_force_mutual_nn(a: np.ndarray, b: np.ndarray):
    dist = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    nn_ab, nn_ba = dist.argmin(1), dist.argmin(0)
    ia = np.flatnonzero(nn_ba[nn_ab] == np.arange(len(a)))
    return ia, nn_ab[ia]


def brute_force_alignment(keypoints, K, R, t, xyz):
    cam = xyz @ R.T + t
    front = np.flatnonzero(cam[:, 2] >= 0)
    uv = (cam[front] / cam[front, 2:]) @ K.T
    ik, ip = brute_force_mutual_nn(keypoints, uv[:, :2])
    return ik, front[ip]


def first_occurrence_unique(keypoints, colors):
    seen = {}
    for row, color in zip(map(tuple, keypoints), colors):
        seen.setdefault(row, color)
    rows = sorted(seen)
    return np.array(rows), np.array([seen[r] for r in rows])


# --------------------------------------------------------------------- synthetic scenes
def look_at(center, target):
    forward = (target - center) / np.linalg.norm(target - center)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ center


def synthetic_scene(name: str, seed: int, num_points=400, num_images=4, duplicates=True):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (num_points, 3))
    point_ids = rng.permutation(10 * num_points)[:num_points].astype(np.int64)
    rgb = rng.integers(0, 256, (num_points, 3), dtype=np.uint8)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    images = {}
    for i in range(num_images):
        angle = 2 * np.pi * i / num_images
        R, t = look_at(np.array([4 * np.sin(angle), 0.3, 4 * np.cos(angle)]), np.zeros(3))
        observed = rng.choice(num_points, num_points // 2, replace=False)
        cam = xyz[observed] @ R.T + t
        uv = (cam / cam[:, 2:]) @ K.T
        detected = uv[:, :2] + rng.normal(0, 0.5, (len(observed), 2))
        clutter = rng.uniform([0, 0], [320, 240], (40, 2))
        keypoints = np.concatenate([detected, clutter])
        colors = rng.integers(0, 256, (len(keypoints), 3), dtype=np.uint8)
        if duplicates:
            repeat = rng.choice(len(keypoints), 15, replace=False)
            keypoints = np.concatenate([keypoints, keypoints[repeat]])
            colors = np.concatenate([colors, rng.integers(0, 256, (15, 3), dtype=np.uint8)])
        image_id = 100 + i
        images[image_id] = ImageRecord(
            image_id=image_id, name=f"{name}/images/{i:04d}.jpg", K=K, R=R, t=t, width=320,
            height=240, keypoints=keypoints, colors=colors,
            topk=np.array([100 + (i + 1) % num_images, 100 + (i + 2) % num_images]),
            observed_point_ids=point_ids[observed])
    return Scene(name=name, point_ids=point_ids, point_xyz=xyz, point_rgb=rgb,
                 images=images, query_ids=[100, 102])


def write_and_read(tmp_path, scenes, split="test", layout="per_scene", **read_kwargs):
    yml = gf.write_released_format(tmp_path, "synthetic", scenes, split, points_layout=layout)
    config = gf.read_dataset_config(yml, "synthetic")
    return gf.load_scenes(tmp_path, config, split, **read_kwargs)


# ------------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def fox_scene():
    root = require_shared("released_format/fox")
    config = gf.read_dataset_config(root / "datasets.yml", "fox")
    scenes = gf.load_scenes(root, config, "test")
    assert [s.name for s in scenes] == ["fox"]
    return scenes[0]


def test_reader_reproduces_official_loader_state(fox_scene):
    state = np.load(require_shared("released_format/fox") / "official_loader_state.npz")
    names = {key.split("/")[0] for key in state.files}
    assert len(names) == len(fox_scene.images) == 67
    for image_id, record in fox_scene.images.items():
        name = pathlib.PurePosixPath(record.name).name
        assert int(state[f"{name}/image_id"]) == image_id
        np.testing.assert_array_equal(record.keypoints, state[f"{name}/kpts_unique"])
        np.testing.assert_array_equal(record.colors, state[f"{name}/color_unique"])
        np.testing.assert_array_equal(record.point_ids, state[f"{name}/pts3d_aligned"])
        np.testing.assert_array_equal(record.point_keypoint_index,
                                      state[f"{name}/aligned_i2ds"])
    assert len(fox_scene.query_ids) == 17


@pytest.mark.parametrize("layout,name", [("per_scene", "site_a"), ("flat", "chess")])
def test_write_read_round_trip(tmp_path, layout, name):
    scene = synthetic_scene(name, seed=3)
    (read,) = write_and_read(tmp_path, [scene], layout=layout)
    assert read.name == name and read.query_ids == scene.query_ids
    order = np.argsort(read.point_ids)
    expected_order = np.argsort(scene.point_ids)
    np.testing.assert_array_equal(read.point_ids[order], scene.point_ids[expected_order])
    np.testing.assert_array_equal(read.point_xyz[order], scene.point_xyz[expected_order])
    np.testing.assert_array_equal(read.point_rgb[order], scene.point_rgb[expected_order])
    xyz_of = dict(zip(scene.point_ids.tolist(), scene.point_xyz))
    for image_id, original in scene.images.items():
        record = read.images[image_id]
        for field in ("K", "R", "t"):
            np.testing.assert_array_equal(getattr(record, field), getattr(original, field))
        np.testing.assert_array_equal(record.topk, original.topk)
        unique, colors = first_occurrence_unique(original.keypoints, original.colors)
        np.testing.assert_array_equal(record.keypoints, unique)
        np.testing.assert_array_equal(record.colors, colors)
        observed = original.observed_point_ids
        xyz = np.stack([xyz_of[i] for i in observed.tolist()])
        ik, ip = brute_force_alignment(unique, original.K, original.R, original.t, xyz)
        assert len(ik) > 50
        np.testing.assert_array_equal(record.point_keypoint_index, ik)
        np.testing.assert_array_equal(record.point_ids, observed[ip])


def test_rewriting_a_read_scene_is_a_fixed_point(tmp_path):
    (first,) = write_and_read(tmp_path / "a", [synthetic_scene("site_b", seed=5)])
    for record in first.images.values():
        record.observed_point_ids = None  # only the tied points are written back
    (second,) = write_and_read(tmp_path / "b", [first])
    for image_id, record in first.images.items():
        np.testing.assert_array_equal(second.images[image_id].keypoints, record.keypoints)
        np.testing.assert_array_equal(second.images[image_id].point_ids, record.point_ids)


def test_two_splits_share_data_file_and_yml(tmp_path):
    gf.write_released_format(tmp_path, "synthetic", [synthetic_scene("a", 1)], "train")
    yml = gf.write_released_format(tmp_path, "synthetic", [synthetic_scene("b", 2)], "test")
    config = gf.read_dataset_config(yml, "synthetic")
    assert config.splits == {"train": ("a",), "test": ("b",)}
    assert [s.name for s in gf.load_scenes(tmp_path, config, "train")] == ["a"]
    assert [s.name for s in gf.load_scenes(tmp_path, config, "test")] == ["b"]


def test_full_megadepth_splits():
    config = gf.read_dataset_config(REPO_ROOT / "configs" / "datasets.yml", "megadepth")
    sizes = {split: len(set(scenes)) for split, scenes in config.splits.items()}
    assert sizes == {"train": 99, "val": 16, "test": 53}
    train, val, test = (set(config.splits[s]) for s in ("train", "val", "test"))
    assert not (train & val or train & test or val & test)
    for name in ("7scenes_sift_v2", "7scenes_superpoint_v2", "cambridge_sift"):
        assert "test" in gf.read_dataset_config(REPO_ROOT / "configs" / "datasets.yml",
                                                name).splits


# ----------------------------------------------------------------------------- bad input
def _data_path(root):
    return root / "data_processed" / "synthetic_2d3d.npy"


def _edit_data(root, edit):
    data = np.load(_data_path(root), allow_pickle=True).item()
    edit(data["site"])
    np.save(_data_path(root), np.asarray(data, dtype=object), allow_pickle=True)


def _edit_features(root, edit):
    path = root / "data_processed" / "desc_cache" / "SIFT1024" / "site.npy"
    features = np.load(path, allow_pickle=True).item()
    edit(features)
    np.save(path, np.asarray(features, dtype=object), allow_pickle=True)


def _set(data, image_id, field, value):
    setattr(data["ims"][image_id], field, value)


def _drop(data, image_id, field):
    delattr(data["ims"][image_id], field)


def _few_keypoints(features):
    features[101]["kpts"] = features[101]["kpts"][:9]
    features[101]["color"] = features[101]["color"][:9]


def _nan_keypoint(features):
    features[101]["kpts"][3, 1] = np.nan


CORRUPTIONS = {
    "missing K": (_edit_data, lambda d: _drop(d, 101, "K"), ["image 101", "'K'"]),
    "singular K": (_edit_data, lambda d: _set(d, 101, "K", np.diag([300.0, 0.0, 1.0])),
                   ["image 101", "K", "singular"]),
    "nan pose": (_edit_data, lambda d: _set(d, 101, "t", np.array([0.0, np.nan, 1.0])),
                 ["image 101", "field t", "nan"]),
    "nan keypoint": (_edit_features, _nan_keypoint, ["image 101", "kpts", "non-finite"]),
    "few keypoints": (_edit_features, _few_keypoints, ["image 101", "kpts", "9 unique"]),
    "unknown point": (_edit_data, lambda d: _set(d, 101, "pts3d", np.array([-7, -8])),
                      ["image 101", "pts3d", "-7"]),
    "empty topk": (_edit_data, lambda d: _set(d, 100, "topk", np.zeros(0, np.int64)),
                   ["query 100", "topk"]),
    "scaled R": (_edit_data, lambda d: _set(d, 101, "R", 1000 * d["ims"][101].R),
                 ["image 101", "field R is not a rotation"]),
    "reflected R": (_edit_data, lambda d: _set(d, 101, "R", d["ims"][101].R * [[1], [1], [-1]]),
                    ["image 101", "field R is not a rotation", "det = -1"]),
    "fractional width": (_edit_data, lambda d: _set(d, 101, "w", 640.5),
                         ["image 101", "field w must be a positive integer", "640.5"]),
    "text height": (_edit_data, lambda d: _set(d, 101, "h", "tall"),
                    ["image 101", "field h must be a positive integer", "'tall'"]),
    "text point ids": (_edit_data, lambda d: _set(d, 101, "pts3d", np.array(["a", "b"])),
                       ["image 101", "field pts3d must hold integer point ids"]),
}


@pytest.fixture
def written(tmp_path):
    gf.write_released_format(tmp_path, "synthetic", [synthetic_scene("site", 7)], "test")
    return tmp_path


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_bad_input_raises_naming_file_item_field(written, corruption):
    editor, edit, needles = CORRUPTIONS[corruption]
    editor(written, edit)
    config = gf.read_dataset_config(written / "datasets.yml", "synthetic")
    with pytest.raises(BadSampleError) as info:
        gf.load_scenes(written, config, "test")
    message = str(info.value)
    assert ".npy" in message and "site" in message
    for needle in needles:
        assert needle in message


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_bad_input_skipped_and_counted(written, corruption):
    editor, edit, _ = CORRUPTIONS[corruption]
    editor(written, edit)
    config = gf.read_dataset_config(written / "datasets.yml", "synthetic")
    skipped = gf.SkipCounter()
    (scene,) = gf.load_scenes(written, config, "test", on_bad="skip", skipped=skipped)
    assert skipped.total >= 1
    if corruption == "empty topk":
        assert scene.query_ids == [102] and skipped.summary() == {"empty topk": 1}
    elif corruption == "unknown point":
        assert scene.images[101].point_ids.size == 0
    else:
        assert 101 not in scene.images
        assert all(101 not in scene.images[q].topk.tolist() for q in scene.query_ids)


@pytest.mark.parametrize("cut", [0, 10, 200])
def test_truncated_pickle_names_the_file(written, cut):
    path = _data_path(written)
    path.write_bytes(path.read_bytes()[:cut])
    config = gf.read_dataset_config(written / "datasets.yml", "synthetic")
    with pytest.raises(BadSampleError, match="synthetic_2d3d.npy: unreadable or truncated"):
        gf.load_scenes(written, config, "test", on_bad="skip")


def test_missing_scene_and_split(written):
    yml = written / "datasets.yml"
    yml.write_text(yml.read_text().replace("- site", "- site\n    - nowhere"))
    config = gf.read_dataset_config(yml, "synthetic")
    with pytest.raises(BadSampleError, match="no scene 'nowhere'"):
        gf.load_scenes(written, config, "test")
    skipped = gf.SkipCounter()
    assert len(gf.load_scenes(written, config, "test", on_bad="skip", skipped=skipped)) == 1
    assert skipped.summary() == {"missing scene": 1}
    with pytest.raises(BadSampleError, match="no split 'val'"):
        gf.load_scenes(written, config, "val")
    with pytest.raises(BadSampleError, match="no dataset 'other'"):
        gf.read_dataset_config(yml, "other")


def test_namespace_records_are_plain_released_types(written):
    data = np.load(_data_path(written), allow_pickle=True).item()
    image = data["site"]["ims"][100]
    assert isinstance(image, argparse.Namespace)
    assert image.K.dtype == np.float64 and image.pts3d.dtype == np.int64
    assert isinstance(image.w, int) and image.topk.dtype == np.int64
