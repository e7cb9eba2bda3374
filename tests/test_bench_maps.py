"""`bench --map-sizes`: the synthetic city, the co-visibility truth against a brute-force
count and the generator's own ranking, the shortlist against a per-image ranking of the
same matcher and `localize.retrieve`, the extrapolation, and the refusal of retrieval
ways that are not built."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from a2gnn_jax import bench, bench_inputs, bench_maps, localize
from a2gnn_jax.inference import coarse
from a2gnn_jax.config import to_dict
from a2gnn_jax.inference.recipe import get_recipe
from a2gnn_jax.network import geometry
from small_model import SMALL_MODEL

MODEL_SPEC = {"config": to_dict(SMALL_MODEL), "seed": 0, "checkpoint": None}


def brute_force_covisible(query_observed, observed_by_name, overlap_range, limit):
    """Python sets: shared points, the overlap rule, ranked by shared count then name."""
    query = set(int(i) for i in query_observed)
    rows = []
    for name, points in observed_by_name.items():
        shared = len(query & set(int(i) for i in points))
        if shared and overlap_range[0] <= shared / len(query) <= overlap_range[1]:
            rows.append((-shared, name))
    return [name for _, name in sorted(rows)[:limit]]


def test_covisible_images_is_the_brute_force_count():
    rng = np.random.default_rng(0)
    query = rng.choice(200, 60, replace=False)
    observed = {f"{i:03d}.jpg": rng.choice(200, rng.integers(0, 120), replace=False)
                for i in range(25)}
    observed["dup.jpg"] = np.concatenate([query[:30], query[:30]])   # repeats count once
    for overlap_range, limit in (((0.35, 1.0), 10), ((0.0, 1.0), 5), ((0.2, 0.5), 25)):
        got = bench_maps.covisible_images(query, list(observed), list(observed.values()),
                                          overlap_range, limit)
        assert got == brute_force_covisible(query, observed, overlap_range, limit)
    assert bench_maps.covisible_images(np.zeros(0, np.int64), ["a"], [query], (0, 1), 3) == []


def test_covisible_images_is_the_generators_topk():
    # The generator ranks a query's topk by the same rule over every other image.
    generated = bench_maps.tile_scene(0, seed=0, tile_images=30)
    scene = generated.scene
    overlap_range = bench_maps.synthetic.SyntheticConfig().overlap_range
    for query_id in scene.query_ids[:4]:
        others = [i for i in sorted(scene.images) if i != query_id]
        got = bench_maps.covisible_images(
            scene.images[query_id].observed_point_ids, [scene.images[i].name for i in others],
            [scene.images[i].observed_point_ids for i in others], overlap_range, 10)
        assert got == [scene.images[i].name for i in scene.images[query_id].topk]


def test_shortlist_recall_counts_the_covisible_kept():
    assert bench_maps.shortlist_recall(["a", "b", "c"], ["b", "d"]) == 0.5
    assert bench_maps.shortlist_recall(["a"], ["a"]) == 1.0
    assert bench_maps.shortlist_recall(["a"], []) is None


@pytest.fixture(scope="module")
def city():
    # 128 points per side at most: one padding bucket, few programs to compile.
    return bench_maps.build_city(40, num_queries=2, tile_images=30, seed=0, max_points=128)


def test_city_has_the_size_and_keeps_tiles_and_queries_apart(city):
    database = city.localization_map.database
    assert len(database) == 40
    names = [image.name for image in database]
    assert names == sorted(names) and len(set(names)) == 40
    tiles = {name.split("/")[0] for name in names}
    assert tiles == {"tile00000", "tile00001"}
    query_names = {query.query.name for query in city.queries}
    assert len(query_names) == 2 and not query_names & set(names)
    by_tile = {tile: set() for tile in tiles}
    for image in database:
        ids = set(image.point_ids.tolist())
        assert ids <= set(city.observed[image.name].tolist())  # tied points are observed
        by_tile[image.name.split("/")[0]] |= ids
    assert not by_tile["tile00000"] & by_tile["tile00001"]
    # Tile 1 is moved 1 km: its points lie around (1000, 0, 0), tile 0's around the origin.
    centre = {tile: np.mean([image.xyz.mean(0) for image in database
                             if image.name.startswith(tile)], axis=0) for tile in tiles}
    assert np.linalg.norm(centre["tile00001"] - centre["tile00000"] - [1000, 0, 0]) < 200


def test_a_moved_tile_keeps_what_its_cameras_see():
    # Tile 1 moved by its offset: the query's moved pose sees the moved points as the
    # generator's pose saw the original ones.
    scene = bench_maps.tile_scene(1, seed=0, tile_images=30).scene
    query_id = scene.query_ids[0]
    other = next(i for i in sorted(scene.images) if i != query_id)
    original = bench_maps.database_image(scene, other, 1024, np.random.default_rng(0))
    moved = bench_maps._moved_database_image(original, 1)
    query = bench_maps._bench_query(scene, query_id, 1, (0.35, 1.0), 1024,
                                    np.random.default_rng(0))
    record = scene.images[query_id]
    seen, depth = geometry.bearing_vectors_of_world_points(
        moved.xyz.astype(np.float64), query.R, query.t)
    truth, truth_depth = geometry.bearing_vectors_of_world_points(
        original.xyz.astype(np.float64), record.R, record.t)
    # (float32 world coordinates 1 km out: ~1e-4 m of round-off)
    np.testing.assert_allclose(depth, truth_depth, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(seen, truth, rtol=1e-3, atol=1e-3)
    assert moved.name == f"tile00001/{original.name}"
    np.testing.assert_array_equal(moved.point_ids - original.point_ids,
                                  bench_maps.POINT_ID_STRIDE)
    np.testing.assert_array_equal(query.observed - record.observed_point_ids,
                                  bench_maps.POINT_ID_STRIDE)
    np.testing.assert_array_equal(moved.pts3d, original.pts3d)


@pytest.fixture(scope="module")
def small_network(city):
    params, config = bench_inputs.load_model({**MODEL_SPEC, "precision": "float32"})
    recipe = get_recipe(localize.DEFAULT_RECIPE, topk=3, match_threshold=0.0, max_points=128)
    return params, config, recipe


def test_shortlist_is_the_per_image_ranking_and_localize_retrieve(city, small_network, tmp_path):
    params, config, recipe = small_network
    small = bench_maps.BenchMap(
        localization_map=localize.LocalizationMap(
            name="ten", database=city.localization_map.database[:10], cameras={},
            detection=city.localization_map.detection),
        observed=city.observed, queries=city.queries[:1])
    args = argparse.Namespace(no_database_cache=False, map=tmp_path / "map",
                              database_cache=tmp_path / "cache", batch_size=4)
    cache = localize.open_database_cache(args, params, config, small.localization_map)
    assert len(cache.entries) == 10
    matcher = localize.Matcher(params, config, recipe, 4, database_cache=cache)
    settings = bench_maps.MapBenchSettings(map_size=10, queries=1, shortlist=3, batch_size=4)
    search = bench_maps.exhaustive_search(small, matcher, settings)
    assert (search.images_matched, search.extrapolated, search.devices) == (10, False, 1)
    result = bench_maps.time_query(small.queries[0], small, search, recipe, 3)

    query = small.queries[0].query
    database = small.localization_map.database
    counts = [int((matcher(query, [image])[0] > 0).sum()) for image in database]
    ranked = sorted(range(10), key=lambda i: (-counts[i], database[i].name))[:3]
    assert result["shortlist"] == [database[i].name for i in ranked]
    kept, _ = localize.retrieve(query, small.localization_map, None, 3, matcher)
    assert result["shortlist"] == [image.name for image in kept]
    assert result["images_matched"] == 10 and result["retrieval_ms"] > 0
    names = [image.name for image in database]
    covisible = brute_force_covisible(small.queries[0].observed,
                                      {name: city.observed[name] for name in names},
                                      small.queries[0].overlap_range, 3)
    assert result["covisible"] == covisible
    assert result["recall"] == pytest.approx(
        len(set(covisible) & set(result["shortlist"])) / len(covisible))

    # Above max_matched: a strided sample is matched, the time scaled, no recall.
    search = bench_maps.exhaustive_search(small, matcher, dataclasses.replace(settings,
                                                                              max_matched=4))
    sampled = bench_maps.time_query(small.queries[0], small, search, recipe, 3)
    assert sampled["images_matched"] == 4 and sampled["recall"] is None
    assert [image.name for image in bench_maps.strided_sample(database, 4)] == \
        [names[0], names[3], names[6], names[9]]


def test_measure_map_size_reports_every_field():
    result = bench_maps.measure_map_size(
        bench_maps.MapBenchSettings(map_size=10, queries=1, batch_size=8, max_points=128),
        MODEL_SPEC)
    assert result["map_size"] == 10 and result["queries_timed"] == 1
    assert result["extrapolated"] is False and result["topk_matching_ms"] == 0.0
    assert result["ms_per_query"] == pytest.approx(result["retrieval_ms"] + result["pose_ms"])
    assert result["second_round"] is False and result["second_round_ms"] == 0.0
    assert 0.0 <= result["shortlist_recall"] <= 1.0
    hits = [bool(set(q["shortlist"]) & set(q["covisible"])) for q in result["per_query"]
            if q["covisible"]]
    assert hits and result["shortlist_hit"] == sum(hits) / len(hits)
    assert result["peak_rss_mb"] > 0 and result["cache_mb"] > 0
    assert len(result["per_query"][0]["shortlist"]) == 10


def test_unknown_retrieval_is_refused(capsys):
    assert [bench_maps.check_retrieval(name) for name in ("exhaustive", "coarse")] == \
        ["exhaustive", "coarse"]
    with pytest.raises(ValueError, match="expected one of exhaustive, coarse"):
        bench_maps.MapBenchSettings(map_size=10, retrieval="global")
    assert bench.main(["--map-sizes", "10", "--retrieval", "global"]) == 2
    assert "expected one of" in capsys.readouterr().err
    assert bench.main(["--retrieval", "exhaustive"]) == 2
    assert "--map-sizes only" in capsys.readouterr().err


def test_coarse_search_matches_the_colour_shortlist_then_ranks_by_matches(
        city, small_network, tmp_path):
    params, config, recipe = small_network
    args = argparse.Namespace(no_database_cache=False, map=tmp_path / "map",
                              database_cache=tmp_path / "cache", batch_size=4)
    cache = localize.open_database_cache(args, params, config, city.localization_map)
    matcher = localize.Matcher(params, config, recipe, 4, database_cache=cache)
    settings = bench_maps.MapBenchSettings(map_size=40, queries=1, shortlist=3,
                                           retrieval="coarse", coarse_shortlist=6,
                                           batch_size=4)
    first_round = dataclasses.replace(recipe, second_round=False)
    search = bench_maps.coarse_search(city, matcher, settings, first_round)
    assert (search.images_matched, search.extrapolated) == (6, False)
    assert search.second_round is None
    bench_query = city.queries[0]
    result = bench_maps.time_query(bench_query, city, search, first_round, 3)
    assert result["second_round_ms"] == 0.0 and result["second_round_kept"] is False

    # the first stage: the 6 best Bhattacharyya coefficients of colour histograms
    database = city.localization_map.database
    query_hist = coarse.colour_embedding(bench_query.query.color2d).astype(np.float64)
    scores = [float(coarse.colour_embedding(image.color3d) @ query_hist) for image in database]
    first = sorted(range(len(database)), key=lambda i: (-scores[i], i))[:6]
    assert search.first_stage(bench_query.query) == [database[i].name for i in first]
    # then the matcher's counts over those 6 alone
    counts = {i: int((matcher(bench_query.query, [database[i]])[0] > 0).sum()) for i in first}
    ranked = sorted(first, key=lambda i: (-counts[i], database[i].name))[:3]
    assert result["shortlist"] == [database[i].name for i in ranked]
    assert result["first_stage_recall"] == bench_maps.shortlist_recall(
        [database[i].name for i in first], result["covisible"])
    assert result["topk_matching_ms"] == pytest.approx(result["retrieval_ms"]
                                                       - result["first_stage_ms"])

    # with the recipe's second round: what localize.second_round gives from that pose
    search = bench_maps.coarse_search(city, matcher, settings, recipe)
    second = bench_maps.time_query(bench_query, city, search, recipe, 3)
    kept = [database[i] for i in ranked]
    solution, _ = localize.solve_query(bench_query.query, kept,
                                       matcher(bench_query.query, kept), recipe)
    point_index = localize.second_round_index(recipe, city.localization_map,
                                              localize.coarse_index_of(city.localization_map))
    expected = localize.second_round(bench_query.query, city.localization_map, matcher,
                                     recipe, point_index, kept,
                                     matcher(bench_query.query, kept), solution)
    assert second["second_round_kept"] is (expected is not None)
    assert second["shortlist"] == ([image.name for image in expected[0]] if expected
                                   else result["shortlist"])


def test_real_map_joins_scenes_with_disjoint_points_and_leave_one_out_queries(
        shared_dir, tmp_path):
    for scene in ("statue", "british_museum"):
        (tmp_path / scene).symlink_to(shared_dir / "data" / scene)
    real = bench_maps.build_real_map(tmp_path, queries_per_scene=2, max_points=256)
    names = [image.name for image in real.localization_map.database]
    assert names == sorted(names) and {name.split("/")[0] for name in names} == \
        {"statue", "british_museum"}
    ids = {scene: set(np.concatenate([image.point_ids for image in real.localization_map.database
                                      if image.name.startswith(scene + "/")]).tolist())
           for scene in ("statue", "british_museum")}
    assert not ids["statue"] & ids["british_museum"]
    assert len(real.queries) == 4
    for bench_query in real.queries:
        query = bench_query.query
        assert query.map_name == query.name and query.name in real.observed
        assert bench_query.tolerance > 0 and len(query.pts2d) <= 256
        # its own SfM matches project onto their keypoints under its true pose
        projected = geometry.project_to_pixels(bench_query.truth_xyz, query.K, bench_query.R,
                                               bench_query.t)
        assert len(projected) >= 10
        assert np.median(np.linalg.norm(projected - bench_query.truth_pixels, axis=1)) < 2.0
        scene = query.name.split("/")[0]
        assert set(bench_query.observed.tolist()) <= ids[scene] | set(
            real.observed[query.name].tolist())
    with pytest.raises(ValueError, match="no scene folder"):
        bench_maps.build_real_map(tmp_path / "statue" / "images", 1)


def test_warm_up_compiles_every_query_bucket_against_every_database_bucket():
    calls = []

    class Recorder:
        buckets = (128, 256, 512, 1024)

        def __call__(self, query, images):
            calls.append((query.name, tuple(len(image.point_ids) for image in images)))

    def query(name, keypoints):
        return localize.QueryImage(name=name, map_name=None, K=np.eye(3), intrinsics="",
                                   pts2d=np.zeros((keypoints, 2), np.float32),
                                   color2d=np.zeros((keypoints, 3), np.float32),
                                   image_size=(640, 480))

    def image(name, points):
        return localize.DatabaseImage(image_id=name, name=name,
                                      point_ids=np.arange(points), pts3d=np.zeros((points, 2)),
                                      xyz=np.zeros((points, 3)), color3d=np.zeros((points, 3)))

    queries = [query("a", 1000), query("b", 900), query("c", 200), query("d", 130)]
    database = [image("x", 300), image("y", 100), image("z", 400)]
    bench_maps.search.warm_up(Recorder(), queries, database)
    # one query of each bucket (a: 1024, c: 256), one image of each (x: 512, y: 128)
    expected = {(q, shape) for q in ("a", "c") for shape in ((300,), (300, 300), (100,),
                                                              (100, 100))}
    assert set(calls) == expected and len(calls) == len(expected)


def kabsch(source, target):
    """The least-squares rotation R and shift s with target ~ source @ R.T + s (SVD)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((target - target_mean).T @ (source - source_mean))
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return R, target_mean - source_mean @ R.T


