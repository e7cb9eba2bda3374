"""Metrics against closed forms, numpy brute force, and the reference's oracle evaluation of `fox`."""
from __future__ import annotations

import json
import math

import chex
import numpy as np
import pytest

from a2gnn_jax import metrics
from a2gnn_jax.inference.pose import estimate_pose
from conftest import require_shared
from helpers import axis_angle_rotation

# acos(1 - 2^-24) in degrees: the smallest non-zero float32 rotation error.
FLOAT32_ANGLE_STEP_DEG = math.degrees(math.acos(1 - 2.0**-24))


# ---------------------------------------------------------------- pose errors

@pytest.mark.parametrize("angle_deg", [1.0, 7.5, 45.0, 90.0, 170.0])
def test_rotation_error_is_the_relative_angle(angle_deg):
    rng = np.random.default_rng(int(angle_deg * 10))
    R_gt = axis_angle_rotation(rng.normal(size=3), rng.uniform(0, np.pi))
    R = R_gt @ axis_angle_rotation(rng.normal(size=3), math.radians(angle_deg))
    error = metrics.rotation_error_deg(R_gt, R)
    assert error.dtype == np.float32
    # float32 trace: cos error ~ 1e-7, i.e. ~ 1e-7 / sin(angle) rad.
    np.testing.assert_allclose(float(error), angle_deg, atol=2e-3)


@pytest.mark.parametrize("batch", [(4,), (2, 3)])
def test_rotation_error_batched(batch):
    rng = np.random.default_rng(0)
    angles = rng.uniform(5, 120, batch)
    R_gt = np.stack([axis_angle_rotation(rng.normal(size=3), 1.0) for _ in range(int(np.prod(batch)))]).reshape(batch + (3, 3))
    R = np.stack([r @ axis_angle_rotation(rng.normal(size=3), math.radians(a))
                  for r, a in zip(R_gt.reshape(-1, 3, 3), angles.ravel())]).reshape(batch + (3, 3))
    error = metrics.rotation_error_deg(R_gt, R)
    chex.assert_shape(error, batch)
    np.testing.assert_allclose(error, angles, atol=2e-3)


def test_small_rotation_errors_take_float32_steps():
    rng = np.random.default_rng(1)
    R_gt = axis_angle_rotation(rng.normal(size=3), 0.7)
    for angle_deg in [0.0, 0.01, 0.03, 0.05, 0.1, 0.2]:
        error = float(metrics.rotation_error_deg(R_gt, R_gt @ axis_angle_rotation(rng.normal(size=3), math.radians(angle_deg))))
        steps = (error / FLOAT32_ANGLE_STEP_DEG) ** 2
        assert abs(steps - round(steps)) < 1e-3, (angle_deg, error)
        # The float32 trace is off by a few ulps, i.e. a few steps near zero.
        assert abs(error - angle_deg) < 0.03


def test_translation_error_is_the_distance():
    rng = np.random.default_rng(2)
    t_gt, t = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    error = metrics.translation_error(t_gt, t)
    chex.assert_shape(error, (5,))
    np.testing.assert_allclose(error, np.sqrt(((t - t_gt) ** 2).sum(-1)), rtol=1e-6)


def test_pose_error_shapes_are_checked():
    with pytest.raises(ValueError, match="rotation_error_deg"):
        metrics.rotation_error_deg(np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="translation_error"):
        metrics.translation_error(np.zeros(3), np.zeros(2))


# ---------------------------------------------------------------- reprojection

@pytest.mark.parametrize("m", [1, 7, 50])
def test_mean_reprojection_error_of_known_offsets(m):
    rng = np.random.default_rng(m)
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R, t = axis_angle_rotation(rng.normal(size=3), 0.4), rng.normal(size=3)
    xyz_cam = np.column_stack([rng.uniform(-1, 1, m), rng.uniform(-1, 1, m), rng.uniform(4, 6, m)])
    xyz_world = (xyz_cam - t) @ R
    pixels = (xyz_cam[:, :2] / xyz_cam[:, 2:]) * 800 + np.array([320, 240])
    lengths = rng.uniform(0, 20, m)
    directions = rng.uniform(0, 2 * np.pi, m)
    keypoints = pixels + lengths[:, None] * np.column_stack([np.cos(directions), np.sin(directions)])
    error = metrics.mean_reprojection_error_px(keypoints, xyz_world, K, R, t)
    np.testing.assert_allclose(error, lengths.mean(), atol=1e-3)


