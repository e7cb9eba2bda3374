"""The evaluation pipeline against the reference's oracle run of `fox`, brute force, and the model."""
from __future__ import annotations

import dataclasses
import importlib.util
import json

import jax
import numpy as np
import pytest

from a2gnn_jax import evaluate as evaluate_app
from a2gnn_jax import evaluation
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data.records import BadSampleError, Sample
from a2gnn_jax.inference.recipe import get_recipe
from a2gnn_jax.inference.pose import LO_RANSAC, PROTOCOL_RANSAC, PoseEstimate
from a2gnn_jax.inference.refinement import GuidedRefinement
from conftest import REPO_ROOT, require_shared

# evaluate.py is a top-level script, not part of the package.
_spec = importlib.util.spec_from_file_location("evaluate", REPO_ROOT / "evaluate.py")
evaluate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(evaluate)

# A small network: the same wiring as the released one, cheap to compile on a 2-core CPU.
TINY = ModelConfig(feature_dim=16, encoder_blocks=1, classifier_blocks=1)
SMALL_BUCKETS = (128, 256)


# ---------------------------------------------------------------- fox, the reference oracle

@pytest.fixture(scope="module")
def fox():
    folder = require_shared("released_format/fox")
    official = json.loads((folder / "official_oracle.json").read_text())
    return evaluation.load_released_dataset(folder), official


# At top-1, merge "best" has one match set to solve: the reference's top-1 run.
@pytest.mark.parametrize("merge, topk", [("after", 1), ("after", 10), ("before", 1), ("before", 10),
                                         ("best", 1)])
def test_fox_oracle_reproduces_the_reference(fox, merge, topk):
    dataset, official = fox
    reference = official["topk" if merge != "before" else "topk_merge_before_match"][str(topk)]
    run = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset,
                                  evaluation.RunSettings(topk=topk, merge=merge), progress=False)
    assert run["n_queries"] == reference["n_queries"] and run["failed"] == reference["failed"]
    queries = run["per_query"]
    if reference["names"]:   # the reference's merge-before path records no names
        assert [q["name"].rsplit("/", 1)[-1] for q in queries] == reference["names"]
    # Sample construction (merging, subsampling with the reference's generator) is exact.
    for key in ("n2d", "n3d", "n_gt", "n_matches"):
        assert [q[key] for q in queries] == reference[key], key
    # The oracle's matches are the ground truth: every one is correct, and most are RANSAC
    # inliers (within the ground truth's threshold of the true pose, and so of the
    # estimated one for most: 65-100 % on fox).
    assert [q["n_correct"] for q in queries] == reference["n_matches"]
    for q in queries:
        if q["success"]:
            assert 0.5 * q["n_matches"] <= q["n_inliers"] <= q["n_matches"], q["name"]
    assert run["ransac"] == PROTOCOL_RANSAC.options()
    assert run["mean_n2d"] == pytest.approx(reference["mean_n2d"])
    assert run["mean_n3d"] == pytest.approx(reference["mean_n3d"])
    assert run["mean_gt_matches"] == pytest.approx(np.mean(reference["n_gt"]))
    assert run["mean_matches"] == pytest.approx(reference["mean_n_matches"])
    # Same OpenCV, same match order: RANSAC agrees; allow one float32 step of R_err.
    np.testing.assert_allclose([q["R_err"] for q in queries], reference["R_err"], atol=0.025)
    np.testing.assert_allclose([q["t_err"] for q in queries], reference["t_err"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose([q["reproj_err_px"] for q in queries], reference["mean_reproj_err_px"],
                               rtol=1e-4)
    np.testing.assert_allclose([run["auc_px"][k] for k in ("1", "5", "10")],
                               reference["reproj_auc_1_5_10_px"], atol=0.05)
    np.testing.assert_allclose(run["rot_err_deg_q"], reference["R_err_deg_q25_50_75"], atol=0.025)
    np.testing.assert_allclose(run["trans_err_q"], reference["t_err_q25_50_75"], rtol=1e-3)


def test_fox_oracle_merge_best_keeps_the_pose_of_most_inliers(fox):
    dataset, official = fox
    merged = official["topk"]["10"]
    run = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset,
                                  evaluation.RunSettings(topk=10, merge="best"), progress=False)
    queries = run["per_query"]
    assert [q["n_gt"] for q in queries] == merged["n_gt"]   # the same ground truth as merged
    labels = {"after", "mutual"} | {f"image {i}" for i in range(10)}
    for q, merged_inliers in zip(queries, merged["n_matches"]):
        assert q["success"] and q["pose_from"] in labels
        assert q["n_correct"] == q["n_matches"] <= q["n_gt"]   # the oracle's pairs: all right
    # The merged set is one of the candidates: the kept pose has at least its inliers.
    after = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset,
                                    evaluation.RunSettings(topk=10, merge="after"), progress=False)
    for q, q_after in zip(queries, after["per_query"]):
        assert q["n_inliers"] >= q_after["n_inliers"], q["name"]


