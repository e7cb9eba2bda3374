"""Sample construction: the reference loader's samples on fox, ground truth vs brute force,
exact outlier-rate control, merge before / after."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest

from a2gnn_jax.data import gomatch_format as gf
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax.data.samples import build_sample
from conftest import require_shared

# Sample field -> field of official_samples.npz.
OFFICIAL_FIELDS = {"pts2d": "pts2d", "pts2d_pix": "pts2d_pix", "pts3d_world": "pts3d",
                   "pts3d": "pts3dm", "color2d": "color2d", "color3d": "color3d",
                   "matches_bin": "matches_bin", "R": "R", "t": "t", "K": "K"}


@pytest.fixture(scope="module")
def fox():
    root = require_shared("released_format/fox")
    config = gf.read_dataset_config(root / "datasets.yml", "fox")
    (scene,) = gf.load_scenes(root, config, "test")
    return scene


def short_name(scene, image_id):
    return pathlib.PurePosixPath(scene.images[image_id].name).name


# ------------------------------------------------------------------ independent references
def brute_force_gt(sample, scene, query_id, threshold=0.001):
    """Mutual NN in normalised coordinates, in float64 from the scene (the sample's float32
    copies would break the near-ties of points that several views triangulated apart)."""
    query = scene.images[query_id]
    K, R, t = query.K, query.R, query.t
    keypoints = np.linalg.inv(K) @ np.c_[sample.pts2d_pix, np.ones(sample.num_2d)].T
    cam = scene.point_xyz[scene.point_rows(sample.point_ids)] @ R.T + t
    front = np.flatnonzero(cam[:, 2] >= 0)
    projected = cam[front, :2] / cam[front, 2:]
    dist = np.sqrt(((keypoints[:2].T[:, None] - projected[None]) ** 2).sum(-1))
    nn_2d, nn_3d = dist.argmin(1), dist.argmin(0)
    i2d = np.flatnonzero((nn_3d[nn_2d] == np.arange(sample.num_2d))
                         & (dist.min(1) < threshold))
    return set(zip(front[nn_2d[i2d]].tolist(), i2d.tolist()))


def located(pairs, sample, scene):
    """(point coordinates, 2D index) of (3D index, 2D index) pairs: the fox model has exact
    duplicate points (same xyz, two ids); which of them wins a tie is the k-d tree's call."""
    xyz = scene.point_xyz[scene.point_rows(sample.point_ids)]
    return {(tuple(xyz[row]), col) for row, col in pairs}


def true_pairs(matches_bin):
    rows, cols = np.nonzero(matches_bin[:-1, :-1])
    return set(zip(rows.tolist(), cols.tolist()))


def assert_valid_assignment(matches_bin):
    assert not matches_bin[-1, -1]
    np.testing.assert_array_equal(matches_bin[:-1].sum(1), 1)
    np.testing.assert_array_equal(matches_bin[:, :-1].sum(0), 1)


# ------------------------------------------------------------------------------- tests
def test_reproduces_official_samples(fox):
    """THE KEY TEST: reader + build_sample == what the reference BaseDataset yields."""
    official = np.load(require_shared("released_format/fox") / "official_samples.npz")
    assert [short_name(fox, q) for q in fox.query_ids] == official["query_names"].tolist()
    for query_id, n2d, n3d in zip(fox.query_ids, official["n2d"], official["n3d"]):
        sample = build_sample(fox, query_id, topk=1, npts=(10, 100000),
                              rng=np.random.default_rng(0))
        name = short_name(fox, query_id)
        assert (sample.num_2d, sample.num_3d) == (n2d, n3d)
        for ours, theirs in OFFICIAL_FIELDS.items():
            expected = official[f"{name}/{theirs}"]
            got = getattr(sample, ours)
            assert got.dtype == expected.dtype and got.shape == expected.shape, (name, ours)
            np.testing.assert_array_equal(got, expected, err_msg=f"{name}/{ours}")


@pytest.mark.parametrize("topk", [1, 3, 10])
def test_merge_before_points_and_ground_truth(fox, topk):
    query_id = fox.query_ids[2]
    sample = build_sample(fox, query_id, topk=topk, npts=(10, 100000))
    retrieved = fox.images[query_id].topk[:topk]
    union = np.unique(np.concatenate([fox.images[i].point_ids for i in retrieved]))
    if topk == 1:
        np.testing.assert_array_equal(sample.point_ids, fox.images[retrieved[0]].point_ids)
    else:
        np.testing.assert_array_equal(sample.point_ids, union)
        first_view = [next(k for k, i in enumerate(retrieved)
                           if pid in set(fox.images[i].point_ids.tolist()))
                      for pid in sample.point_ids.tolist()]
        np.testing.assert_array_equal(sample.db_index, first_view)
    assert_valid_assignment(sample.matches_bin)
    assert (located(true_pairs(sample.matches_bin), sample, fox)
            == located(brute_force_gt(sample, fox, query_id), sample, fox))
    assert sample.num_gt_matches > 50


