"""The torch-key mapping and the parity tool, against the shared reference fixtures."""
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax import graph, layers, parity
from a2gnn_jax import model as model_lib
from a2gnn_jax.checkpoints import torch_mapping
from a2gnn_jax.config import ModelConfig, load_model_config
from conftest import REPO_ROOT, require_shared

ARCHITECTURES = {"parity": "a2gnn", "parity_gomatch": "gomatch"}
LAST_LINE = re.compile(r"parity: (\d+) cases, worst rel error (\S+) \((\S+)/(\S+)\), "
                       r"matches identical: (yes|no)")


def config_for(fixture):
    return load_model_config(REPO_ROOT / "configs" / f"{ARCHITECTURES[fixture]}.yaml")


def read_keys(fixture):
    rows = [line.split("\t") for line in (require_shared(fixture) / "keys.txt").read_text().splitlines()]
    return {name: tuple(int(v) for v in re.findall(r"\d+", shape)) for name, shape, _ in rows}


def grads_as_state_dict(fixture):
    """A grads file (same keys and shapes as the state_dict) with the kp3d_enc aliases added."""
    grads = dict(np.load(require_shared(fixture) / "grads_10x12.npz"))
    for name in list(grads):
        if ".kp2d_enc." in name:
            grads[name.replace(".kp2d_enc.", ".kp3d_enc.")] = grads[name]
    return grads


@pytest.mark.parametrize("fixture", sorted(ARCHITECTURES))
def test_detect_architecture_from_keys(fixture):
    assert torch_mapping.detect_architecture(read_keys(fixture)) == ARCHITECTURES[fixture]


def test_detect_architecture_rejects_foreign_keys():
    with pytest.raises(ValueError, match="cannot recognise"):
        torch_mapping.detect_architecture(["backbone.conv1.weight"])


@pytest.mark.parametrize("fixture", sorted(ARCHITECTURES))
def test_mapping_round_trip_covers_every_key(fixture):
    config = config_for(fixture)
    keys = read_keys(fixture)
    state_dict = grads_as_state_dict(fixture)
    assert set(state_dict) == set(keys)
    params = torch_mapping.state_dict_to_params(state_dict, config)
    # The mapped tree is exactly the model's parameter tree.
    shapes = jax.eval_shape(lambda: model_lib.A2GNN(config).init(
        jax.random.PRNGKey(0), model_lib.dummy_batch(config))["params"])
    assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(params)
    assert all(a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(shapes),
                                                  jax.tree_util.tree_leaves(params)))
    back = torch_mapping.params_to_state_dict(params, config)
    assert {k: v.shape for k, v in back.items()} == keys
    for name, value in state_dict.items():
        np.testing.assert_array_equal(back[name], value, err_msg=name)
    without_aliases = torch_mapping.params_to_state_dict(params, config, include_aliases=False)
    assert not any(".kp3d_enc." in name for name in without_aliases)


def test_mapping_reports_every_bad_key_by_name():
    config = config_for("parity_gomatch")
    state_dict = grads_as_state_dict("parity_gomatch")
    del state_dict["matcher.raw_matcher.attention.att.layers.1.mlp.3.bias"]
    state_dict["matcher.raw_matcher.attention.att.layers.0.extra.weight"] = np.zeros(3)
    state_dict["matcher.classifier.conv_out.weight"] = np.zeros((1, 64, 1), np.float32)
    alias = "matcher.raw_matcher.kp3d_enc.conv_3.conv1.0.weight"
    state_dict[alias] = state_dict[alias] + 1
    with pytest.raises(torch_mapping.CheckpointMappingError) as err:
        torch_mapping.state_dict_to_params(state_dict, config)
    message = str(err.value)
    for fragment in ("missing keys (1)", "layers.1.mlp.3.bias", "unexpected keys (1)",
                     "layers.0.extra.weight", "mis-shaped keys (1)",
                     "classifier.conv_out.weight: (1, 64, 1), expected (1, 128, 1)",
                     "differing from kp2d_enc (1)", alias):
        assert fragment in message, fragment


def test_a2gnn_checkpoint_does_not_fit_gomatch_config():
    with pytest.raises(torch_mapping.CheckpointMappingError, match="annuconv1"):
        torch_mapping.state_dict_to_params(grads_as_state_dict("parity"), config_for("parity_gomatch"))