def test_cli_oracle_on_fox_writes_the_reference_numbers(fox, tmp_path):
    _, official = fox
    folder = require_shared("released_format/fox")
    out = tmp_path / "fox"
    assert evaluate.main(["--oracle", "--data", str(folder), "--topk", "1", "10", "--out", str(out),
                          "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    runs = {run["topk"]: run for run in results["runs"]}
    assert sorted(runs) == [1, 10]
    for topk, run in runs.items():
        reference = official["topk"][str(topk)]
        assert run["checkpoint"] == "oracle" and run["merge"] == "after"
        assert run["n_queries"] == reference["n_queries"]
        assert run["mean_n3d"] == pytest.approx(reference["mean_n3d"])
        assert run["mean_gt_matches"] == pytest.approx(np.mean(reference["n_gt"]))
        np.testing.assert_allclose([run["auc_px"][k] for k in ("1", "5", "10")],
                                   reference["reproj_auc_1_5_10_px"], atol=0.05)
        assert set(run["recall"]) == {"5cm_5deg", "25cm_2deg", "50cm_5deg", "1m_10deg"}
        assert list(run["per_scene"]) == ["fox"]
    assert (out / "results.md").read_text().count("| oracle |") >= 2
    assert (out / "recall_curves.png").stat().st_size > 0
    # --pose-solver colmap: COLMAP's LO-RANSAC with 10000 trials, or the trials asked for.
    # With the matches of several passes united (--query-rolls, --prune-query), 100000.
    for extra, expected in ((["--pose-solver", "colmap"], LO_RANSAC.options()),
                            (["--pose-solver", "colmap", "--ransac-iterations", "50"],
                             dict(LO_RANSAC.options(), iterations=50)),
                            (["--pose-solver", "colmap", "--query-rolls", "0", "5"],
                             dict(LO_RANSAC.options(), iterations=100000)),
                            (["--query-rolls", "0", "5"], PROTOCOL_RANSAC.options()),
                            (["--pose-solver", "colmap", "--ransac-seed", "4"],
                             dict(LO_RANSAC.options(), seed=4))):
        lo_out = tmp_path / "fox_lo"
        assert evaluate.main(["--oracle", "--data", str(folder), "--out", str(lo_out),
                              "--overwrite", "--no-progress"] + extra) == 0
        (run,) = json.loads((lo_out / "results.json").read_text())["runs"]
        assert run["ransac"] == expected
    # The same --out again is refused and leaves the results alone.
    before = (out / "results.json").read_text()
    assert evaluate.main(["--oracle", "--data", str(folder), "--out", str(out), "--no-progress"]) == 2
    assert (out / "results.json").read_text() == before


def _reference_mutual_assignment(scores, fallback_max=12):
    """The reference's numpy mutual assignment (rows 3D, columns 2D), written out by loops."""
    n3d, n2d = scores.shape
    row_pairs = {(i, int(np.argmax(scores[i]))) for i in range(n3d)}
    col_pairs = {(int(np.argmax(scores[:, j])), j) for j in range(n2d)}
    mutual = row_pairs & col_pairs
    return mutual if len(mutual) > fallback_max else row_pairs | col_pairs


def test_fox_sift_baseline_matches_brute_force(fox):
    dataset, _ = fox
    settings = evaluation.RunSettings(topk=1, merge="before")
    run = evaluation.evaluate_run(evaluation.DescriptorMatcher(), dataset, settings, progress=False)
    scene = dataset.scenes[0]
    for query_id, query_run in list(zip(scene.query_ids, run["per_query"]))[:4]:
        sample = next(evaluation.iter_queries(
            dataclasses.replace(dataset, scenes=[dataclasses.replace(scene, query_ids=[query_id])]),
            settings)).samples[0]
        query = scene.images[query_id]
        database = scene.images[int(query.topk[0])]
        keypoint_of = {tuple(np.float32(kp)): index for index, kp in enumerate(query.keypoints)}
        desc2d = np.stack([query.descriptors[keypoint_of[tuple(p)]] for p in sample.pts2d_pix])
        tied = dict(zip(database.point_ids.tolist(), database.point_keypoint_index.tolist()))
        desc3d = np.stack([database.descriptors[tied[pid]] for pid in sample.point_ids.tolist()])
        desc2d = desc2d / np.linalg.norm(desc2d, axis=1, keepdims=True)
        desc3d = desc3d / np.linalg.norm(desc3d, axis=1, keepdims=True)
        pairs = _reference_mutual_assignment(desc3d @ desc2d.T)
        assert query_run["n_matches"] == len(pairs), query.name
        gt_pairs = {tuple(pair) for pair in np.argwhere(sample.matches_bin[:-1, :-1]).tolist()}
        assert query_run["n_correct"] == len(pairs & gt_pairs), query.name


@pytest.mark.parametrize("matcher", [evaluation.OracleMatcher, evaluation.DescriptorMatcher])
def test_retrieval_rank_two_is_top1_against_the_second_image(fox, matcher):
    """--retrieval-rank 2 scores each query as top-1 on a copy of the dataset whose
    retrieval lists were shifted by hand (the SIFT row reads the second image's
    descriptors, not the first's)."""
    dataset, _ = fox
    scene = dataset.scenes[0]
    shifted_images = dict(scene.images)
    for query_id in scene.query_ids:
        shifted_images[query_id] = dataclasses.replace(scene.images[query_id],
                                                       topk=scene.images[query_id].topk[1:])
    shifted = dataclasses.replace(
        dataset, scenes=[dataclasses.replace(scene, images=shifted_images)])
    ranked = evaluation.evaluate_run(matcher(), dataset, evaluation.RunSettings(retrieval_rank=2),
                                     progress=False)
    by_hand = evaluation.evaluate_run(matcher(), shifted, evaluation.RunSettings(), progress=False)
    first = evaluation.evaluate_run(matcher(), dataset, evaluation.RunSettings(), progress=False)
    assert ranked["retrieval_rank"] == 2
    for key in ("n3d", "n_gt", "n_matches", "reproj_err_px"):
        assert [q[key] for q in ranked["per_query"]] == [q[key] for q in by_hand["per_query"]], key
    assert [q["n3d"] for q in ranked["per_query"]] != [q["n3d"] for q in first["per_query"]]
    assert "from rank 2" in evaluation.results_table({"runs": [ranked]})


def test_lo_ransac_run_records_its_solver_and_keeps_the_oracle(fox, monkeypatch):
    """RunSettings.ransac reaches every PnP call and the results; on ground-truth matches
    (all inliers) COLMAP's LO-RANSAC is as good as the reference oracle's figures (at
    1 px a little better: its refinement is not OpenCV's)."""
    dataset, official = fox
    seen = []
    solve = pose_lib.estimate_pose     # the solve path's (`inference.solve`) PnP call

    def recording(*args, **options):
        seen.append(options)
        return solve(*args, **options)

    monkeypatch.setattr(pose_lib, "estimate_pose", recording)
    run = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset,
                                  evaluation.RunSettings(ransac=LO_RANSAC), progress=False)
    assert seen and all(options == LO_RANSAC.options() for options in seen)
    assert len(seen) == run["n_queries"] - run["failed"] == official["topk"]["1"]["n_queries"]
    assert run["ransac"] == LO_RANSAC.options()
    reference_auc = official["topk"]["1"]["reproj_auc_1_5_10_px"]
    np.testing.assert_allclose([run["auc_px"][k] for k in ("5", "10")], reference_auc[1:],
                               atol=0.5)
    assert run["auc_px"]["1"] >= reference_auc[0] - 0.5
    assert ", RANSAC colmap 10000" in evaluation.results_table({"runs": [run]})
    # Results written before the setting existed are protocol runs.
    older = {key: value for key, value in run.items() if key != "ransac"}
    assert "RANSAC" not in evaluation.results_table({"runs": [older]})


def test_refined_run_records_its_refinement_and_keeps_the_oracle(fox):
    """RunSettings.refinement refines every pose and is recorded. On ground-truth matches,
    the pairs the metric is measured on, the guided pairs can only come close to them: the
    oracle's figures stay within a point (measured: 5 px 92.6 -> 91.8)."""
    dataset, official = fox
    settings = evaluation.RunSettings(ransac=LO_RANSAC, refinement=GuidedRefinement())
    run = evaluation.evaluate_run(evaluation.OracleMatcher(), dataset, settings, progress=False)
    assert run["pose_refinement"] == GuidedRefinement().options()
    solved = [record for record in run["per_query"] if record["success"]]
    assert solved and all(record["n_support"] >= 4 for record in solved)
    assert run["stages_ms"]["refinement"] > 0
    reference_auc = official["topk"]["1"]["reproj_auc_1_5_10_px"]
    np.testing.assert_allclose([run["auc_px"][k] for k in ("5", "10")], reference_auc[1:],
                               atol=1.0)
    table = evaluation.results_table({"runs": [run]})
    assert ", RANSAC colmap 10000, refined" in table and " + " in table


# ---------------------------------------------------------------- merging after matching

def _sample(point_ids, num_2d, gt_pairs, rng):
    n3d = len(point_ids)
    matches = np.zeros((n3d + 1, num_2d + 1), bool)
    for i3d, i2d in gt_pairs:
        matches[i3d, i2d] = True
    pts2d = np.linspace(0, 1, 2 * num_2d, dtype=np.float32).reshape(num_2d, 2)
    return Sample(name="s/q", pts2d=pts2d, pts2d_pix=pts2d * 100, color2d=np.zeros((num_2d, 3), np.float32),
                  pts3d=rng.normal(size=(n3d, 2)).astype(np.float32),
                  pts3d_world=np.asarray(point_ids, np.float32)[:, None].repeat(3, 1),
                  color3d=np.zeros((n3d, 3), np.float32), matches_bin=matches, K=np.eye(3, dtype=np.float32),
                  R=np.eye(3, dtype=np.float32), t=np.zeros(3, np.float32),
                  db_index=np.zeros(n3d, np.int32), point_ids=np.asarray(point_ids, np.int64))


def test_merge_after_takes_the_max_score_over_the_union_of_points():
    rng = np.random.default_rng(0)
    first = _sample([30, 10, 20], 4, [(0, 1)], rng)          # point 30 <-> keypoint 1
    second = _sample([20, 40, 30], 4, [(2, 1), (1, 3)], rng)  # point 30 again, point 40 <-> 3
    item = evaluation.QueryItem("s", "q", [first, second])
    accepted = [np.zeros((3, 4), bool), np.zeros((3, 4), bool)]
    scores = [rng.uniform(0.1, 1, (3, 4)), rng.uniform(0.1, 1, (3, 4))]
    accepted[0][[0, 1], [1, 2]] = True                         # (30, 1), (10, 2)
    accepted[1][[2, 0], [1, 0]] = True                         # (30, 1) again, (20, 0)
    merged = evaluation.merge_query_matches(item, accepted, scores, "after")
    # Rows are the sorted union of the ids; each 3D world row is its point's.
    np.testing.assert_array_equal(merged.pts3d_world[:, 0], [10, 20, 30, 40])
    expected_pairs = sorted({(2, 1), (0, 2), (1, 0)})          # row-major over (id row, keypoint)
    assert list(zip(merged.est_i3d.tolist(), merged.est_i2d.tolist())) == expected_pairs
    assert list(zip(merged.gt_i3d.tolist(), merged.gt_i2d.tolist())) == [(2, 1), (3, 3)]
    # Merged "before": the single sample's accepted cells, in its own order.
    single = evaluation.merge_query_matches(evaluation.QueryItem("s", "q", [first]), accepted[:1],
                                            scores[:1], "before")
    assert list(zip(single.est_i3d.tolist(), single.est_i2d.tolist())) == [(0, 1), (1, 2)]


def _localisable_query(num_2d: int, seed: int):
    """A query seeing world points 0..num_2d-1 (keypoint j <-> point j) from a known pose,
    and two database images: "right" holds those points, "wrong" other points (ids 100+)."""
    rng = np.random.default_rng(seed)
    xyz_cam = np.column_stack([rng.uniform(-2, 2, num_2d), rng.uniform(-1.5, 1.5, num_2d),
                               rng.uniform(3, 8, num_2d)])
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.2, -0.1, 0.5])
    world = (xyz_cam - t) @ R
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    bearings = (xyz_cam[:, :2] / xyz_cam[:, 2:]).astype(np.float32)

    def image(point_ids, xyz, gt):
        matches = np.zeros((num_2d + 1, num_2d + 1), bool)
        matches[np.arange(num_2d), np.arange(num_2d)] = gt
        return Sample(name="s/q", pts2d=bearings, pts2d_pix=(bearings @ K[:2, :2].T + K[:2, 2]).astype(np.float32),
                      color2d=np.zeros((num_2d, 3), np.float32), pts3d=np.zeros((num_2d, 2), np.float32),
                      pts3d_world=xyz.astype(np.float32), color3d=np.zeros((num_2d, 3), np.float32),
                      matches_bin=matches, K=K.astype(np.float32), R=R.astype(np.float32),
                      t=t.astype(np.float32), db_index=np.zeros(num_2d, np.int32),
                      point_ids=np.asarray(point_ids, np.int64))

    right = image(np.arange(num_2d), world, True)
    wrong = image(100 + np.arange(num_2d), rng.normal(size=(num_2d, 3)) * 3 + [0, 0, 5], False)
    return right, wrong