def test_merge_after_one_sample_per_view_and_merged_ground_truth(fox):
    query_id, topk = fox.query_ids[5], 4
    merged = build_sample(fox, query_id, topk=topk, npts=(10, 100000))
    per_view = build_sample(fox, query_id, topk=topk, merge="after", npts=(10, 100000))
    retrieved = fox.images[query_id].topk[:topk]
    assert len(per_view) == topk
    merged_match = {}
    for row, col in true_pairs(merged.matches_bin):
        merged_match[int(merged.point_ids[row])] = col
    for position, (sample, image_id) in enumerate(zip(per_view, retrieved)):
        np.testing.assert_array_equal(sample.point_ids, fox.images[image_id].point_ids)
        np.testing.assert_array_equal(sample.db_index, position)
        np.testing.assert_array_equal(sample.pts2d, merged.pts2d)
        expected = {(row, merged_match[pid]) for row, pid in enumerate(sample.point_ids.tolist())
                    if pid in merged_match}
        assert true_pairs(sample.matches_bin) == expected
        assert not sample.matches_bin[:-1, :-1].any(0)[sample.matches_bin[-1, :-1]].any()
        np.testing.assert_array_equal(sample.matches_bin[:-1, -1],
                                      ~sample.matches_bin[:-1, :-1].any(1))


@pytest.mark.parametrize("npts", [(100, 1024), (100, 300), (10, 150)])
@pytest.mark.parametrize("seed", [0, 1])
def test_training_outlier_rate_is_exact(fox, npts, seed):
    query_id = fox.query_ids[seed + 3]
    sample = build_sample(fox, query_id, topk=1, npts=npts, outlier_rate=(0.5, 0.5),
                          rng=np.random.default_rng(seed))
    inliers = sample.num_gt_matches
    assert sample.num_2d == sample.num_3d == 2 * inliers
    assert npts[0] <= sample.num_2d <= npts[1]
    assert_valid_assignment(sample.matches_bin)
    # Every kept match is a ground-truth match of the full query (threshold holds).
    full = build_sample(fox, query_id, topk=1, npts=(10, 100000))
    full_pairs = {(int(full.point_ids[r]), tuple(full.pts2d_pix[c])) for r, c in
                  true_pairs(full.matches_bin)}
    kept = {(int(sample.point_ids[r]), tuple(sample.pts2d_pix[c])) for r, c in
            true_pairs(sample.matches_bin)}
    assert kept <= full_pairs and len(kept) == inliers
    # Outliers are outliers of the full query.
    matched_ids = {p for p, _ in full_pairs}
    outlier_rows = np.flatnonzero(sample.matches_bin[:-1, -1])
    assert not set(sample.point_ids[outlier_rows].tolist()) & matched_ids


def test_training_orders_are_shuffled_and_seeded(fox):
    kwargs = dict(topk=1, npts=(100, 1024), outlier_rate=(0.5, 0.5))
    query_id = fox.query_ids[0]
    a = build_sample(fox, query_id, rng=np.random.default_rng(4), **kwargs)
    b = build_sample(fox, query_id, rng=np.random.default_rng(4), **kwargs)
    c = build_sample(fox, query_id, rng=np.random.default_rng(5), **kwargs)
    np.testing.assert_array_equal(a.pts2d, b.pts2d)
    np.testing.assert_array_equal(a.matches_bin, b.matches_bin)
    assert not np.array_equal(a.point_ids, c.point_ids)
    # Shuffled: inliers are not all first.
    assert not a.matches_bin[:a.num_gt_matches, :-1].any(1).all()
    unshuffled = build_sample(fox, query_id, rng=np.random.default_rng(4), shuffle=False,
                              **kwargs)
    assert unshuffled.matches_bin[:unshuffled.num_gt_matches, :-1].any(1).all()


@pytest.mark.parametrize("maximum", [64, 300])
def test_eval_subsamples_above_the_maximum(fox, maximum):
    query_id = fox.query_ids[1]
    full = build_sample(fox, query_id, topk=3, npts=(10, 100000))
    sample = build_sample(fox, query_id, topk=3, npts=(10, maximum),
                          rng=np.random.default_rng(2))
    assert sample.num_3d == maximum and sample.num_2d == min(maximum, full.num_2d)
    # The 2D side keeps its sorted order when subsampled.
    full_rows = {tuple(p): i for i, p in enumerate(full.pts2d_pix.tolist())}
    rows = [full_rows[tuple(p)] for p in sample.pts2d_pix.tolist()]
    assert rows == sorted(set(rows))
    assert set(sample.point_ids.tolist()) <= set(full.point_ids.tolist())
    assert len(set(sample.point_ids.tolist())) == maximum
    assert_valid_assignment(sample.matches_bin)
    assert (located(true_pairs(sample.matches_bin), sample, fox)
            == located(brute_force_gt(sample, fox, query_id), sample, fox))


@pytest.mark.parametrize("kwargs,needle", [
    (dict(npts=(5000, 10000)), "fewer than npts[0]=5000"),
    (dict(npts=(5000, 10000), outlier_rate=(0.5, 0.5)), "cannot give outlier_rate"),
])
def test_unusable_samples_raise(fox, kwargs, needle):
    with pytest.raises(BadSampleError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        build_sample(fox, fox.query_ids[0], **kwargs)


def test_bad_arguments(fox):
    with pytest.raises(ValueError, match="merge"):
        build_sample(fox, fox.query_ids[0], merge="sideways")
    with pytest.raises(ValueError, match="merge='before'"):
        build_sample(fox, fox.query_ids[0], merge="after", outlier_rate=0.5)
    with pytest.raises(BadSampleError, match="not an image"):
        build_sample(fox, -1)