def test_replicated_real_map_adds_moved_recoloured_copies_no_query_sees(shared_dir, tmp_path):
    for scene in ("statue", "british_museum"):
        (tmp_path / scene).symlink_to(shared_dir / "data" / scene)
    real = bench_maps.build_real_map(tmp_path, queries_per_scene=2, max_points=256)
    copied = bench_maps.build_real_map(tmp_path, queries_per_scene=2, max_points=256,
                                       map_size=len(real.localization_map.database) * 2 + 5)
    database = {image.name: image for image in copied.localization_map.database}
    assert len(database) == len(real.localization_map.database) * 2 + 5
    originals = {image.name: image for image in real.localization_map.database}
    copies = {name: image for name, image in database.items() if name.startswith("copy")}
    assert {name: image.name for name, image in database.items() if name in originals} == \
        {name: name for name in originals}            # the scenes themselves, unchanged
    assert sorted(name.split("/")[0] for name in copies) == \
        ["copy001"] * len(originals) + ["copy002"] * 5         # the last copy cut
    ids = {name: set(image.point_ids.tolist()) for name, image in database.items()}
    for name, image in copies.items():
        copy, scene, image_name = name.split("/")
        original = originals[f"{scene}/{image_name}"]
        for other, other_ids in ids.items():          # a copy's points are its own
            if other.split("/")[:2] != [copy, scene]:
                assert not ids[name] & other_ids, (name, other)
        stride = bench_maps.POINT_ID_STRIDE
        source_ids = image.point_ids % stride
        row = {point: i for i, point in enumerate((original.point_ids % stride).tolist())}
        common = [i for i, point in enumerate(source_ids.tolist()) if point in row]
        assert len(common) >= 10
        rows = [row[int(source_ids[i])] for i in common]
        # moved rigidly (residual: the jitter), bearings as the camera moved with them
        R, shift = kabsch(original.xyz[rows].astype(np.float64),
                          image.xyz[common].astype(np.float64))
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0.99
        assert not np.allclose(R, np.eye(3), atol=0.05)
        moved = original.xyz[rows] @ R.T + shift
        extent = np.linalg.norm(original.xyz[rows] - original.xyz[rows].mean(0), axis=1)
        assert np.median(np.linalg.norm(image.xyz[common] - moved, axis=1)) < \
            0.05 * np.median(extent)
        assert np.median(np.abs(image.pts3d[common] - original.pts3d[rows])) < 0.01
        # recoloured: not the same colours, still close to them
        difference = np.abs(image.color3d[common] - original.color3d[rows])
        assert difference.mean() > 0.01 and np.median(difference) < 0.5
    for bench_query in copied.queries:       # the queries are the real scenes', as before
        truth = brute_force_covisible(bench_query.observed, copied.observed,
                                      bench_query.overlap_range, 10)
        assert truth and not any(name.startswith("copy") for name in truth)
    assert [q.query.name for q in copied.queries] == [q.query.name for q in real.queries]
    with pytest.raises(ValueError, match="holds at least as many"):
        bench_maps.build_real_map(tmp_path, 1, 256, map_size=5)