@pytest.mark.parametrize("right_first", [True, False])
def test_merge_best_solves_the_candidate_sets_apart(right_first):
    num_2d = 30
    right, wrong = _localisable_query(num_2d, seed=1)
    samples = [right, wrong] if right_first else [wrong, right]
    item = evaluation.QueryItem("s", "q", samples)
    diagonal = np.eye(num_2d, dtype=bool)           # every image accepts keypoint j <-> its row j
    accepted = [diagonal, diagonal]
    # The wrong image is the surer one, so the merged table's mutual best cells are its.
    scores = [diagonal * (0.6 if sample is right else 0.9) for sample in samples]
    query = evaluation.merge_query_matches(item, accepted, scores, "best")
    # Candidates on the union's rows (sorted ids: points 0.. first, then 100..): the
    # merged cells (both images'), their mutual best (the wrong image's) equal to that
    # image's own and left out, then the right image's own.
    wrong_label = "image 1" if right_first else "image 0"
    right_label = "image 0" if right_first else "image 1"
    labels = [label for label, *_ in query.candidates]
    assert labels == ["after", "mutual", right_label]
    assert [len(i3d) for _, i3d, _ in query.candidates] == [2 * num_2d, num_2d, num_2d]
    np.testing.assert_array_equal(query.candidates[1][1], num_2d + np.arange(num_2d))
    np.testing.assert_array_equal(query.candidates[2][1], np.arange(num_2d))
    assert wrong_label not in labels
    record = evaluation.score_query(query, 0.0, LO_RANSAC)
    # The right image's set has all of its matches as inliers, the merged set the same
    # ones among twice as many: the tie goes to the earlier candidate, the merged set.
    assert record["success"] and record["n_inliers"] == num_2d and record["reproj_err_px"] < 1e-3
    assert record["pose_from"] == "after" and record["n_matches"] == 2 * num_2d
    assert record["n_correct"] == num_2d
    # Merged by their mutual best cells alone, the wrong image wins and no pose holds.
    mutual = evaluation.score_query(evaluation.merge_query_matches(item, accepted, scores, "mutual"),
                                    0.0, LO_RANSAC)
    assert mutual["n_correct"] == 0 and "pose_from" not in mutual
    assert not (mutual["success"] and mutual["reproj_err_px"] < 5)


