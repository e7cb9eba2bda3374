"""`localize` on held-out fox queries, against what evaluate reports for them.

The evaluation side is evaluate's pipeline on the same queries and database images:
`prepare colmap`'s scene written in the released format, read back by
`evaluation.load_released_dataset`, then `evaluation.evaluate_run` (samples of
`build_sample(merge="after")`, `pad_batch`, network, merge by max score and mutual best
cells, PnP, metrics). `localize` shares only the network call (`evaluation.NetworkMatcher`)
and the merge's table functions (`merging`) with it. The weights
are random (a small configuration, for speed): the test is that both give the same poses,
not that the poses are good. A stub matcher that returns the ground-truth matches checks
the geometry (intrinsics, keypoints, merge, pose file) against the COLMAP poses.

Queries: the first two that `--query-every 8` picks from the fox model; database: the
images most co-visible with them, linked into a temporary image folder (a few images keep
the test fast).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib

import chex
import numpy as np
import pycolmap
import pytest

from a2gnn_jax import evaluation, localize, metrics
from a2gnn_jax.inference import coarse
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.convert import load_any_checkpoint
from a2gnn_jax.data import colmap, gomatch_format
from a2gnn_jax.data.samples import ground_truth_matches
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import InferenceRecipe, get_recipe
from conftest import require_shared
from small_model import SMALL_MODEL, save_random_checkpoint

TOPK = 4
MAX_KEYPOINTS = 256
BATCH_SIZE = 8
# Small so that its two compilations (evaluate's and the CLI's) stay at a few seconds each.
DETECTION = colmap.PrepareOptions(max_keypoints=MAX_KEYPOINTS)
# The random classifier's probabilities here lie in about 0.05..0.42 (median 0.26): this
# threshold accepts about half of the mutual-assignment pairs.
MATCH_THRESHOLD = 0.25
# localize's recipe, with the test's database images per query and threshold.
RECIPE = get_recipe("default", topk=TOPK, match_threshold=MATCH_THRESHOLD)


@pytest.fixture(scope="module")
def fox_dir() -> pathlib.Path:
    return require_shared("data/fox")


@pytest.fixture(scope="module")
def fox_model(fox_dir) -> colmap.ColmapModel:
    return colmap.read_colmap_model(fox_dir / "sparse/0")


@pytest.fixture(scope="module")
def subset(fox_dir, fox_model, tmp_path_factory):
    """Two held-out queries and their most co-visible images, linked into one folder."""
    names = {image.name: image_id for image_id, image in fox_model.images.items()}
    queries = colmap.every_nth_query(list(names), 8)[:2]
    observed = {i: image.observed_point_ids for i, image in fox_model.images.items()}
    by_id = {i: image.name for i, image in fox_model.images.items()}
    chosen = set(queries)
    for query in queries:
        ranked, _ = colmap.covisibility_ranking(observed, by_id, names[query], sorted(by_id),
                                                TOPK + 1)
        chosen.update(by_id[int(i)] for i in ranked)
    image_dir = tmp_path_factory.mktemp("fox_subset") / "images"
    image_dir.mkdir()
    for name in sorted(chosen):
        os.symlink(fox_dir / "images" / name, image_dir / name)
    return dict(queries=queries, image_dir=image_dir, images=sorted(chosen))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """Random weights of the small model (shapes traced, not compiled: fast), saved and
    restored as the CLI reads them."""
    directory = save_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "small")
    restored, config = load_any_checkpoint(directory)
    assert config == SMALL_MODEL
    return directory, restored


@pytest.fixture(scope="module")
def prepared(fox_dir, subset, tmp_path_factory):
    """The subset as `prepare colmap` writes it, read back by the dataset reader."""
    colmap.quiet_pycolmap()
    options = dataclasses.replace(DETECTION, query_names=tuple(subset["queries"]), topk=TOPK)
    scene, _ = colmap.build_scene(fox_dir / "sparse/0", subset["image_dir"], "fox", options)
    root = tmp_path_factory.mktemp("dataset")
    yml = gomatch_format.write_released_format(root, "fox", [scene], "test")
    config = gomatch_format.read_dataset_config(yml, "fox")
    colmap.write_detection_options(
        root / config.data_processed_dir / "desc_cache/SIFT1024/fox.npy", options)
    loaded = gomatch_format.load_scenes(root, config, "test")[0]
    return root, loaded


@pytest.fixture(scope="module")
def evaluated(prepared, checkpoint):
    """evaluate's per-query records (name -> record) on the prepared subset."""
    root, _ = prepared
    dataset = evaluation.load_released_dataset(root, "test")
    matcher = evaluation.NetworkMatcher.from_recipe(checkpoint[1], SMALL_MODEL, RECIPE, "small")
    # localize's recipe: its merge, solver and refinement.
    settings = evaluation.RunSettings.from_recipe(RECIPE, batch_size=BATCH_SIZE)
    # Stage timing compiles four more functions; it is not what is compared here.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(evaluation.run, "TIMING_BATCHES", 0)   # read by evaluate_run there
        run = evaluation.evaluate_run(matcher, dataset, settings, progress=False)
    return {record["name"]: record for record in run["per_query"]}


