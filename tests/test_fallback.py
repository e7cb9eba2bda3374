"""Fallback weights: the rule (`solve.takes_fallback`), its two users (`localize`'s
`fall_back`, evaluate.py's `evaluation.fallback_run`) and where `localize` finds the
fallback of a map's fine-tuned weights (`map_weights.fallback_for_map`).

References: the rule written out case by case (the acceptance rule's closed form: 10
inliers over several images with merge "best", 8 for one), AUCs of hand-picked errors.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from a2gnn_jax import evaluation, metrics
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import get_recipe
from a2gnn_jax.localize import Localization, fall_back
from a2gnn_jax.map import map_weights, mapfile

DEFAULT = get_recipe("default")           # merge "best": 10 inliers over several images


# ------------------------------------------------------------------------------ the rule
@pytest.mark.parametrize("num_images, refused, inliers, matches, fallback_inliers, taken", [
    (10, False, 10, 100, 50, False),      # accepted (10 of several images): kept
    (10, False, 9, 100, 50, True),        # refused: 9 < 10, the fallback has more
    (10, False, 9, 100, 9, False),        # refused, the fallback no better: kept
    (1, False, 8, 100, 20, False),        # one image: 8 suffice
    (1, False, 7, 100, 8, True),
    (10, True, 40, 100, 41, True),        # refused elsewhere (localize's failure)
    (10, True, 40, 100, 40, False),
])
def test_the_fallback_replaces_only_a_refused_pose_and_only_with_more_inliers(
        num_images, refused, inliers, matches, fallback_inliers, taken):
    assert solve.takes_fallback(DEFAULT, num_images, refused, inliers, matches,
                                fallback_inliers) is taken


def test_the_rule_follows_the_recipes_inlier_ratio():
    recipe = get_recipe("default", min_inlier_ratio=0.5)
    assert solve.takes_fallback(recipe, 10, False, 40, 100, 41)        # 0.4 < 0.5: refused
    assert not solve.takes_fallback(recipe, 10, False, 60, 100, 61)


# ----------------------------------------------------------------------- localize's use
def localization(success: bool, inliers: int, K=np.eye(3), weights="first") -> Localization:
    return Localization(name="q.jpg", success=success, num_inliers=inliers, num_matches=100,
                        database=("a.jpg", "b.jpg"), K=K, weights=weights,
                        reason="" if success else "pose not accepted")


@pytest.mark.parametrize("first, other, expected", [
    (localization(True, 30), localization(True, 90, weights="fb"), "first"),
    (localization(False, 6), localization(True, 30, weights="fb"), "fb"),
    (localization(False, 6), localization(False, 5, weights="fb"), "first"),
    (localization(False, 6), localization(False, 7, weights="fb"), "fb"),
])
def test_localize_falls_back_on_a_refused_pose(first, other, expected):
    calls = []

    def fallback():
        calls.append(1)
        return other

    chosen = fall_back(first, fallback, DEFAULT)
    assert chosen.weights == expected
    assert len(calls) == (0 if first.success else 1)


def test_a_query_that_failed_before_matching_is_not_tried_again():
    failed = Localization(name="q.jpg", success=False, reason="image file missing")

    def fallback():
        raise AssertionError("the fallback ran")

    assert fall_back(failed, fallback, DEFAULT) is failed


# ---------------------------------------------------------------------- evaluate.py's use
def entry(name: str, error: float | None, inliers: int, n_images: int = 10) -> dict:
    success = error is not None
    return {"scene": "s", "name": name, "success": success,
            "R_err": 0.1 if success else None, "t_err": 0.01 if success else None,
            "reproj_err_px": error, "n2d": 100, "n3d": 200, "n_gt": 50, "n_matches": 100,
            "n_correct": inliers, "n_inliers": inliers, "n_images": n_images}


def run_of(label: str, entries: list[dict], ms: float) -> dict:
    recipe = get_recipe("default", topk=10).resolved().to_dict()
    return {"checkpoint": label, "dataset": "d", "topk": 10, "merge": "best",
            "retrieval_rank": 1, "recipe": recipe, "n_queries": len(entries),
            "ms_per_query": ms, "per_query": entries}


def test_the_combined_run_takes_the_fallbacks_pose_where_the_rule_says():
    first = run_of("ft", [entry("a", 0.4, 40), entry("b", 80.0, 6), entry("c", None, 0),
                          entry("d", 0.5, 7)], ms=100.0)
    other = run_of("start", [entry("a", 9.0, 90), entry("b", 0.3, 12), entry("c", 0.6, 20),
                             entry("d", 50.0, 5)], ms=60.0)
    combined = evaluation.fallback_run(first, other)
    # a: accepted, kept; b, c: refused, the fallback has more inliers; d: refused, fewer.
    errors = [0.4, 0.3, 0.6, 0.5]
    assert [e["reproj_err_px"] for e in combined["per_query"]] == errors
    assert combined["fallback"] == {"checkpoint": "start", "tried": 3, "taken": ["b", "c"]}
    assert combined["checkpoint"] == evaluation.fallback_label("ft", "start")
    expected = metrics.reprojection_auc(np.asarray(errors), (1, 5, 10))
    assert [combined["auc_px"][k] for k in ("1", "5", "10")] == pytest.approx(list(expected))
    assert combined["failed"] == 0
    assert combined["ms_per_query"] == pytest.approx(100.0 + 60.0 * 3 / 4)
    assert first["per_query"][1]["reproj_err_px"] == 80.0       # the inputs stay as they were


def test_a_failed_query_counts_as_infinite_error_in_the_combined_run():
    first = run_of("ft", [entry("a", None, 3), entry("b", 1.0, 30)], ms=1.0)
    other = run_of("start", [entry("a", None, 2), entry("b", 2.0, 60)], ms=1.0)
    combined = evaluation.fallback_run(first, other)
    assert combined["failed"] == 1 and combined["fallback"]["taken"] == []
    expected = metrics.reprojection_auc(np.asarray([math.inf, 1.0]), (5,))[0]
    assert combined["auc_px"]["5"] == pytest.approx(expected)


@pytest.mark.parametrize("change, message", [
    (lambda run: run.update(topk=1), "differ in topk"),
    (lambda run: run["per_query"].reverse(), "different queries"),
])
def test_runs_that_do_not_pair_are_refused(change, message):
    first = run_of("ft", [entry("a", 1.0, 30), entry("b", 1.0, 30)], ms=1.0)
    other = run_of("start", [entry("a", 1.0, 30), entry("b", 1.0, 30)], ms=1.0)
    change(other)
    with pytest.raises(ValueError, match=message):
        evaluation.fallback_run(first, other)


def test_records_without_their_image_count_are_refused():
    old = [{k: v for k, v in entry("a", 1.0, 3).items() if k != "n_images"}]
    with pytest.raises(ValueError, match="n_images"):
        evaluation.fallback_run(run_of("ft", old, 1.0), run_of("start", old, 1.0))


# ------------------------------------------------------------ the fine-tuned weights' start
def fake_map(folder, start):
    """A map folder with fine-tuned weights keyed to it (their files not read here)."""
    folder.mkdir()
    (folder / mapfile.FILE_NAME).write_bytes(b"map")
    weights = folder / map_weights.WEIGHTS_DIR
    weights.mkdir()
    extra = {"map_sha256": map_weights.map_digest(folder)}
    if start is not None:
        extra["start_checkpoint"] = str(start)
    (weights / orbax_io.EXTRA_FILE).write_text(json.dumps(extra))
    return folder


def test_the_fine_tuned_weights_fall_back_on_their_start(tmp_path):
    start = tmp_path / "start"
    start.mkdir()
    folder = fake_map(tmp_path / "map", start)
    chosen, lines = map_weights.fallback_for_map(None, True, None, folder)
    assert chosen == start and "the fine-tuned weights' start" in lines[0]
    assert map_weights.fallback_for_map(None, False, None, folder) == (None, [])
    # An explicit --checkpoint means those weights alone, unless a fallback is named.
    assert map_weights.fallback_for_map(None, True, tmp_path / "ckpt", folder) == (None, [])
    named = tmp_path / "named"
    assert map_weights.fallback_for_map(named, True, tmp_path / "ckpt", folder)[0] == named


def test_a_relative_start_is_found_from_the_repository(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # not where weights/a2gnn lies
    folder = fake_map(tmp_path / "map", "weights/a2gnn")
    chosen, _ = map_weights.fallback_for_map(None, True, None, folder)
    assert chosen == map_weights.REPOSITORY_ROOT / "weights" / "a2gnn" and chosen.is_dir()


@pytest.mark.parametrize("start, note", [
    ("gone/weights", "is not found"),
    (None, "names no start_checkpoint"),
])
def test_a_missing_start_gives_no_fallback_and_says_why(tmp_path, monkeypatch, start, note):
    monkeypatch.chdir(tmp_path)
    folder = fake_map(tmp_path / "map", start)
    chosen, lines = map_weights.fallback_for_map(None, True, None, folder)
    assert chosen is None and note in lines[0] and "--fallback-checkpoint" in lines[0]