def test_merge_best_keeps_an_image_whose_set_has_more_inliers(monkeypatch):
    num_2d = 25
    right, wrong = _localisable_query(num_2d, seed=4)
    R, t = right.R.astype(np.float64), right.t.astype(np.float64)

    # A solver that needs half of its matches on the true pose (RANSAC with few trials):
    # it fails on the merged 10 right + 15 wrong matches, not on the right image's 10.
    def half_right_solver(bvs, xyz, **options):
        cam = np.asarray(xyz, np.float64) @ R.T + t
        inliers = np.linalg.norm(cam[:, :2] / cam[:, 2:] - bvs, axis=1) < 1e-4
        if inliers.sum() < 4 or inliers.mean() < 0.5:
            return PoseEstimate(False, None, None, np.zeros(len(bvs), bool), "too few")
        return PoseEstimate(True, R, t, inliers)

    monkeypatch.setattr(pose_lib, "estimate_pose", half_right_solver)
    first_ten = np.eye(num_2d, dtype=bool) & (np.arange(num_2d) < 10)[None, :]
    rest = np.eye(num_2d, dtype=bool) & ~first_ten
    item = evaluation.QueryItem("s", "q", [wrong, right])
    query = evaluation.merge_query_matches(item, [rest, first_ten], [rest * 0.9, first_ten * 0.9],
                                           "best")
    assert [label for label, *_ in query.candidates] == ["after", "image 0", "image 1"]
    record = evaluation.score_query(query, 0.0, LO_RANSAC)
    assert record["pose_from"] == "image 1" and record["n_inliers"] == 10
    assert record["n_matches"] == record["n_correct"] == 10 and record["reproj_err_px"] < 1e-3