SHARDED_SCRIPT = """
import json, sys
import jax, numpy as np
sys.path[:0] = [sys.argv[1], sys.argv[1] + "/tests"]
from a2gnn_jax import bench_inputs, bench_maps, localize, sharded_retrieval
from a2gnn_jax.config import to_dict
from a2gnn_jax.inference import database_cache
from a2gnn_jax.inference.recipe import get_recipe
from small_model import SMALL_MODEL

params, config = bench_inputs.load_model({"config": to_dict(SMALL_MODEL), "seed": 0,
                                    "precision": "float32"})
# Every mutual pair a match and 4 inliers a pose: random weights still give poses.
recipe = get_recipe("default", topk=3, match_threshold=0.0, max_points=128, min_inliers=4)
city = bench_maps.build_city(12, num_queries=2, seed=0, max_points=128)
cache = database_cache.DatabaseCache(params, config, 4)
matcher = localize.Matcher(params, config, recipe, 4, database_cache=cache)
out = {"devices": len(jax.devices()), "runs": {}, "retrieve": []}
for count in (1, 2):
    sharded = sharded_retrieval.ShardedDatabase(
        matcher, city.localization_map.database,
        sharded_retrieval.device_mesh(jax.devices()[:count]), images_per_step=2)
    runs = []
    for query in city.queries:
        kept, scores = sharded_retrieval.retrieve(query.query, sharded, 3, matcher)
        solution, _ = localize.solve_query(query.query, kept, scores, recipe)
        runs.append({"counts": sharded.counts(query.query).tolist(),
                     "kept": [image.name for image in kept], "success": solution.success,
                     "R": None if solution.R is None else np.asarray(solution.R).tolist(),
                     "t": None if solution.t is None else np.asarray(solution.t).tolist(),
                     "shards": len(next(iter(sharded._groups)).keys3d["pts3d"].sharding
                                   .device_set),
                     "held": sorted(sharded.bytes_per_device().values())})
    out["runs"][count] = runs
for query in city.queries:
    kept, scores = localize.retrieve(query.query, city.localization_map, None, 3, matcher)
    counts = [int((matcher(query.query, [image])[0] > 0).sum())
              for image in city.localization_map.database]
    out["retrieve"].append({"kept": [image.name for image in kept], "counts": counts})
print("RESULT " + json.dumps(out))
"""