def read_status(path: pathlib.Path) -> dict[str, dict]:
    with open(path, newline="") as stream:
        rows = list(csv.DictReader(stream, delimiter="\t"))
    return {row["name"]: row for row in rows}


@pytest.fixture(scope="module")
def localized(fox_dir, subset, prepared, checkpoint, tmp_path_factory):
    """The CLI run on the held-out queries (plus a missing file), pairs = the evaluation's."""
    _, scene = prepared
    out_dir = tmp_path_factory.mktemp("localize")
    pairs = out_dir / "pairs.txt"
    pairs.write_text("".join(
        f"{scene.images[q].name} {scene.images[int(d)].name}\n"
        for q in scene.query_ids for d in scene.images[q].topk))
    queries = [subset["image_dir"] / name for name in subset["queries"]]
    missing = subset["image_dir"] / "not_there.jpg"
    out = out_dir / "poses.txt"
    code = localize.main([
        "--map", str(fox_dir / "sparse/0"), "--map-images", str(subset["image_dir"]),
        "--queries", *map(str, queries + [missing]), "--checkpoint", str(checkpoint[0]),
        "--out", str(out), "--pairs", str(pairs), "--topk", str(TOPK),
        "--max-keypoints", str(MAX_KEYPOINTS), "--batch-size", str(BATCH_SIZE),
        "--match-threshold", str(MATCH_THRESHOLD), "--database-cache", str(out_dir / "cache"),
        # No acceptance rule: the poses are compared with evaluate's, which has none.
        "--min-inliers", "1", "--min-inlier-ratio", "0"])
    assert code == 0
    # The database side came from the cache, built for every database image first.
    assert len(list((out_dir / "cache").glob("*.npz"))) == 1
    return out