def test_merge_best_fails_when_no_candidate_gives_a_pose():
    right, wrong = _localisable_query(10, seed=2)
    few = np.zeros((10, 10), bool)
    few[[0], [0]] = True                    # one match per image, two merged: below PnP's 4
    query = evaluation.merge_query_matches(evaluation.QueryItem("s", "q", [right, wrong]),
                                           [few, few], [few * 0.9, few * 0.9], "best")
    record = evaluation.score_query(query, 0.0, LO_RANSAC)
    assert not record["success"] and record["pose_from"] == ""
    assert record["reason"].startswith("no candidate match set gave a pose (the first: "
                                       "fewer than 4")


def test_run_settings_are_checked():
    with pytest.raises(ValueError, match="merge="):
        evaluation.RunSettings(merge="sideways")
    with pytest.raises(ValueError, match="merge='before'"):
        evaluation.RunSettings(outlier_rate=0.5, merge="after")
    with pytest.raises(ValueError, match="outlier_rate=1.5"):
        evaluation.RunSettings(outlier_rate=1.5, merge="before")
    with pytest.raises(ValueError, match="retrieval_rank=0"):
        evaluation.RunSettings(retrieval_rank=0)


# ---------------------------------------------------------------- the network path

@pytest.fixture(scope="module")
def network_run(tmp_path_factory):
    """One compiled random-initialised network over 3 synthetic queries, shared by the tests."""
    dataset = evaluation.synthetic_dataset(3, seed=0, max_keypoints=120)
    params = model_lib.init_params(TINY, jax.random.PRNGKey(0))
    matcher = evaluation.NetworkMatcher(params, TINY, label="random_init")
    settings = evaluation.RunSettings(buckets=SMALL_BUCKETS, batch_size=2)
    results = evaluation.run_benchmark([matcher, evaluation.OracleMatcher()], dataset, topks=(1, 2),
                                       outlier_rates=(0.5,), settings=settings, progress=False)
    out = tmp_path_factory.mktemp("network") / "out"
    paths = evaluation.write_results(results, out)
    return dict(dataset=dataset, params=params, matcher=matcher, settings=settings, results=results,
                out=out, paths=paths)