def test_mean_reprojection_error_without_points_is_infinite():
    assert metrics.mean_reprojection_error_px(np.zeros((0, 2)), np.zeros((0, 3)), np.eye(3), np.eye(3),
                                              np.zeros(3)) == math.inf
    with pytest.raises(ValueError, match="pts3d_world must be"):
        metrics.mean_reprojection_error_px(np.zeros((4, 2)), np.zeros((3, 3)), np.eye(3), np.eye(3), np.zeros(3))


# ---------------------------------------------------------------- AUC

def _auc_brute_force(errors, threshold):
    """The recall curve's points written out one by one, integrated by np.trapezoid, in percent."""
    errors = sorted(errors)
    n = len(errors)
    xs, ys = [0.0], [0.0]
    for i, e in enumerate(errors, start=1):
        if e >= threshold:
            break
        xs.append(e)
        ys.append(i / n)
    xs.append(threshold)
    ys.append(ys[-1])
    return 100 * np.trapezoid(ys, xs) / threshold


@pytest.mark.parametrize("errors", [
    [0.5],
    [0.2, 0.7, 3.0, 12.0],
    [0.0, 1.0, 5.0, 10.0, math.inf],  # errors equal to a threshold
    list(np.random.default_rng(0).exponential(3.0, 40)) + [math.inf] * 5,
])
@pytest.mark.parametrize("thresholds", [(1, 5, 10), (0.5, 2, 15, 500)])
def test_auc_matches_brute_force(errors, thresholds):
    auc = metrics.reprojection_auc(errors, thresholds)
    chex.assert_shape(auc, (len(thresholds),))
    np.testing.assert_allclose(auc, [_auc_brute_force(errors, th) for th in thresholds], rtol=1e-12)


def test_auc_closed_forms():
    # One query at error e < T: area e/2 + (T - e), over T.
    np.testing.assert_allclose(metrics.reprojection_auc([2.0], (5,)), [100 * (1 + 3) / 5])
    np.testing.assert_allclose(metrics.reprojection_auc([0.0, 0.0], (1, 10)), [100, 100])
    np.testing.assert_allclose(metrics.reprojection_auc([math.inf] * 3, (1, 10)), [0, 0])
    np.testing.assert_allclose(metrics.reprojection_auc([], (1, 5)), [0, 0])


def test_auc_rejects_nan_and_bad_thresholds():
    with pytest.raises(ValueError, match="NaN"):
        metrics.reprojection_auc([1.0, math.nan])
    with pytest.raises(ValueError, match="positive"):
        metrics.reprojection_auc([1.0], (0, 5))


# ---------------------------------------------------------------- quantiles, recall

@pytest.mark.parametrize("n", [1, 2, 9, 100])
def test_quantiles_match_numpy(n):
    errors = np.random.default_rng(n).exponential(1.0, n)
    with_failures = np.concatenate([errors, [math.nan, math.inf]])
    np.testing.assert_allclose(metrics.error_quantiles(with_failures), np.quantile(errors, [0.25, 0.5, 0.75]),
                               rtol=1e-6)


def test_quantiles_without_successes_are_none():
    assert metrics.error_quantiles([math.nan, math.nan]) == [None, None, None]


def test_recall_counts_strictly_below_both_thresholds():
    rot = [4.99, 5.0, 1.0, 1.0, 1.99, 9.9, math.nan]
    trans = [0.049, 0.01, 0.05, 0.2, 0.2, 0.99, math.nan]
    recall = metrics.localization_recall(rot, trans)
    assert list(recall) == ["5cm_5deg", "25cm_2deg", "50cm_5deg", "1m_10deg"]
    n = len(rot)
    # 5cm_5deg: only (4.99, 0.049); 5.0 deg and 0.05 m sit on the boundary.
    assert recall["5cm_5deg"] == pytest.approx(100 * 1 / n)
    # 25cm_2deg: (1.0, 0.05), (1.0, 0.2), (1.99, 0.2).
    assert recall["25cm_2deg"] == pytest.approx(100 * 3 / n)
    assert recall["50cm_5deg"] == pytest.approx(100 * 4 / n)
    assert recall["1m_10deg"] == pytest.approx(100 * 6 / n)
    # Queries without a record count against the recall.
    assert metrics.localization_recall(rot, trans, n_queries=14)["1m_10deg"] == pytest.approx(100 * 6 / 14)