def test_cli_poses_give_the_errors_evaluate_reports(localized, evaluated, prepared,
                                                    fox_model):
    _, scene = prepared
    # The poses' recipe is written beside them: localize's, as given on the command line.
    written = json.loads(localize.recipe_path(localized).read_text())
    assert InferenceRecipe.from_dict(written) == dataclasses.replace(
        RECIPE, min_inliers=1, min_inlier_ratio=0.0).resolved()
    poses = localize.read_poses(localized)
    status = read_status(localize.status_path(localized))
    gt = {image.name: image for image in fox_model.images.values()}
    assert set(evaluated) == set(scene.images[q].name for q in scene.query_ids)
    assert any(record["success"] for record in evaluated.values()), "nothing to compare"
    for name, record in evaluated.items():
        row = status[name]
        topk = scene.images[next(q for q in scene.query_ids
                                 if scene.images[q].name == name)].topk[:TOPK]
        expected = [scene.images[int(i)].name for i in topk]
        if record.get("pose_from", "").startswith("image "):   # merge "best": one image's
            expected = [expected[int(record["pose_from"].split()[1])]]
        assert row["database"].split(",") == expected
        assert row["intrinsics"] == "map"
        assert int(row["matches"]) == record["n_matches"]
        assert (row["status"] == "localized") == record["success"]
        assert (name in poses) == record["success"]
        if record["success"]:
            R, t = poses[name]
            assert int(row["inliers"]) >= 4
            np.testing.assert_allclose(float(metrics.rotation_error_deg(gt[name].R, R)),
                                       record["R_err"], rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(float(metrics.translation_error(gt[name].t, t)),
                                       record["t_err"], rtol=1e-5, atol=1e-6)


def test_unreadable_query_is_listed_with_its_reason(localized):
    status = read_status(localize.status_path(localized))
    assert status["not_there.jpg"]["status"] == "failed"
    assert status["not_there.jpg"]["reason"] == "image file missing or unreadable"
    assert "not_there.jpg" not in localize.read_poses(localized)


def test_existing_out_is_not_overwritten(tmp_path):
    out = tmp_path / "poses.txt"
    out.write_text("kept\n")
    code = localize.main(["--map", str(tmp_path), "--queries", "q.jpg", "--checkpoint",
                          str(tmp_path / "none"), "--out", str(out)])
    assert code == 2
    assert out.read_text() == "kept\n"


@pytest.fixture(scope="module")
def colmap_map(fox_dir, subset):
    colmap.quiet_pycolmap()
    return localize.load_colmap_map(fox_dir / "sparse/0", subset["image_dir"], DETECTION)


def test_dataset_map_has_the_database_of_the_colmap_map(prepared, colmap_map):
    root, _ = prepared
    dataset_map = localize.load_dataset_map(root, {})
    assert dataclasses.astuple(dataset_map.detection) == dataclasses.astuple(
        colmap_map.detection)
    assert [d.name for d in dataset_map.database] == [d.name for d in colmap_map.database]
    for from_dataset, from_model in zip(dataset_map.database, colmap_map.database):
        np.testing.assert_array_equal(from_dataset.point_ids, from_model.point_ids)
        np.testing.assert_array_equal(from_dataset.pts3d, from_model.pts3d)
        np.testing.assert_array_equal(from_dataset.color3d, from_model.color3d)


def test_without_pairs_keeps_the_images_with_most_accepted_matches(subset, colmap_map,
                                                                   checkpoint):
    recipe = get_recipe("default", topk=2, match_threshold=MATCH_THRESHOLD)
    matcher = localize.Matcher(checkpoint[1], SMALL_MODEL, recipe, BATCH_SIZE)
    path = subset["image_dir"] / subset["queries"][1]
    result = localize.localize_query(path, colmap_map, matcher, recipe)
    query = localize.prepare_query(path, colmap_map)
    candidates = [d for d in colmap_map.database if d.name != query.name]
    counts = {d.name: int((scores > 0).sum()) for d, scores in zip(candidates,
                                                                    matcher(query, candidates))}
    best = sorted(counts, key=lambda name: (-counts[name], name))[:2]
    assert list(result.database) == best
    assert query.name not in result.database


def test_cli_retrieval_coarse_matches_only_the_colour_shortlist(subset, colmap_map, fox_dir,
                                                                checkpoint, tmp_path, capsys):
    name = subset["queries"][0]
    out = tmp_path / "poses.txt"
    code = localize.main([
        "--map", str(fox_dir / "sparse/0"), "--map-images", str(subset["image_dir"]),
        "--queries", str(subset["image_dir"] / name), "--checkpoint", str(checkpoint[0]),
        "--out", str(out), "--topk", "2", "--retrieval", "coarse", "--coarse-shortlist", "2",
        "--max-keypoints", str(MAX_KEYPOINTS), "--batch-size", str(BATCH_SIZE),
        "--match-threshold", str(MATCH_THRESHOLD), "--min-inliers", "1",
        "--no-database-cache", "--no-second-round"])
    assert code in (0, 1)
    assert "retrieval: coarse" in capsys.readouterr().out
    recipe = json.loads(localize.recipe_path(out).read_text())
    assert (recipe["retrieval"], recipe["coarse_shortlist"]) == ("coarse", 2)
    assert recipe["second_round"] is False
    # the pose rests on images of the colour first stage's 2 best (brute force) only
    query = localize.prepare_query(subset["image_dir"] / name, colmap_map)
    query_hist = coarse.colour_embedding(query.color2d).astype(np.float64)
    others = [image for image in colmap_map.database if image.name != query.name]
    closest = sorted(others, key=lambda image: -float(
        coarse.colour_embedding(image.color3d) @ query_hist))[:2]
    used = read_status(localize.status_path(out))[name]["database"]
    assert set(filter(None, used.split(","))) <= {image.name for image in closest}


class GroundTruthMatcher:
    """Stands in for the network: accepts the ground-truth matches (from the COLMAP pose of
    the query) and nothing else."""

    def __init__(self, pose: tuple[np.ndarray, np.ndarray]):
        self.R, self.t = pose

    def __call__(self, query, databases):
        identity = np.eye(3)
        keypoints = np.asarray(query.pts2d, np.float64)   # bearing vectors: K = identity
        accepted = []
        for image in databases:
            index_2d, index_3d = ground_truth_matches(
                keypoints, image.xyz.astype(np.float64), identity, self.R, self.t)
            image_accepted = np.zeros((len(image.point_ids), query.num_keypoints), bool)
            image_accepted[index_3d, index_2d] = True
            accepted.append(image_accepted)
        return accepted


@pytest.mark.parametrize("query_index", [0, 1])
def test_ground_truth_matches_give_the_colmap_pose(subset, colmap_map, fox_model, tmp_path,
                                                   query_index):
    name = subset["queries"][query_index]
    gt = next(image for image in fox_model.images.values() if image.name == name)
    result = localize.localize_query(subset["image_dir"] / name, colmap_map,
                                     GroundTruthMatcher((gt.R, gt.t)), RECIPE)
    assert result.success, result.reason
    assert result.num_inliers > 50
    out = tmp_path / "poses.txt"
    localize.write_results(out, [result])
    R, t = localize.read_poses(out)[name]
    assert float(metrics.rotation_error_deg(gt.R, R)) < 0.2
    assert float(metrics.translation_error(gt.t, t)) < 0.01 * np.linalg.norm(gt.t)


@pytest.mark.parametrize("seed", range(4))
def test_quaternion_matches_pycolmap(seed):
    rng = np.random.default_rng(seed)
    quaternions = rng.normal(size=(50, 4))
    quaternions[:5, 0] = 0.0          # 180-degree rotations
    quaternions[5:10, 1:] *= 1e-9     # near identity
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    for wxyz in quaternions:
        R = pycolmap.Rotation3d(np.r_[wxyz[1:], wxyz[0]]).matrix()   # pycolmap: x, y, z, w
        q = localize.rotation_to_quaternion(R)
        chex.assert_shape(q, (4,))
        assert q[0] >= 0
        # q and -q are the same rotation; only w = 0 leaves the sign open.
        assert min(np.abs(q - wxyz).max(), np.abs(q + wxyz).max()) < 1e-9
        if wxyz[0] != 0:
            np.testing.assert_allclose(q, np.sign(wxyz[0]) * wxyz, atol=1e-9)


@pytest.mark.parametrize("inliers,matches,accepted", [
    (5, 149, False),   # the most inliers a wrong pose had on the validation scenes
    (4, 40, False),
    (8, 185, True),    # a right top-10 pose of an internet photo: 4 % of the matches
    (150, 215, True),
])
def test_default_acceptance_counts_inliers_not_their_ratio(inliers, matches, accepted):
    reason = get_recipe("default").rejects(inliers, matches, 1)
    assert (reason == "") == accepted
    if not accepted:
        assert "fewer than --min-inliers 8" in reason


@pytest.mark.parametrize("merge,num_images,needed", [
    ("mutual", 10, 8), ("after", 1, 8), ("best", 1, 8),    # one set solved: 8
    ("after", 10, 10), ("best", 2, 10),                    # wrong poses with 8 were seen
])
def test_default_acceptance_asks_more_of_merges_with_more_chance_inliers(merge, num_images,
                                                                          needed):
    rule = get_recipe("default", merge=merge)
    assert rule.rejects(needed, 500, num_images) == ""
    assert f"fewer than --min-inliers {needed}" in rule.rejects(needed - 1, 500, num_images)
    # A rule the user set holds for every merge.
    assert get_recipe("default", merge=merge, min_inliers=5).rejects(5, 500, num_images) == ""
    args = localize.build_parser().parse_args(["--map", "m", "--queries", "q.jpg",
                                               "--checkpoint", "c", "--out", "o.txt"])
    assert args.min_inliers is None


@pytest.mark.parametrize("rule,reason", [
    (dict(min_inliers=10**6), "fewer than --min-inliers 1000000"),
    (dict(min_inliers=1, min_inlier_ratio=1.0), "below --min-inlier-ratio 1"),
])
def test_a_pose_below_the_acceptance_rule_is_not_reported(subset, colmap_map, fox_model,
                                                          tmp_path, rule, reason):
    name = subset["queries"][0]
    gt = next(image for image in fox_model.images.values() if image.name == name)
    result = localize.localize_query(subset["image_dir"] / name, colmap_map,
                                     GroundTruthMatcher((gt.R, gt.t)),
                                     dataclasses.replace(RECIPE, **rule))
    assert not result.success and reason in result.reason
    assert result.num_inliers > 50 and result.R is None     # the inliers stay in the status
    out = tmp_path / "poses.txt"
    localize.write_results(out, [result])
    assert localize.read_poses(out) == {}
    assert read_status(localize.status_path(out))[name]["inliers"] == str(result.num_inliers)


def test_truncated_query_image_is_refused_with_the_reason(subset, colmap_map, fox_model,
                                                          tmp_path):
    name = subset["queries"][0]
    data = (subset["image_dir"] / name).read_bytes()
    truncated = tmp_path / "truncated.jpg"
    truncated.write_bytes(data[:len(data) // 2])      # OpenCV still decodes the top half
    gt = next(image for image in fox_model.images.values() if image.name == name)

    result = localize.localize_query(truncated, colmap_map, GroundTruthMatcher((gt.R, gt.t)),
                                     RECIPE)
    assert not result.success
    assert "truncated or corrupt image file" in result.reason and "truncated.jpg" in result.reason


def test_query_name_with_white_space_is_failed_up_front(colmap_map, tmp_path):
    path = tmp_path / "my query.jpg"
    path.write_bytes(b"not read")

    def matcher(query, databases):
        raise AssertionError("a query the pose file cannot hold was matched")

    result = localize.localize_query(path, colmap_map, matcher, RECIPE)
    assert not result.success and "white space" in result.reason
    out = tmp_path / "poses.txt"
    localize.write_results(out, [result])
    assert read_status(localize.status_path(out))[path.as_posix()]["status"] == "failed"


def test_poses_are_written_as_they_come(tmp_path, monkeypatch):
    """A crash at the third query keeps the first two in the pose and status files."""
    import a2gnn_jax.convert
    good = localize.Localization(name="a.jpg", success=True, R=np.eye(3), t=np.zeros(3),
                                 num_inliers=40)
    outcomes = iter([good, localize.Localization(name="b.jpg", success=False, reason="why")])

    def localize_query(path, *args, **kwargs):
        outcome = next(outcomes, None)
        if outcome is None:
            raise RuntimeError("crash")
        return outcome

    import types
    fake_map = localize.LocalizationMap(name="m", database=[types.SimpleNamespace(name="d")],
                                        cameras={},
                                        detection=DETECTION, image_root=None)
    monkeypatch.setattr(a2gnn_jax.convert, "load_any_checkpoint",
                        lambda path: ({}, SMALL_MODEL))
    monkeypatch.setattr(localize.command, "load_map", lambda args: fake_map)
    monkeypatch.setattr(localize.command, "open_database_cache", lambda *args: None)
    monkeypatch.setattr(localize.command, "Matcher", lambda *args, **kwargs: None)
    monkeypatch.setattr(localize.command, "localize_query", localize_query)
    out = tmp_path / "poses.txt"
    args = localize.parse_args([
        "--map", str(tmp_path), "--queries", "a.jpg", "b.jpg", "c.jpg", "--checkpoint",
        str(tmp_path), "--out", str(out), "--no-database-cache"])
    with pytest.raises(RuntimeError, match="crash"):
        localize.run(args)
    assert list(localize.read_poses(out)) == ["a.jpg"]
    assert list(read_status(localize.status_path(out))) == ["a.jpg", "b.jpg"]


def test_pose_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    results = []
    for index in range(3):
        q = rng.normal(size=4)
        R = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
        results.append(localize.Localization(name=f"q/{index}.jpg", success=True, R=R,
                                             t=rng.normal(size=3), num_inliers=7))
    results.append(localize.Localization(name="bad.jpg", success=False, reason="why"))
    out = tmp_path / "poses.txt"
    localize.write_results(out, results)
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and all(len(line.split()) == 8 for line in lines)
    poses = localize.read_poses(out)
    for result in results[:3]:
        np.testing.assert_allclose(poses[result.name][0], result.R, atol=1e-12)
        np.testing.assert_allclose(poses[result.name][1], result.t, atol=1e-12)
    status = read_status(localize.status_path(out))
    assert status["bad.jpg"]["reason"] == "why" and status["q/0.jpg"]["inliers"] == "7"


@pytest.mark.parametrize("num_images,num_2d", [(1, 5), (3, 7), (4, 2)])
def test_merged_matches_are_the_union_by_point_id(num_images, num_2d):
    rng = np.random.default_rng(num_images)
    xyz_of = rng.normal(size=(12, 3)).astype(np.float32)
    databases, probabilities = [], []
    for _ in range(num_images):
        ids = np.sort(rng.choice(12, rng.integers(1, 9), replace=False))
        databases.append(localize.DatabaseImage(
            image_id=0, name="", point_ids=ids, pts3d=np.zeros((len(ids), 2), np.float32),
            xyz=xyz_of[ids], color3d=np.zeros((len(ids), 3), np.float32)))
        probabilities.append(rng.choice([-1.0, 0.2, 0.7, 0.9], size=(len(ids), num_2d)))
    # The reference's merge: a dense score table over all points, max of accepted scores.
    dense = np.zeros((12, num_2d))
    for image, probability in zip(databases, probabilities):
        for row, point_id in enumerate(image.point_ids):
            dense[point_id] = np.maximum(dense[point_id], np.where(probability[row] > 0.5,
                                                                   probability[row], 0))
    expected_ids, expected_2d = np.nonzero(dense > 0)
    accepted_scores = [np.where(probability > 0.5, probability, 0.0)
                       for probability in probabilities]
    ids, rows, xyz = solve.merged_points([image.point_ids for image in databases],
                                         [image.xyz for image in databases])
    np.testing.assert_array_equal(xyz, xyz_of[ids])

    def matches(merge):
        (match_set,) = solve.match_sets(rows, accepted_scores, len(ids), merge)
        point_rows, keypoints = match_set.point_rows, match_set.keypoints
        return ids[point_rows], keypoints

    point_ids, keypoints = matches("after")
    np.testing.assert_array_equal(point_ids, expected_ids)
    np.testing.assert_array_equal(keypoints, expected_2d)
    # "mutual" (the one-to-one part of localize's default "best"): the dense table's cells that are the best of their
    # point's row and of their keypoint's column (ties: the first).
    expected_mutual = [(point_id, j) for point_id, j in zip(expected_ids, expected_2d)
                       if dense[point_id].argmax() == j and dense[:, j].argmax() == point_id]
    point_ids, keypoints = matches("mutual")
    assert list(zip(point_ids.tolist(), keypoints.tolist())) == expected_mutual


@pytest.mark.parametrize("right_first", [True, False])
def test_solve_best_keeps_the_image_whose_matches_hold_the_pose(right_first):
    rng = np.random.default_rng(5)
    n = 25
    xyz_cam = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)])
    t = np.array([0.1, 0.2, -0.3])
    world = (xyz_cam - t).astype(np.float32)                 # R = identity
    query = localize.QueryImage(name="q.jpg", map_name=None, K=np.eye(3), intrinsics="map",
                                pts2d=(xyz_cam[:, :2] / xyz_cam[:, 2:]).astype(np.float32),
                                color2d=np.zeros((n, 3), np.float32))

    def image(name, ids, xyz):
        return localize.DatabaseImage(image_id=name, name=name, point_ids=ids,
                                      pts3d=np.zeros((n, 2), np.float32), xyz=xyz,
                                      color3d=np.zeros((n, 3), np.float32))

    right = image("right.jpg", np.arange(n), world)
    wrong = image("wrong.jpg", 100 + np.arange(n), rng.normal(size=(n, 3)).astype(np.float32) + [0, 0, 5])
    databases = [right, wrong] if right_first else [wrong, right]
    # keypoint j <-> each image's point j; the wrong image surer, so the merged table's
    # mutual best cells are all its own (and no pose).
    scores = [np.eye(n) * (0.6 if image is right else 0.9) for image in databases]
    # RANSAC's pose alone (no refinement), every pose accepted: the solving is tested.
    recipe = get_recipe("default", refine_pose=False, min_inliers=1)

    def solve_pose(scores, merge):
        solution, merged_xyz = localize.solve_query(query, databases, scores,
                                                    dataclasses.replace(recipe, merge=merge))
        return (solution.estimate, solution.keypoint_index, merged_xyz[solution.point_rows],
                [databases[index] for index in solution.images])

    _, keypoints, _, used = solve_pose(scores, "mutual")
    assert len(keypoints) == n and len(used) == 2
    estimate, keypoints, xyz, used = solve_pose(scores, "best")
    # Kept: the merged cells (the first of the candidates with all n right matches as
    # inliers), solved on both images' matches.
    assert estimate.success and estimate.inliers.sum() == n and len(keypoints) == 2 * n
    assert [image.name for image in used] == [image.name for image in databases]
    np.testing.assert_allclose(estimate.R, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(estimate.t, t, atol=1e-6)
    # An image's own matches win where the merged sets give no pose: a solver that needs
    # half of its matches on the true pose (as RANSAC with few trials does) fails on the
    # merged 10 right + 15 wrong matches and succeeds on the right image's 10.
    def half_right_solver(bvs, xyz, **options):
        cam = np.asarray(xyz, np.float64) + t
        inliers = np.linalg.norm(cam[:, :2] / cam[:, 2:] - bvs, axis=1) < 1e-5
        if inliers.sum() < 4 or inliers.mean() < 0.5:
            return pose_lib.PoseEstimate(False, None, None, np.zeros(len(bvs), bool), "too few")
        return pose_lib.PoseEstimate(True, np.eye(3), t.copy(), inliers)

    disjoint = [np.where(np.arange(n)[None, :] < 10, np.eye(n), 0.0) * 0.9 if image is right
                else np.where(np.arange(n)[None, :] >= 10, np.eye(n), 0.0) * 0.9
                for image in databases]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(pose_lib, "estimate_pose", half_right_solver)
        estimate, keypoints, xyz, used = solve_pose(disjoint, "best")
    assert estimate.success and estimate.inliers.sum() == 10
    assert [image.name for image in used] == ["right.jpg"]
    np.testing.assert_array_equal(keypoints, np.arange(10))
    np.testing.assert_array_equal(xyz, world[:10])
    # No candidate with enough matches: a failure that says so.
    # One match per image: three distinct sets (merged, each image's), none with PnP's 4.
    none = [np.eye(n)[:, ::-1] * (np.arange(n) == 0) * 0.9, np.eye(n) * (np.arange(n) == 1) * 0.9]
    estimate, *_ = solve_pose(none, "best")
    assert not estimate.success
    assert estimate.reason.startswith("no candidate match set gave a pose")


def test_merge_flag_takes_the_merges_localize_can_solve(tmp_path):
    base = ["--map", str(tmp_path), "--queries", "a.jpg", "--checkpoint", str(tmp_path),
            "--out", str(tmp_path / "poses.txt")]
    assert localize.parse_args(base).inference.merge == "best"      # the default recipe's
    assert localize.parse_args(base + ["--merge", "mutual"]).inference.merge == "mutual"
    with pytest.raises(SystemExit):   # "before" merges the points before matching: evaluate's
        localize.parse_args(base + ["--merge", "before"])


@pytest.mark.parametrize("width,height,focal", [(576, 1024, None), (640, 480, None),
                                                (100, 50, 80.0)])
def test_queries_outside_the_map_get_the_pinhole_prior(width, height, focal):
    K = colmap.pinhole_prior_camera(width, height, focal).calibration_matrix()
    expected_focal = 1.2 * max(width, height) if focal is None else focal
    np.testing.assert_allclose(K, [[expected_focal, 0, width / 2],
                                   [0, expected_focal, height / 2], [0, 0, 1]])


def test_a_seed_for_opencvs_ap3p_is_refused_at_parse_time(tmp_path, capsys):
    out = tmp_path / "poses.txt"
    with pytest.raises(SystemExit) as exit_info:
        localize.main(["--map", str(tmp_path), "--queries", "q.jpg", "--checkpoint",
                       str(tmp_path / "none"), "--out", str(out), "--pose-solver", "ap3p",
                       "--ransac-seed", "3"])
    assert exit_info.value.code == 2
    assert "--ransac-seed" in capsys.readouterr().err and not out.exists()
