"""The inference recipe: its presets against the settings they name, every field checked,
read back from what it writes, and the flags that override it."""
from __future__ import annotations

import argparse
import dataclasses
import json

import pytest

from a2gnn_jax import cli
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.inference import recipe as recipe_lib
from a2gnn_jax.inference.recipe import InferenceRecipe, get_recipe


@pytest.mark.parametrize("name,topk,merge,ransac,refined,rolls,prune", [
    # the papers' evaluation: top-1, merge after, OpenCV AP3P 1000 trials, no refinement
    ("reference", 1, "after", pose_lib.PROTOCOL_RANSAC, False, (), 0),
    # what localize does: hloc's LO-RANSAC (10000 trials), refined
    ("default", 10, "best", pose_lib.LO_RANSAC, True, (), 0),
    # rolls and pruning unite several passes: 100000 trials
    ("accurate", 1, "after", dataclasses.replace(pose_lib.LO_RANSAC, iterations=100000), True,
     (-12.0, 0.0, 12.0), 256),
])
def test_presets_resolve_to_the_settings_they_name(name, topk, merge, ransac, refined, rolls,
                                                    prune):
    recipe = get_recipe(name)
    assert recipe.name == name
    assert (recipe.topk, recipe.merge, recipe.query_rolls, recipe.prune_query) == (
        topk, merge, rolls, prune)
    assert recipe.ransac() == ransac
    assert recipe.refines is refined
    resolved = recipe.resolved()
    assert resolved.ransac_iterations == ransac.iterations and resolved.refine_pose is refined
    assert resolved.ransac() == ransac
    assert recipe.match_threshold is None and recipe.precision == "float32"
    assert recipe.max_points == 1024


def test_fields_that_follow_others_follow_overrides():
    # The default recipe with rolls gets the united passes' budget; with AP3P the protocol
    # budget and no refinement.
    assert get_recipe("default", query_rolls=(0.0, 10.0)).ransac().iterations == 100000
    ap3p = get_recipe("default", pose_solver="ap3p", ransac_seed=0)
    assert ap3p.ransac() == pose_lib.PROTOCOL_RANSAC and not ap3p.refines
    assert get_recipe("reference", refine_pose=True).refines
    assert get_recipe("reference", ransac_iterations=None) == get_recipe("reference")


@pytest.mark.parametrize("merge,num_images,needed", [
    ("mutual", 10, 8), ("after", 1, 8), ("best", 1, 8), ("after", 10, 10), ("best", 2, 10)])
def test_needed_inliers(merge, num_images, needed):
    assert get_recipe("default", merge=merge).needed_inliers(num_images) == needed
    assert get_recipe("default", merge=merge, min_inliers=3).needed_inliers(num_images) == 3


@pytest.mark.parametrize("field,value", [
    ("topk", 0), ("topk", 1.5), ("topk", True), ("merge", "union"), ("pose_solver", "p3p"),
    ("ransac_iterations", 0), ("ransac_threshold", 0.0), ("ransac_threshold", float("nan")),
    ("refine_pose", "yes"), ("query_rolls", (0.0, 0.0)), ("query_rolls", (float("inf"),)),
    ("query_rolls", (200.0,)), ("query_rolls", tuple(float(a) for a in range(13))),
    ("prune_query", 5), ("prune_query", -1), ("match_threshold", 1.0),
    ("match_threshold", float("nan")), ("match_threshold", -0.1), ("min_inliers", 0),
    ("min_inlier_ratio", 1.5), ("min_inlier_ratio", float("nan")), ("precision", "float16"),
    ("max_points", 0), ("max_points", 2048), ("max_position_uncertainty", 0.0),
    ("max_position_uncertainty", -0.01), ("max_position_uncertainty", float("inf")),
    ("max_position_uncertainty", True),
])
def test_every_field_is_checked_and_named(field, value):
    with pytest.raises(ValueError, match=field.replace("_", "[_ ]") + "|query (rolls|pruning)"):
        get_recipe("default", **{field: value})


@pytest.mark.parametrize("limit,relative,refused", [
    (None, 5.0, False), (0.01, 0.0099, False), (0.01, 0.01, False), (0.01, 0.0101, True),
    (0.01, float("inf"), True), (0.005, 0.02, True)])