def test_recall_names():
    assert metrics.recall_name(0.05, 5) == "5cm_5deg"
    assert metrics.recall_name(1, 10) == "1m_10deg"
    assert metrics.recall_name(2.5, 0.5) == "2.5m_0.5deg"


# ---------------------------------------------------------------- summarize

def _record(name, scene, success, R_err, t_err, reproj, n2d=100, n3d=200, n_gt=30, n_matches=40, **extra):
    return dict(name=name, scene=scene, success=success, R_err=R_err, t_err=t_err, reproj_err_px=reproj,
                n2d=n2d, n3d=n3d, n_gt=n_gt, n_matches=n_matches, **extra)


def _records():
    return [
        _record("a", "s1", True, 0.5, 0.02, 0.8, n2d=100, time_ms={"match": 10.0, "pose": 2.0}),
        _record("b", "s1", True, 3.0, 0.3, 4.0, n2d=300, n_gt=10, time_ms={"match": 20.0, "pose": 4.0}),
        _record("c", "s2", False, None, None, math.inf, n_matches=2, n_gt=0),
        _record("d", "s2", True, 8.0, 0.9, 30.0, n3d=400),
    ]


def test_summarize_fields():
    summary = metrics.summarize(_records())
    assert summary["n_queries"] == 4 and summary["failed"] == 1
    expected_auc = [_auc_brute_force([0.8, 4.0, math.inf, 30.0], th) for th in (1, 5, 10)]
    np.testing.assert_allclose([summary["auc_px"][k] for k in ("1", "5", "10")], expected_auc, rtol=1e-6)
    np.testing.assert_allclose(summary["rot_err_deg_q"], np.quantile([0.5, 3.0, 8.0], [0.25, 0.5, 0.75]), rtol=1e-6)
    np.testing.assert_allclose(summary["trans_err_q"], np.quantile([0.02, 0.3, 0.9], [0.25, 0.5, 0.75]), rtol=1e-6)
    assert summary["recall"] == pytest.approx({"5cm_5deg": 25.0, "25cm_2deg": 25.0, "50cm_5deg": 50.0,
                                               "1m_10deg": 75.0})
    assert summary["mean_n2d"] == pytest.approx(150.0)
    assert summary["mean_n3d"] == pytest.approx(250.0)
    assert summary["mean_gt_matches"] == pytest.approx(17.5)
    assert summary["mean_matches"] == pytest.approx(30.5)
    assert summary["mean_time_ms"] == pytest.approx({"match": 15.0, "pose": 3.0})
    json.dumps(summary, allow_nan=False)  # results.json must be strict JSON


def test_summarize_counts_missing_queries_as_failures():
    summary = metrics.summarize(_records(), n_queries=8)
    assert summary["n_queries"] == 8 and summary["failed"] == 5
    expected = _auc_brute_force([0.8, 4.0, 30.0] + [math.inf] * 5, 5)
    assert summary["auc_px"]["5"] == pytest.approx(expected)
    assert summary["recall"]["1m_10deg"] == pytest.approx(100 * 3 / 8)
    with pytest.raises(ValueError, match="n_queries=2"):
        metrics.summarize(_records(), n_queries=2)


def test_summarize_failed_query_errors_are_ignored():
    records = _records()
    records[2].update(R_err=-1.0, t_err=-1.0, reproj_err_px=0.1)  # reference-style placeholders
    assert metrics.summarize(records) == metrics.summarize(_records())


def test_summarize_rejects_bad_records():
    records = _records()
    records[1]["R_err"] = None
    with pytest.raises(ValueError, match=r"record 1 \('b'\).*success is True"):
        metrics.summarize(records)
    records = _records()
    del records[3]["n_gt"]
    with pytest.raises(KeyError, match=r"record 3 \('d'\).*n_gt"):
        metrics.summarize(records)


def test_summarize_without_successes():
    summary = metrics.summarize([_record("x", "s", False, None, None, math.inf)])
    assert summary["failed"] == 1 and summary["rot_err_deg_q"] == [None, None, None]
    assert summary["auc_px"] == {"1": 0.0, "5": 0.0, "10": 0.0}
    json.dumps(summary, allow_nan=False)


