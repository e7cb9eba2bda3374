"""Synthetic scenes: determinism, geometry of the detections, tying, ids, realism, errors.

References are independent of the code under test: numpy brute force (projection,
mutual nearest neighbours, co-visibility counts) written here, and closed forms.
"""
from __future__ import annotations

import dataclasses

import chex
import numpy as np
import pytest

from a2gnn_jax import config as config_lib
from a2gnn_jax.config import ConfigError
from a2gnn_jax.data import synthetic
from a2gnn_jax.data.synthetic import SyntheticConfig, SyntheticSource, generate_scene, make_scene

SMALL = SyntheticConfig(num_images=12, num_buildings=3, num_objects=2, num_trees=1)


@pytest.fixture(scope="module")
def small_scenes():
    return {seed: generate_scene(SMALL, seed) for seed in (0, 2)}


@pytest.fixture(scope="module")
def default_scenes():
    return [generate_scene(SyntheticConfig(), seed) for seed in (0, 1)]


def brute_project(K, R, t, xyz):
    cam = xyz @ R.T + t
    return cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2], cam[:, 2]


def brute_mutual_nn(a, b, threshold=None):
    """Mutual nearest neighbours by a full distance matrix: list of (index a, index b)."""
    dist = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    nn_ab, nn_ba = dist.argmin(1), dist.argmin(0)
    pairs = [(i, j) for i, j in enumerate(nn_ab) if nn_ba[j] == i
             and (threshold is None or dist[i, j] < threshold)]
    return pairs


def outlier_rates(scene):
    """(2D, 3D) outlier rate of every query against its top-1 database image."""
    rates = []
    for query_id in scene.query_ids:
        query = scene.images[query_id]
        database = scene.images[int(query.topk[0])]
        xyz = scene.point_xyz[scene.point_rows(database.point_ids)]
        pixels, depth = brute_project(query.K, query.R, query.t, xyz)
        front = depth >= 0
        focal = query.K[0, 0]
        inliers = len(brute_mutual_nn((query.keypoints - query.K[:2, 2]) / focal,
                                      (pixels[front] - query.K[:2, 2]) / focal, 0.001))
        rates.append((1 - inliers / len(query.keypoints), 1 - inliers / len(xyz)))
    return np.array(rates)


@pytest.mark.parametrize("seed", [0, 5])
def test_same_seed_same_scene_other_seed_other_scene(seed):
    first, again = make_scene(SMALL, seed), make_scene(SMALL, seed)
    other = make_scene(SMALL, seed + 1)
    np.testing.assert_array_equal(first.point_ids, again.point_ids)
    np.testing.assert_array_equal(first.point_xyz, again.point_xyz)
    np.testing.assert_array_equal(first.point_rgb, again.point_rgb)
    assert first.query_ids == again.query_ids
    for image_id, image in first.images.items():
        twin = again.images[image_id]
        for field in ("K", "R", "t", "keypoints", "colors", "point_ids",
                      "point_keypoint_index", "observed_point_ids"):
            np.testing.assert_array_equal(getattr(image, field), getattr(twin, field))
    assert first.point_xyz.shape != other.point_xyz.shape or not np.array_equal(
        first.point_xyz, other.point_xyz)


@pytest.mark.parametrize("seed", [0, 2])
def test_detections_reproject_within_the_pixel_noise(small_scenes, seed):
    generated = small_scenes[seed]
    scene = generated.scene
    errors = []
    for image_id, image in scene.images.items():
        truth = generated.keypoint_point_ids[image_id]
        has_point = truth >= 0
        pixels, depth = brute_project(image.K, image.R, image.t,
                                      scene.point_xyz[scene.point_rows(truth[has_point])])
        assert np.all(depth > 0)
        error = image.keypoints[has_point] - pixels
        assert np.all(np.linalg.norm(error, axis=1) <= generated.noise_bound_px + 1e-9)
        errors.append(error)
    errors = np.concatenate(errors)
    # Truncating a 2D Gaussian at 3 std keeps the per-axis std within 2 % of it.
    assert errors.std() == pytest.approx(SMALL.pixel_noise, rel=0.08)
    assert np.abs(errors.mean(0)).max() < 0.05