def test_network_run_writes_every_output(network_run):
    out, results = network_run["out"], network_run["results"]
    assert sorted(path.name for path in network_run["paths"]) == sorted(evaluation.OUTPUT_FILES)
    for name in evaluation.OUTPUT_FILES:
        assert (out / name).stat().st_size > 0, name
    saved = json.loads((out / "results.json").read_text())          # strict JSON: no NaN / inf
    assert saved == json.loads(json.dumps(results))
    assert [(r["checkpoint"], r["topk"]) for r in saved["runs"]] == [
        ("random_init", 1), ("random_init", 2), ("oracle", 1), ("oracle", 2)]
    required = {"checkpoint", "dataset", "topk", "merge", "n_queries", "failed", "auc_px", "rot_err_deg_q",
                "trans_err_q", "recall", "mean_n2d", "mean_n3d", "mean_gt_matches", "mean_matches",
                "ms_per_query", "stages_ms"}
    for run in saved["runs"] + saved["outlier_rate_runs"]:
        assert required <= set(run)
        assert run["n_queries"] == 3 and set(run["auc_px"]) == {"1", "5", "10"}
        assert len(run["rot_err_deg_q"]) == 3 and len(run["trans_err_q"]) == 3
    network = saved["runs"][0]
    for stage in ("encoder", "attention", "ot", "outlier_rejection", "pnp_ransac"):
        assert network["stages_ms"][stage] > 0, stage
    assert network["ms_per_query"] > 0
    assert [r["outlier_rate"] for r in saved["outlier_rate_runs"]] == [0.5, 0.5]
    # The oracle's matches are the ground truth; with 2 images the union has more points.
    oracle_1, oracle_2 = saved["runs"][2], saved["runs"][3]
    assert oracle_1["mean_matches"] == oracle_1["mean_gt_matches"]
    assert oracle_2["mean_n3d"] >= oracle_1["mean_n3d"]
    assert "| random_init | 1 | after |" in (out / "results.md").read_text()


def test_query_rolls_are_recorded_and_add_matches(network_run):
    """The same network with rolls (tests/test_matcher_rolls.py checks the union itself):
    the run names them, the table shows them, and no query has fewer matches."""
    params, settings = network_run["params"], network_run["settings"]
    rolled = evaluation.evaluate_run(
        evaluation.NetworkMatcher(params, TINY, label="rolled", query_rolls_deg=(-10.0, 0.0, 10.0)),
        network_run["dataset"], dataclasses.replace(settings, topk=1), progress=False)
    plain = network_run["results"]["runs"][0]
    assert plain["query_rolls_deg"] == [] and rolled["query_rolls_deg"] == [-10.0, 0.0, 10.0]
    counts = [(r["n_matches"], p["n_matches"]) for r, p in zip(rolled["per_query"],
                                                               plain["per_query"])]
    assert all(r >= p for r, p in counts) and sum(r for r, _ in counts) > sum(p for _, p in counts)
    table = evaluation.results_table({"runs": [plain, rolled]})
    assert "| rolled | 1 | after, rolls -10/0/10 |" in table and table.count("rolls") == 1


def test_query_pruning_is_recorded_and_adds_matches(network_run):
    """The same network with a pruned second pass (tests/test_pruning.py checks the pass
    itself): the run records K, the table shows it, and no query has fewer matches."""
    params, settings = network_run["params"], network_run["settings"]
    pruned = evaluation.evaluate_run(
        evaluation.NetworkMatcher(params, TINY, label="pruned", prune_query=10),
        network_run["dataset"], dataclasses.replace(settings, topk=1), progress=False)
    plain = network_run["results"]["runs"][0]
    assert plain["prune_query"] == 0 and pruned["prune_query"] == 10
    counts = [(q["n_matches"], p["n_matches"]) for q, p in zip(pruned["per_query"],
                                                               plain["per_query"])]
    assert all(q >= p for q, p in counts) and sum(q for q, _ in counts) > sum(p for _, p in counts)
    table = evaluation.results_table({"runs": [plain, pruned]})
    assert "| pruned | 1 | after, pruned to 10 |" in table and table.count("pruned to") == 1