def test_per_scene_medians():
    result = metrics.per_scene_medians(_records())
    assert list(result) == ["s1", "s2"]
    assert result["s1"]["n_queries"] == 2 and result["s1"]["failed"] == 0
    assert result["s1"]["rot_err_deg_median"] == pytest.approx(np.median([0.5, 3.0]))
    assert result["s1"]["trans_err_median"] == pytest.approx(np.median([0.02, 0.3]))
    assert result["s2"]["failed"] == 1
    assert result["s2"]["rot_err_deg_median"] == pytest.approx(8.0)


# ---------------------------------------------------------------- the reference's oracle run

@pytest.fixture(scope="module")
def fox_oracle():
    folder = require_shared("released_format/fox")
    samples = np.load(folder / "official_samples.npz")
    oracle = json.loads((folder / "official_oracle.json").read_text())["topk"]["1"]
    records = []
    for name in samples["query_names"]:
        field = lambda key: samples[f"{name}/{key}"]
        gt = field("matches_bin")[:-1, :-1]
        i3d, i2d = np.nonzero(gt)  # row-major: the order the reference hands to RANSAC
        pose = estimate_pose(field("pts2d")[i2d], field("pts3d")[i3d])
        assert pose.success, (name, pose.reason)
        records.append(dict(
            name=str(name), scene="fox", success=True,
            R_err=float(metrics.rotation_error_deg(field("R"), pose.R)),
            t_err=float(metrics.translation_error(field("t"), pose.t)),
            reproj_err_px=metrics.mean_reprojection_error_px(field("pts2d_pix")[i2d], field("pts3d")[i3d],
                                                             field("K"), pose.R, pose.t),
            n2d=gt.shape[1], n3d=gt.shape[0], n_gt=int(gt.sum()), n_matches=len(i3d)))
    return records, oracle


def test_fox_oracle_per_query(fox_oracle):
    records, oracle = fox_oracle
    assert [r["name"] for r in records] == oracle["names"]
    for key, ours in [("n_gt", "n_gt"), ("n_matches", "n_matches"), ("n2d", "n2d"), ("n3d", "n3d")]:
        assert [r[ours] for r in records] == oracle[key]
    rot, trans, reproj = ([np.float32(r[key]) for r in records] for key in ("R_err", "t_err", "reproj_err_px"))
    # R_err moves in float32 steps of ~0.0198 deg near zero: allow about one step.
    np.testing.assert_allclose(rot, oracle["R_err"], atol=0.025)
    np.testing.assert_allclose(trans, oracle["t_err"], rtol=1e-4)
    np.testing.assert_allclose(reproj, oracle["mean_reproj_err_px"], rtol=1e-4)
    # With the same OpenCV the poses are the reference's, and the float32 arithmetic
    # follows torch's: nearly all values agree to the bit (17 / 17 where this was written).
    for ours, key in [(rot, "R_err"), (trans, "t_err"), (reproj, "mean_reproj_err_px")]:
        assert np.sum(np.array(ours) == np.float32(oracle[key])) >= 15, key


def test_fox_oracle_aggregates(fox_oracle):
    records, oracle = fox_oracle
    auc = metrics.reprojection_auc([r["reproj_err_px"] for r in records], oracle["reproj_auc_thresholds_px"])
    np.testing.assert_allclose(auc, oracle["reproj_auc_percent"], atol=0.01)
    summary = metrics.summarize(records)
    assert summary["n_queries"] == oracle["n_queries"] and summary["failed"] == oracle["failed"]
    np.testing.assert_allclose([summary["auc_px"][k] for k in ("1", "5", "10")], oracle["reproj_auc_1_5_10_px"],
                               atol=0.01)
    np.testing.assert_allclose(summary["rot_err_deg_q"], oracle["R_err_deg_q25_50_75"], atol=0.025)
    np.testing.assert_allclose(summary["trans_err_q"], oracle["t_err_q25_50_75"], rtol=1e-4)
    assert summary["mean_n2d"] == pytest.approx(oracle["mean_n2d"])
    assert summary["mean_n3d"] == pytest.approx(oracle["mean_n3d"])
    assert summary["mean_matches"] == pytest.approx(oracle["mean_n_matches"])