@pytest.mark.parametrize("ring_size", [1, 3])
def test_conv2d_weight_layout_vs_strided_convolution(ring_size):
    """A torch-layout (out, in, 1, r) stride-r conv, by its definition, equals EdgeConv."""
    rng = np.random.default_rng(ring_size)
    channels, out_channels, k, n = 4, 5, 9, 11
    weight = rng.normal(size=(out_channels, 2 * channels, 1, ring_size)).astype(np.float32)
    bias = rng.normal(size=out_channels).astype(np.float32)
    x = rng.normal(size=(1, n, channels)).astype(np.float32)
    idx = rng.integers(0, n, (1, n, k)).astype(np.int32)
    edges = np.asarray(graph.edge_features(jnp.asarray(x), jnp.asarray(idx)))[0]   # (n, k, 2C)
    expected = np.zeros((n, k // ring_size, out_channels))
    for i in range(n):
        for g in range(k // ring_size):
            for t in range(ring_size):
                expected[i, g] += weight[:, :, 0, t] @ edges[i, g * ring_size + t]
    expected += bias
    params = {"kernel": torch_mapping.torch_weight_to_kernel(weight), "bias": bias}
    ours = layers.EdgeConv(out_channels, ring_size=ring_size).apply(
        {"params": params}, jnp.asarray(x), jnp.asarray(idx))
    np.testing.assert_allclose(np.asarray(ours)[0], expected, atol=1e-4)
    np.testing.assert_array_equal(torch_mapping.kernel_to_torch_weight(params["kernel"], ring_size),
                                  weight)


def test_roundoff_gradient_rule_matches_readme_counts():
    for fixture, expected in (("parity", 103), ("parity_gomatch", 54)):
        names = np.load(require_shared(fixture) / "grads_10x12.npz").files
        assert sum(parity.is_roundoff_gradient(n) for n in names) == expected


def fixture_as_outputs(case):
    """Outputs dict as the model would return it, built from the reference arrays."""
    outputs = {k: case[k][None] for k in case if k.startswith(("desc", "self", "knn_idx"))}
    outputs.update(desc2d=case["desc2d_final"][None], desc3d=case["desc3d_final"][None],
                   ot_cost=case["ot_cost"][None], u=case["ot_u"][None], v=case["ot_v"][None],
                   scores=case["ot_scores"][None], mutual_mask=case["mutual_mask"][None],
                   match_probs=case["match_probs"][None])
    pieces = {name: np.asarray(case[name])[None] for name in parity.LOSS_PIECES}
    return outputs, pieces


def test_comparison_rules_catch_each_kind_of_error():
    case = dict(np.load(require_shared("parity") / "case_37x45.npz"))
    outputs, pieces = fixture_as_outputs(case)
    rows = parity.compare_case(outputs, pieces, case)
    assert all(row["ok"] for row in rows)
    report = parity.summarise({"architecture": "a2gnn", "checkpoint": "-",
                               "cases": {"37x45": {"rows": rows, "ok": True}}})
    assert report["ok"] and report["matches_identical"]

    outputs["desc3d_att1"] = outputs["desc3d_att1"] * (1 + 3e-4)
    outputs["mutual_mask"] = outputs["mutual_mask"].copy()
    outputs["mutual_mask"][0, 0, 0] ^= True
    pieces["loss_cls"] = pieces["loss_cls"] * (1 + 2e-4)
    failed = {row["stage"] for row in parity.compare_case(outputs, pieces, case) if not row["ok"]}
    assert failed == {"desc3d_att1", "mutual_mask", "loss_cls"}


@pytest.mark.parametrize("fixture", sorted(ARCHITECTURES))
def test_parity_tool_smallest_case(fixture, tmp_path, capsys):
    directory = require_shared(fixture)
    json_path = tmp_path / "parity.json"
    status = parity.main(["--checkpoint", str(directory / "reference.ckpt"), "--fixtures",
                          str(directory), "--cases", "10x12", "--json", str(json_path)])
    lines = capsys.readouterr().out.strip().splitlines()
    match = LAST_LINE.fullmatch(lines[-1])
    assert match, lines[-1]
    assert status == 0, "\n".join(lines)
    assert match.group(1) == "1" and match.group(5) == "yes" and float(match.group(2)) < 1e-3
    report = json.loads(json_path.read_text())
    assert report["architecture"] == ARCHITECTURES[fixture]
    stages = {row["stage"] for row in report["cases"]["10x12"]["rows"]}
    assert {"desc2d_att2", "knn_idx3d", "ot_scores", "mutual_mask", "match_probs", "loss"} <= stages
    assert len(report["cases"]["10x12"]["gradients"]) == (221 if fixture == "parity" else 121)


@pytest.mark.slow
@pytest.mark.parametrize("fixture", sorted(ARCHITECTURES))
def test_parity_tool_all_cases(fixture, capsys):
    directory = require_shared(fixture)
    status = parity.main(["--checkpoint", str(directory / "reference.ckpt"),
                          "--fixtures", str(directory)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert status == 0, last
    assert LAST_LINE.fullmatch(last).group(1) == str(len(parity.case_names(directory)))
