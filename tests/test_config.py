"""Config loading: dotted overrides (incl. list indices), strict fields, round trips."""
import dataclasses

import pytest

from a2gnn_jax import config as config_lib
from a2gnn_jax.config import ConfigError, ModelConfig
from a2gnn_jax.experiment import CONFIG_DIR as REPO_CONFIGS, load_experiment


@pytest.mark.parametrize("item, expected", [
    ("a.b=3", {"a": {"b": 3}, "l": [{"x": 1}, {"x": 2}]}),
    ("l.1.x=7", {"a": {"b": 1}, "l": [{"x": 1}, {"x": 7}]}),
    ("new.deep.key=[1, 2]", {"a": {"b": 1}, "l": [{"x": 1}, {"x": 2}],
                             "new": {"deep": {"key": [1, 2]}}}),
])
def test_apply_override(item, expected):
    data = {"a": {"b": 1}, "l": [{"x": 1}, {"x": 2}]}
    config_lib.apply_override(data, item)
    assert data == expected


@pytest.mark.parametrize("item", ["l.5.x=1", "l.x=1", "a.b.c=1", "no_equals_sign"])
def test_bad_override_is_named(item):
    data = {"a": {"b": 1}, "l": [{"x": 1}]}
    with pytest.raises(ConfigError, match="override"):
        config_lib.apply_override(data, item)


def test_unknown_field_is_named():
    with pytest.raises(ConfigError, match="num_neighbours"):
        config_lib.from_dict(ModelConfig, {"num_neighbours": 9})


def test_model_config_round_trip_and_validation():
    cfg = config_lib.from_dict(ModelConfig, {"num_neighbors": 12, "num_groups": 4})
    assert config_lib.from_dict(ModelConfig, config_lib.to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="divisible"):
        ModelConfig(num_neighbors=10, num_groups=3)


@pytest.mark.parametrize("name", sorted(p.stem for p in REPO_CONFIGS.glob("*.yaml")
                                        if p.stem not in ("a2gnn", "gomatch", "datasets")))
def test_every_experiment_config_loads_and_opens_with_its_command(name):
    path = REPO_CONFIGS / f"{name}.yaml"
    assert path.read_text().startswith("# python train.py --config"), path
    config = load_experiment(path, ["train.steps=3"])
    assert config.train.steps == 3


@pytest.mark.parametrize("override,named", [
    ("num_groups=0", "model.num_groups=0"), ("num_heads=0", "model.num_heads=0"),
    ("feature_dim=0", "model.feature_dim=0"), ("num_neighbors=-9", "model.num_neighbors=-9"),
    ("sinkhorn_iters=0", "model.sinkhorn_iters=0"), ("sinkhorn_eps=0", "model.sinkhorn_eps=0")])
def test_zero_or_negative_sizes_are_config_errors_not_crashes(tmp_path, override, named):
    # As a checkpoint's model.yaml, a train --set or a bench --set gives them.
    path = tmp_path / "model.yaml"
    path.write_text("num_neighbors: 9\nnum_groups: 3\nnum_heads: 4\n")
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        config_lib.load_model_config(path, [override])


@pytest.mark.parametrize("overrides, base", [
    (["model.compute_dtype=bfloat16"], "a2gnn"),
    (["model=gomatch", "model.compute_dtype=bfloat16"], "gomatch")])
def test_a_model_named_by_its_base_takes_field_overrides(overrides, base):
    # configs/synthetic_quick.yaml names its model (`model: a2gnn`); a field override
    # keeps that base's fields and changes only the one named.
    config = load_experiment(REPO_CONFIGS / "synthetic_quick.yaml", overrides)
    want = config_lib.load_model_config(REPO_CONFIGS / f"{base}.yaml")
    assert config.model.compute_dtype == "bfloat16"
    assert dataclasses.replace(config.model, compute_dtype="float32") == want


@pytest.mark.parametrize("text, expected", [("5e-4", 5e-4), ("1E3", 1000.0), ("2.5e-3", 2.5e-3)])
def test_exponent_without_a_dot_is_a_float(text, expected):
    # PyYAML reads `5e-4` as a string (YAML 1.1 wants a dot); a float field takes it.
    config = load_experiment(REPO_CONFIGS / "real_a2gnn.yaml", [f"train.lr={text}"])
    assert config.train.lr == expected


def test_a_word_for_a_float_is_named():
    with pytest.raises(ConfigError, match=r"train\.lr: expected float, got 'fast'"):
        load_experiment(REPO_CONFIGS / "real_a2gnn.yaml", ["train.lr=fast"])


def test_nested_settings_errors_name_their_place():
    with pytest.raises(ConfigError, match=r"train\.validation_ransac: .*method='epnp'"):
        load_experiment(REPO_CONFIGS / "real_a2gnn.yaml",
                        ["train.validation_ransac.method=epnp"])
    config = load_experiment(REPO_CONFIGS / "real_a2gnn.yaml",
                             ["train.validation_ransac.method=colmap",
                              "train.validation_ransac.iterations=10000"])
    assert (config.train.validation_ransac.method,
            config.train.validation_ransac.iterations) == ("colmap", 10000)


def test_validation_names_its_recipe():
    """train.validation_recipe: the preset validation solves with, at top-1, unrefined;
    validation_ransac / _query_rolls / _prune_query override its fields."""
    from a2gnn_jax.inference import pose as pose_lib
    from a2gnn_jax.inference.recipe import get_recipe
    plain = load_experiment(REPO_CONFIGS / "synthetic_quick.yaml").train.validation_inference()
    assert plain == get_recipe("reference", refine_pose=False)
    assert plain.ransac() == pose_lib.PROTOCOL_RANSAC
    accurate = load_experiment(REPO_CONFIGS / "synthetic_quick.yaml",
                               ["train.validation_recipe=accurate"]).train.validation_inference()
    assert (accurate.query_rolls, accurate.prune_query, accurate.refines) == (
        (-12.0, 0.0, 12.0), 256, False)
    assert accurate.ransac() == dataclasses.replace(pose_lib.LO_RANSAC, iterations=100000)
    # The shipped recipe's validation: LO-RANSAC with 10000 trials, as its config names.
    real = load_experiment(REPO_CONFIGS / "real_a2gnn.yaml").train.validation_inference()
    assert real.ransac() == pose_lib.LO_RANSAC and not real.refines
    rolled = load_experiment(REPO_CONFIGS / "synthetic_quick.yaml",
                             ["train.validation_query_rolls=[-5, 5]"]).train
    assert rolled.validation_inference().query_rolls == (-5.0, 5.0)


@pytest.mark.parametrize("override,named", [
    ("train.validation_recipe=fast", "train.validation_recipe"),
    ("train.validation_ransac.confidence=0.5", "train.validation_ransac"),
])
def test_a_validation_recipe_that_cannot_be_built_is_refused(override, named):
    overrides = [override]
    if "confidence" in override:
        overrides.append("train.validation_ransac.method=colmap")
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        load_experiment(REPO_CONFIGS / "synthetic_quick.yaml", overrides)
