"""The real demo scene shipped with the package (a2gnn_jax/demo/, `demo_dataset`).

Checked against its source, the COLMAP model in the shared fixtures (read here with
pycolmap, not the package's reader), and by numpy brute force: the ties of 3D points to
keypoints, the co-visibility ranking, descriptors that match across views, and the
oracle row (ground-truth matches through the benchmark's PnP) localising every query.
"""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from a2gnn_jax import evaluation
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax.evaluation import datasets
from conftest import require_shared

SOURCE_MODEL = "data/cyprus_arch/sparse/0"
NUM_IMAGES = 10            # ../shared/data/cyprus_arch/SOURCE.md: 10 / 10 registered
NUM_POINTS = 5586          # its 3D points


@pytest.fixture(scope="module")
def demo():
    return datasets.demo_dataset()


@pytest.fixture(scope="module")
def model():
    return pycolmap.Reconstruction(str(require_shared(SOURCE_MODEL)))


def _project(K, R, t, xyz):
    camera = xyz @ R.T + t
    pixels = camera @ K.T
    return pixels[:, :2] / pixels[:, 2:], camera[:, 2]


def test_demo_ships_with_the_package():
    path = datasets.demo_path()
    assert path.is_file(), f"{path}: the demo scene is missing from the package"
    assert 100_000 < len(path.read_bytes()) < 3_000_000


def test_demo_agrees_with_its_colmap_model(demo, model):
    scene, = demo.scenes
    assert demo.has_descriptors and demo.num_queries == NUM_IMAGES
    assert len(model.images) == NUM_IMAGES and len(model.points3D) == NUM_POINTS
    # Every registered image is a database image and a query (--query-every 1), by name.
    by_name = {image.name: image for image in model.images.values()}
    assert sorted(record.name for record in scene.images.values()) == sorted(by_name)
    assert [scene.images[q].name for q in scene.query_ids] == sorted(by_name)
    for image_id, record in scene.images.items():
        source = by_name[record.name]
        assert image_id == source.image_id
        camera = model.cameras[source.camera_id]
        f, cx, cy = camera.params[:3]
        np.testing.assert_allclose(record.K, [[f, 0, cx], [0, f, cy], [0, 0, 1]], rtol=1e-12)
        assert (record.width, record.height) == (camera.width, camera.height)
        pose = source.cam_from_world()
        np.testing.assert_allclose(record.R, pose.rotation.matrix(), atol=1e-10)
        np.testing.assert_allclose(record.t, pose.translation, atol=1e-10)
        observed = {p.point3D_id for p in source.points2D if p.has_point3D()}
        assert len(record.observed_point_ids) == len(observed)
        assert set(record.observed_point_ids.tolist()) == observed
        assert set(record.point_ids.tolist()) <= observed
        assert len(record.keypoints) == len(record.colors) == len(record.descriptors)
        assert len(np.unique(record.keypoints, axis=0)) == len(record.keypoints) <= 1024
    assert sorted(scene.point_ids.tolist()) == sorted(model.points3D)
    xyz = np.stack([model.points3D[int(p)].xyz for p in scene.point_ids])
    rgb = np.stack([model.points3D[int(p)].color for p in scene.point_ids])
    np.testing.assert_allclose(scene.point_xyz, xyz, atol=1e-12)
    np.testing.assert_array_equal(scene.point_rgb, rgb)


def test_demo_topk_is_the_covisibility_ranking(demo, model):
    """Database images ranked by 3D points shared with the query, most first, ties by
    name, none that share no point (the prepare tool's retrieval)."""
    scene, = demo.scenes
    observed = {image.image_id: {p.point3D_id for p in image.points2D if p.has_point3D()}
                for image in model.images.values()}
    names = {image.image_id: image.name for image in model.images.values()}
    for query_id in scene.query_ids:
        shared = [(-len(observed[query_id] & observed[other]), names[other], other)
                  for other in observed if other != query_id]
        expected = [other for count, _, other in sorted(shared) if count < 0][:10]
        assert scene.images[query_id].topk.tolist() == expected