@pytest.fixture(scope="module")
def first_group(network_run):
    """The run's first top-1 batch (2 queries) and the full model's outputs on it (one compile)."""
    settings = network_run["settings"]
    items = list(evaluation.iter_queries(network_run["dataset"], settings))[:settings.capacity]
    batch = evaluation.run._pad_group(items, settings, with_descriptors=False)
    inputs = network_run["matcher"].inputs(batch)
    model = model_lib.A2GNN(TINY)
    outputs = jax.jit(lambda p, b: model.apply({"params": p}, b))(network_run["params"], inputs)
    return items, inputs, jax.tree_util.tree_map(np.asarray, outputs)


def test_network_matches_are_the_model_probabilities_above_threshold(network_run, first_group):
    """Slicing the padded batch and the threshold: per query, the count of classifier
    probabilities above 0.5 in the full model's output for that query's slot."""
    items, _, outputs = first_group
    run = network_run["results"]["runs"][0]
    for slot, (item, query) in enumerate(zip(items, run["per_query"])):
        sample = item.samples[0]
        probs = outputs["match_probs"][slot, :sample.num_3d, :sample.num_2d]
        assert query["name"] == item.name
        assert query["n_matches"] == int((probs > 0.5).sum()), item.name
        assert query["n3d"] == sample.num_3d and query["n_gt"] == sample.num_gt_matches
    # Outside the valid block nothing is accepted.
    accepted, _ = evaluation.matchers._accepted_cells(outputs["match_probs"], 0.5)
    for slot, item in enumerate(items):
        sample = item.samples[0]
        assert accepted[slot].sum() == accepted[slot, :sample.num_3d, :sample.num_2d].sum()