def test_sharded_database_on_two_devices_gives_the_one_device_shortlist_and_poses(tmp_path):
    from conftest import REPO_ROOT, subprocess_xla_flags

    script = tmp_path / "sharded.py"
    script.write_text(SHARDED_SCRIPT)
    env = {**os.environ,
           "XLA_FLAGS": subprocess_xla_flags("--xla_force_host_platform_device_count=2")}
    completed = subprocess.run([sys.executable, str(script), str(REPO_ROOT)],
                               cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                               timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    line = next(l for l in completed.stdout.splitlines() if l.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    assert out["devices"] == 2
    one, two = out["runs"]["1"], out["runs"]["2"]
    assert [run["shards"] for run in one + two] == [1, 1, 2, 2]
    # Each of two devices holds half of what one device holds (12 images, 2 per step:
    # the same padded count on one device and on two).
    assert len(two[0]["held"]) == 2 and two[0]["held"][0] == two[0]["held"][1]
    assert 2 * two[0]["held"][0] == one[0]["held"][0]
    assert any(run["success"] for run in one)
    for single, double, reference in zip(one, two, out["retrieve"]):
        assert double["counts"] == single["counts"]
        assert double["kept"] == single["kept"] == reference["kept"]
        assert double["success"] == single["success"]
        assert double["R"] == single["R"] and double["t"] == single["t"]
        # One image per call of the one-device matcher: the same counts up to round-off.
        assert np.abs(np.subtract(single["counts"], reference["counts"])).max() <= 1