def test_demo_ties_are_mutual_nearest_projections(demo):
    """Each image's 3D points are tied to keypoints as brute-force mutual nearest
    neighbours of their projections (no distance limit), most of them within pixels."""
    scene, = demo.scenes
    rows = {int(p): i for i, p in enumerate(scene.point_ids)}
    for record in scene.images.values():
        ids = record.observed_point_ids
        pixels, depth = _project(record.K, record.R, record.t,
                                 scene.point_xyz[[rows[int(p)] for p in ids]])
        pixels, ids = pixels[depth >= 0], ids[depth >= 0]
        distance = np.linalg.norm(record.keypoints[:, None] - pixels[None], axis=-1)
        to_point, to_keypoint = distance.argmin(1), distance.argmin(0)
        mutual = np.flatnonzero(to_keypoint[to_point] == np.arange(len(record.keypoints)))
        np.testing.assert_array_equal(record.point_keypoint_index, mutual)
        # COLMAP keeps some points at (nearly, 1e-13 px) identical coordinates: the tied
        # point is one of the keypoint's nearest (and has that keypoint as its nearest),
        # not always argmin's.
        column = {int(p): i for i, p in enumerate(ids)}
        stored = np.array([column[int(p)] for p in record.point_ids])
        tied = distance[mutual, stored]
        np.testing.assert_allclose(tied, distance[mutual].min(1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(tied, distance[:, stored].min(0), rtol=0, atol=1e-9)
        assert np.median(tied) < 2.0, (record.name, np.median(tied))


def test_demo_descriptors_match_across_views(demo):
    """Mutual nearest SIFT descriptors between a query and its first database image's
    tied keypoints are right (the 3D point projects within 4 px of the query keypoint)
    far more often than chance: the descriptors belong to their keypoints."""
    scene, = demo.scenes
    rows = {int(p): i for i, p in enumerate(scene.point_ids)}
    fractions = []
    for query_id in scene.query_ids:
        query = scene.images[query_id]
        database = scene.images[int(query.topk[0])]
        d2 = query.descriptors / np.linalg.norm(query.descriptors, axis=1, keepdims=True)
        d3 = database.descriptors[database.point_keypoint_index]
        d3 = d3 / np.linalg.norm(d3, axis=1, keepdims=True)
        similarity = d3 @ d2.T
        best2d, best3d = similarity.argmax(1), similarity.argmax(0)
        mutual = np.flatnonzero(best3d[best2d] == np.arange(len(d3)))
        xyz = scene.point_xyz[[rows[int(p)] for p in database.point_ids[mutual]]]
        pixels, _ = _project(query.K, query.R, query.t, xyz)
        error = np.linalg.norm(pixels - query.keypoints[best2d[mutual]], axis=1)
        fractions.append(np.mean(error < 4.0))
    assert np.median(fractions) > 0.3, fractions


def test_demo_oracle_localises_every_query(demo):
    """Ground-truth matches through the protocol's PnP-RANSAC: the poses are right."""
    results = evaluation.run_benchmark([evaluation.OracleMatcher()], demo, topks=[1],
                                       progress=False)
    run, = results["runs"]
    assert run["n_queries"] == NUM_IMAGES and run["failed"] == 0
    assert run["auc_px"]["5"] > 85.0 and run["auc_px"]["10"] > 90.0, run["auc_px"]
    assert run["mean_gt_matches"] > 100


def test_write_demo_file_round_trip_and_refusals(demo, tmp_path):
    path = datasets.write_demo_file(demo, tmp_path / "again.npz")
    again = datasets.demo_dataset(path)
    first, second = demo.scenes[0], again.scenes[0]
    assert second.query_ids == first.query_ids and again.has_descriptors
    for image_id, record in first.images.items():
        copy = second.images[image_id]
        for field in ("keypoints", "colors", "descriptors", "point_ids",
                      "point_keypoint_index", "topk", "observed_point_ids", "K", "R", "t"):
            np.testing.assert_array_equal(getattr(copy, field), getattr(record, field))
    with pytest.raises(FileExistsError, match="again.npz exists"):
        datasets.write_demo_file(demo, path)
    fields = dict(np.load(path))
    del fields["topk"]
    np.savez(tmp_path / "broken.npz", **fields)
    with pytest.raises(BadSampleError, match=r"broken\.npz: missing field\(s\) \['topk'\]"):
        datasets.demo_dataset(tmp_path / "broken.npz")