def test_position_uncertainty_rule(limit, relative, refused):
    reason = get_recipe("default", max_position_uncertainty=limit).rejects_uncertain(relative)
    assert bool(reason) == refused
    if refused:
        assert "--max-position-uncertainty" in reason and f"{relative:.2%}" in reason


def test_a_seed_ap3p_cannot_take_is_refused():
    with pytest.raises(ValueError, match="seed"):
        get_recipe("reference", ransac_seed=3)


def test_the_pruning_minimum_is_the_models():
    assert recipe_lib.MIN_PRUNE_KEEP == model_lib.MIN_POINTS_PER_SIDE
    get_recipe("default", prune_query=model_lib.MIN_POINTS_PER_SIDE)
    with pytest.raises(ValueError):
        get_recipe("default", prune_query=model_lib.MIN_POINTS_PER_SIDE - 1)


@pytest.mark.parametrize("name", sorted(recipe_lib.RECIPES))
def test_written_recipes_read_back_equal(name):
    recipe = get_recipe(name, match_threshold=0.3, min_inliers=12).resolved()
    text = json.dumps(recipe.to_dict())
    assert InferenceRecipe.from_dict(json.loads(text)) == recipe


def test_unknown_names_and_fields_are_refused():
    with pytest.raises(ValueError, match="'fast'.*accurate, default, reference"):
        get_recipe("fast")
    with pytest.raises(ValueError, match="results.json.*unknown recipe field.*'topn'"):
        InferenceRecipe.from_dict({"topn": 3}, where="results.json")
    assert get_recipe("default", topk=None) == get_recipe("default")


def parse(argv, default="default"):
    parser = argparse.ArgumentParser()
    cli.add_recipe_arguments(parser, default_recipe=default)
    return cli.recipe_from_args(parser, parser.parse_args(argv))


def test_flags_override_one_field_each():
    assert parse([]) == get_recipe("default")
    assert parse(["--recipe", "accurate"]) == get_recipe("accurate")
    recipe = parse(["--recipe", "reference", "--pose-solver", "colmap", "--topk", "5",
                    "--merge", "best", "--ransac-seed", "4", "--no-refine-pose",
                    "--query-rolls", "-10", "10", "--prune-query", "128",
                    "--min-inliers", "12", "--min-inlier-ratio", "0.1", "--precision",
                    "bfloat16", "--max-points", "512", "--ransac-iterations", "2000",
                    "--max-position-uncertainty", "0.02"])
    assert recipe == InferenceRecipe(
        name="reference", topk=5, merge="best", pose_solver="colmap", ransac_iterations=2000,
        ransac_seed=4, refine_pose=False, query_rolls=(-10.0, 10.0), prune_query=128,
        min_inliers=12, min_inlier_ratio=0.1, precision="bfloat16", max_points=512,
        max_position_uncertainty=0.02)


def test_or_threshold_is_an_alias_of_match_threshold():
    assert parse(["--or-threshold", "0.3"]).match_threshold == 0.3
    assert parse(["--match-threshold", "0"]).match_threshold == 0.0


@pytest.mark.parametrize("argv", [
    ["--match-threshold", "nan"], ["--match-threshold", "1.5"], ["--query-rolls", "400"],
    ["--query-rolls", "5", "5"], ["--prune-query", "3"], ["--max-points", "4096"],
    ["--recipe", "reference", "--ransac-seed", "2"], ["--recipe", "fast"],
    ["--ransac-iterations", "1e20"], ["--max-position-uncertainty", "0"],
    ["--max-position-uncertainty", "nan"],
])
def test_bad_flags_are_parse_errors(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse(argv)
    assert exit_info.value.code == 2
    flag = argv[0] if argv[0] != "--recipe" or argv[1] == "fast" else "--ransac-seed"
    assert flag.lstrip("-").split("-")[0] in capsys.readouterr().err


def test_poselib_without_the_package_is_refused_before_any_work(monkeypatch):
    real_find_spec = recipe_lib.importlib.util.find_spec
    monkeypatch.setattr(recipe_lib.importlib.util, "find_spec",
                        lambda name: None if name == "poselib" else real_find_spec(name))
    with pytest.raises(ValueError, match="pose_solver='poselib'.*not installed"):
        get_recipe("default", pose_solver="poselib")
    get_recipe("default", pose_solver="colmap")