@pytest.mark.parametrize("seed", [0, 2])
def test_database_points_are_mutual_nearest_neighbours_of_detections(small_scenes, seed):
    scene = small_scenes[seed].scene
    for image in scene.images.values():
        xyz = scene.point_xyz[scene.point_rows(image.observed_point_ids)]
        pixels, depth = brute_project(image.K, image.R, image.t, xyz)
        front = np.nonzero(depth >= 0)[0]
        expected = {(i, int(image.observed_point_ids[front[j]]))
                    for i, j in brute_mutual_nn(image.keypoints, pixels[front])}
        tied = set(zip(image.point_keypoint_index.tolist(), image.point_ids.tolist()))
        assert tied == expected
        assert np.all(np.diff(image.point_keypoint_index) > 0)      # keypoint order


def test_ids_and_fields_are_consistent(small_scenes):
    for generated in small_scenes.values():
        scene = generated.scene
        num_points = len(scene.point_ids)
        chex.assert_shape(scene.point_xyz, (num_points, 3))
        chex.assert_shape(scene.point_rgb, (num_points, 3))
        assert scene.point_rgb.dtype == np.uint8 and scene.point_ids.dtype == np.int64
        assert len(np.unique(scene.point_ids)) == num_points
        seen = set()
        for image_id, image in scene.images.items():
            assert image.image_id == image_id
            n = len(image.keypoints)
            chex.assert_shape(image.keypoints, (n, 2))
            chex.assert_shape(image.colors, (n, 3))
            assert image.colors.dtype == np.uint8
            assert len(np.unique(image.keypoints, axis=0)) == n
            assert np.all(image.keypoints >= 0)
            assert np.all(image.keypoints <= [image.width - 1, image.height - 1])
            assert np.all(np.diff(image.keypoints[:, 0]) >= 0)      # lexicographic order
            assert np.isin(image.observed_point_ids, scene.point_ids).all()
            assert np.isin(image.point_ids, image.observed_point_ids).all()
            assert len(np.unique(image.point_ids)) == len(image.point_ids)
            assert image.point_keypoint_index.max(initial=-1) < n
            truth = generated.keypoint_point_ids[image_id]
            assert np.isin(truth[truth >= 0], image.observed_point_ids).all()
            np.testing.assert_allclose(image.R @ image.R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(image.R) == pytest.approx(1.0)
            assert image.K[0, 0] == image.K[1, 1] and image.K[0, 1] == 0
            seen.update(image.observed_point_ids.tolist())
        # Every model point is observed, by at least min_track_length images.
        counts = observation_counts(scene)
        assert seen == set(scene.point_ids.tolist())
        assert min(counts.values()) >= SMALL.min_track_length
        for query_id in scene.query_ids:
            topk = scene.images[query_id].topk
            assert query_id not in topk.tolist() and len(set(topk.tolist())) == len(topk)
            assert SMALL.min_covis <= len(topk) <= SMALL.topk
        for image_id, image in scene.images.items():
            assert (image.topk is not None) == (image_id in scene.query_ids)


def observation_counts(scene):
    counts = {}
    for image in scene.images.values():
        for point_id in image.observed_point_ids.tolist():
            counts[point_id] = counts.get(point_id, 0) + 1
    return counts


def test_topk_is_ranked_by_covisibility_within_the_overlap_range(small_scenes):
    low, high = SMALL.overlap_range
    for generated in small_scenes.values():
        scene = generated.scene
        observed = {i: set(image.observed_point_ids.tolist()) for i, image in scene.images.items()}
        for query_id in scene.query_ids:
            own = observed[query_id]
            shared = {j: len(own & points) for j, points in observed.items() if j != query_id}
            eligible = sorted((j for j in shared if shared[j] > 0
                               and low <= shared[j] / len(own) <= high),
                              key=lambda j: (-shared[j], j))
            assert scene.images[query_id].topk.tolist() == eligible[:SMALL.topk]


def test_default_scenes_have_megadepth_like_statistics(default_scenes):
    keypoints, observed, tied, with_point, depths, focal_ratio, rates = [], [], [], [], [], [], []
    for generated in default_scenes:
        scene = generated.scene
        assert len(scene.query_ids) >= 5
        for image_id, image in scene.images.items():
            keypoints.append(len(image.keypoints))
            observed.append(len(image.observed_point_ids))
            tied.append(len(image.point_ids))
            assert len(image.point_ids) <= min(len(image.keypoints), len(image.observed_point_ids))
            with_point.append(np.mean(generated.keypoint_point_ids[image_id] >= 0))
            _, depth = brute_project(image.K, image.R, image.t,
                                     scene.point_xyz[scene.point_rows(image.point_ids)])
            depths.append(depth)
            focal_ratio.append(image.K[0, 0] / max(image.width, image.height))
        rates.append(outlier_rates(scene))
    assert 800 <= np.median(keypoints) <= 1024 and max(keypoints) <= 1024
    assert np.median(observed) >= 400 and np.median(tied) >= 300
    assert 0.1 <= 1 - np.mean(with_point) <= 0.5           # detections without a 3D point
    depths = np.concatenate(depths)
    assert np.percentile(depths, 5) >= 4 and np.percentile(depths, 95) <= 100
    assert 10 <= np.median(depths) <= 60
    assert 0.8 <= min(focal_ratio) and max(focal_ratio) <= 1.6 and np.std(focal_ratio) > 0.1
    rates = np.concatenate(rates)
    assert 0.3 <= rates[:, 0].mean() <= 0.72 and 0.3 <= rates[:, 1].mean() <= 0.72


def test_colours_are_spatially_coherent_and_points_keep_their_colour(default_scenes):
    generated = default_scenes[0]
    scene = generated.scene
    near_gap, random_gap, point_gap, other_point_gap = [], [], [], []
    rng = np.random.default_rng(0)
    for image_id, image in scene.images.items():
        no_point = generated.keypoint_point_ids[image_id] < 0
        pixels, colours = image.keypoints[no_point], image.colors[no_point].astype(float)
        if len(pixels) < 20:
            continue
        dist = ((pixels[:, None] - pixels[None]) ** 2).sum(-1)
        np.fill_diagonal(dist, np.inf)
        near_gap.append(np.abs(colours - colours[dist.argmin(1)]).mean())
        random_gap.append(np.abs(colours - colours[rng.permutation(len(colours))]).mean())
        rows = scene.point_rows(image.point_ids)
        detected = image.colors[image.point_keypoint_index].astype(float)
        point_gap.append(np.abs(detected - scene.point_rgb[rows]).mean())
        other_point_gap.append(np.abs(detected - scene.point_rgb[rng.permutation(rows)]).mean())
    # Colours drawn independently of position would give ratios near 1 (measured: 0.57-0.60).
    assert np.mean(near_gap) < 0.75 * np.mean(random_gap)
    # A tied point's colour tracks its detection's colour, up to illumination and noise
    # (measured: 0.59-0.66).
    assert np.mean(point_gap) < 0.8 * np.mean(other_point_gap)


def test_a_quad_hides_what_is_behind_it_but_not_its_own_relief():
    surfaces = synthetic._Surfaces(
        quad_origin=np.array([[5.0, -1.0, -1.0]]), quad_u=np.array([[0.0, 2.0, 0.0]]),
        quad_v=np.array([[0.0, 0.0, 2.0]]), quad_normal=np.array([[-1.0, 0.0, 0.0]]),
        sphere_centre=np.array([[0.0, 10.0, 0.0]]), sphere_radius=np.array([1.0]),
        xyz=np.zeros((0, 3)), normal=np.zeros((0, 3)), rgb=np.zeros((0, 3)),
        strength=np.zeros(0), sfm_candidate=np.zeros(0, bool), look_targets=np.zeros((0, 3)),
        look_normals=np.zeros((0, 3)), look_extent=np.zeros((0, 2)), solids=[])
    points = np.array([[10.0, 0.0, 0.0],     # behind the quad
                       [10.0, 3.0, 0.0],     # behind its plane, beside it
                       [5.2, 0.0, 0.0],      # 0.2 m behind: relief within the margin
                       [3.0, 0.0, 0.0],      # in front
                       [0.0, 20.0, 0.0],     # behind the sphere
                       [0.0, 11.0, 0.0],     # on the sphere's far side
                       [0.0, 9.0, 0.0],      # on its near side: its own surface
                       [1.5, 10.0, 0.0]])    # beside it
    hidden = synthetic._occluded(np.zeros(3), points, surfaces, margin=0.5)
    np.testing.assert_array_equal(hidden, [True, False, False, False, True, True, False, False])


@pytest.mark.parametrize("field, value, message", [
    ("num_images", 0, "num_images"),
    ("num_trees", -1, "num_trees"),
    ("pixel_noise", -0.5, "pixel_noise"),
    ("sfm_fraction", 1.5, "sfm_fraction"),
    ("camera_distance", (30.0, 10.0), "camera_distance"),
    ("focal_factor", (0.0, 1.0), "focal_factor"),
    ("overlap_range", (0.3, 1.2), "overlap_range"),
    ("sfm_features", 100, "sfm_features"),
    ("min_covis", 11, "min_covis"),
    ("image_long_side", (), "image_long_side"),
    ("skyline_distance", (30.0, 40.0), "skyline_distance"),
    ("max_depth", 20.0, "max_depth"),
])
def test_bad_config_values_name_the_field(field, value, message):
    with pytest.raises(ConfigError, match=rf"synthetic\.{message}="):
        dataclasses.replace(SyntheticConfig(), **{field: value})


def test_config_round_trips_through_a_dict():
    config = SyntheticConfig(camera_distance=(8.0, 40.0), image_long_side=(800,))
    assert config_lib.from_dict(SyntheticConfig, config_lib.to_dict(config)) == config
    with pytest.raises(ConfigError, match="unknown field"):
        config_lib.from_dict(SyntheticConfig, {"num_image": 3})


def test_bad_source_arguments_are_rejected():
    with pytest.raises(ConfigError, match="mode"):
        SyntheticSource(SMALL, 4, seed=0, mode="test")
    with pytest.raises(ConfigError, match="num_samples"):
        SyntheticSource(SMALL, 0, seed=0)
    with pytest.raises(IndexError, match="out of range"):
        SyntheticSource(SMALL, 4, seed=0).query_of(4)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_source_is_deterministic_per_seed_and_index(mode):
    source = SyntheticSource(SMALL, 6, seed=3, mode=mode, queries_per_scene=3)
    again = SyntheticSource(SMALL, 6, seed=3, mode=mode, queries_per_scene=3)
    assert len(source) == 6
    for index in (0, 4):
        sample, twin = source.get(index), again.get(index)
        np.testing.assert_array_equal(sample.pts2d, twin.pts2d)
        np.testing.assert_array_equal(sample.pts3d_world, twin.pts3d_world)
        np.testing.assert_array_equal(sample.matches_bin, twin.matches_bin)
        chex.assert_shape(sample.matches_bin, (sample.num_3d + 1, sample.num_2d + 1))
        chex.assert_shape(sample.color2d, (sample.num_2d, 3))
        assert sample.color2d.min() >= -1 and sample.color2d.max() <= 1
        if mode == "train":
            # The training protocol: exactly half of each side are outliers.
            assert sample.num_gt_matches == pytest.approx(sample.num_2d / 2, abs=1)
            assert sample.num_gt_matches == pytest.approx(sample.num_3d / 2, abs=1)
    assert source.query_of(0)[0] is source.query_of(2)[0]          # one scene, cached
    assert source.query_of(0)[1] != source.query_of(1)[1]


def test_train_and_eval_scenes_differ():
    train = SyntheticSource(SMALL, 2, seed=0, mode="train").query_of(0)[0]
    evaluation = SyntheticSource(SMALL, 2, seed=0, mode="eval").query_of(0)[0]
    assert train.name != evaluation.name
    assert not (train.point_xyz.shape == evaluation.point_xyz.shape
                and np.array_equal(train.point_xyz, evaluation.point_xyz))