def test_stage_functions_compose_to_the_model(network_run, first_group):
    _, inputs, outputs = first_group
    params = network_run["params"]
    encoder, attention, transport, rejection = network_run["matcher"].stages   # compiled by the run
    desc2d, desc3d = attention(params, inputs, *encoder(params, inputs))
    scores = transport(params, inputs, desc2d, desc3d)
    probs = rejection(params, inputs, desc2d, desc3d, scores)
    np.testing.assert_allclose(np.asarray(scores), outputs["scores"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(probs), outputs["match_probs"], rtol=1e-5, atol=1e-6)


def test_threshold_zero_keeps_every_assigned_pair(first_group):
    _, _, outputs = first_group
    every_pair, scores = evaluation.matchers._accepted_cells(outputs["match_probs"], 0.0)
    np.testing.assert_array_equal(np.asarray(every_pair).sum(axis=(1, 2)), outputs["pair_valid"].sum(axis=1))
    assert np.all(np.asarray(scores)[np.asarray(every_pair)] > 0)
    rejected, _ = evaluation.matchers._accepted_cells(outputs["match_probs"], 0.5)
    assert np.all(np.asarray(rejected) <= np.asarray(every_pair))


def test_write_results_refuses_to_overwrite(network_run, tmp_path):
    results = network_run["results"]
    evaluation.write_results(results, tmp_path)
    stamp = (tmp_path / "results.json").stat().st_mtime_ns
    with pytest.raises(FileExistsError, match="--overwrite"):
        evaluation.write_results(results, tmp_path)
    assert (tmp_path / "results.json").stat().st_mtime_ns == stamp
    evaluation.write_results(results, tmp_path, overwrite=True)


# ---------------------------------------------------------------- checkpoints, the no-argument run

def test_load_checkpoint_reads_an_orbax_directory(network_run, tmp_path):
    from a2gnn_jax.checkpoints.orbax_io import save_params
    save_params(tmp_path / "ckpt", jax.tree_util.tree_map(np.asarray, network_run["params"]), TINY)
    params, config = evaluation.load_checkpoint(tmp_path / "ckpt")
    assert config == TINY
    jax.tree_util.tree_map(np.testing.assert_array_equal, params,
                           jax.tree_util.tree_map(np.asarray, network_run["params"]))


def test_load_checkpoint_reads_a_reference_ckpt():
    path = require_shared("parity/reference.ckpt")
    params, config = evaluation.load_checkpoint(path)
    assert config == ModelConfig()
    shapes = jax.eval_shape(lambda: model_lib.init_params(config, jax.random.PRNGKey(0)))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(shapes)


def test_no_arguments_without_shipped_weights_exits_2(tmp_path, monkeypatch, capsys):
    missing = tmp_path / "weights"
    with pytest.raises(SystemExit) as exit_info:
        evaluate_app.run([], missing)
    assert exit_info.value.code == 2
    assert f"no shipped weights at {missing / 'a2gnn'}" in capsys.readouterr().err


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such.ckpt"):
        evaluation.load_checkpoint(tmp_path / "no_such.ckpt")


# ------------------------------------------------------------------- bad input, kept work

@pytest.mark.parametrize("bad", [["--topk", "1", "0"], ["--or-threshold", "nan"],
                                 ["--outlier-rates", "2"], ["--batch-size", "0"],
                                 ["--seed", "-1"], ["--pose-solver", "epnp"],
                                 ["--ransac-iterations", "0"], ["--query-rolls", "nan"],
                                 ["--query-rolls", "5", "-5", "5"], ["--prune-query", "4"],
                                 ["--ransac-seed", "3"], ["--ransac-seed", "-1"]])
def test_bad_arguments_are_refused_before_any_query(tmp_path, capsys, bad):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--oracle", "--data", "synthetic", "--out", str(out)] + bad)
    assert exit_info.value.code == 2
    assert bad[0] in capsys.readouterr().err
    assert not out.exists()


def test_the_no_argument_run_is_the_demo_with_its_baselines(tmp_path, monkeypatch):
    """`python evaluate.py`: the shipped weights on the demo scene, oracle and SIFT beside
    them (`check_shipped_benchmark` in test_readme.py runs it whole, under `slow`); the
    baselines alone here, against the demo's own ground truth."""
    argv = evaluate.shipped_args()
    assert argv[argv.index("--data") + 1] == "demo" and "--no-baselines" not in argv
    args = evaluate.parse_args(argv)
    assert args.inference == get_recipe("reference") and args.topks == [1]
    out = tmp_path / "demo"
    assert evaluate.main(["--oracle", "--sift", "--data", "demo", "--out", str(out),
                          "--no-progress"]) == 0
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [run["checkpoint"] for run in runs] == ["oracle", "sift_mutual_nn"]
    scenes = evaluation.demo_dataset().scenes
    assert all(run["n_queries"] == sum(len(scene.query_ids) for scene in scenes) for run in runs)
    assert runs[0]["auc_px"]["5"] > 85.0           # ground-truth matches: the poses are right
    assert all(run["recipe"] == get_recipe("reference").resolved().to_dict() for run in runs)


def test_the_localize_only_uncertainty_rule_is_refused(capsys):
    with pytest.raises(SystemExit) as exited:
        evaluate.parse_args(["--data", "demo", "--oracle", "--max-position-uncertainty", "0.01"])
    assert exited.value.code == 2
    assert "--max-position-uncertainty: localize's rule alone" in capsys.readouterr().err


def test_a_retrieval_rank_past_every_list_is_refused_before_any_query(tmp_path, capsys):
    # The demo's ten photos: each query retrieves the other nine.
    longest = max(len(scene.images[q].topk) for scene in evaluation.demo_dataset().scenes
                  for q in scene.query_ids)
    out = tmp_path / "out"
    assert evaluate.main(["--oracle", "--data", "demo", "--retrieval-rank", str(longest + 1),
                          "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--retrieval-rank {longest + 1}" in err and f"at most {longest}" in err
    assert not (out / "results.json").exists()


def test_out_naming_a_file_is_refused_before_the_data_is_read(tmp_path, capsys, monkeypatch):
    out = tmp_path / "results"
    out.write_text("mine")
    monkeypatch.setattr(evaluation, "synthetic_dataset",
                        lambda *a, **k: pytest.fail("the data was read before --out was checked"))

    assert evaluate.main(["--oracle", "--data", "synthetic", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(out) in err and "not a directory" in err
    assert out.read_text() == "mine"


def test_finished_runs_are_written_when_a_later_run_fails(tmp_path, capsys, monkeypatch):
    real_run = evaluation.evaluate_run

    def failing_second_run(matcher, dataset, settings, progress=True):
        if settings.topk == 2:
            raise ValueError("second run: bad sample")
        return real_run(matcher, dataset, settings, progress)

    monkeypatch.setattr(evaluation.run, "evaluate_run", failing_second_run)   # run_benchmark's
    out = tmp_path / "out"
    assert evaluate.main(["--oracle", "--data", "synthetic", "--synthetic-queries", "2",
                          "--topk", "1", "2", "--out", str(out), "--no-progress"]) == 2
    assert "error: second run: bad sample" in capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    assert [run["topk"] for run in results["runs"]] == [1]
    assert results["runs"][0]["n_queries"] == 2


def test_dataset_without_queries_is_an_error(tmp_path):
    from a2gnn_jax.data import gomatch_format
    scene = evaluation.synthetic_dataset(1, seed=0).scenes[0]
    scene.query_ids = []
    gomatch_format.write_released_format(tmp_path, "empty", [scene], "test")

    with pytest.raises(BadSampleError, match=r"empty_2d3d.npy: dataset 'empty' split 'test' "
                                             r"has no queries"):
        evaluation.load_released_dataset(tmp_path)
