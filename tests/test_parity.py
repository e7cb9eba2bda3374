"""The torch-key mapping and the parity tool, against the shared reference fixtures."""
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import graph, layers, losses
from a2gnn_jax import parity
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.checkpoints import torch_mapping, torch_reader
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


# ---------------------------------------------------------------- parity of the cases with gradients
# The default run checks the two cases that have reference gradients, padded into one
# batch and run by one compiled per-sample forward + gradient per fixture directory
# (the CLI compiles once per case; its full runs are the slow tests below). The common
# Sinkhorn iteration count is the larger of the two cases': the reference stopped the
# other case early because its potentials had converged (change < 1e-6), so the
# further iterations stay far inside the tolerances (checked here, not assumed).
GRADIENT_CASES = ("10x12", "37x45")
PADDED_SLOTS = (40, 48)           # (2D, 3D) slots, more than either case has


def padded_case_batches(cases, m_slots, n_slots):
    """Each case as a one-sample batch padded to (m_slots, n_slots), dustbins last;
    stacked on a new leading axis (vmapped). Padding holds garbage, not zeros."""
    rng = np.random.default_rng(5)
    batches = []
    for case in cases:
        batch = parity.case_batch(case)
        n2d, n3d = batch["pts2d"].shape[1], batch["pts3d"].shape[1]
        padded = {}
        for key, slots, n in (("pts2d", m_slots, n2d), ("color2d", m_slots, n2d),
                              ("pts3d", n_slots, n3d), ("color3d", n_slots, n3d),
                              ("pts3d_world", n_slots, n3d)):
            filler = rng.normal(size=(1, slots - n, batch[key].shape[-1])).astype(np.float32)
            padded[key] = np.concatenate([batch[key], filler], axis=1)
        padded["mask2d"] = np.arange(m_slots)[None] < n2d
        padded["mask3d"] = np.arange(n_slots)[None] < n3d
        matches = np.zeros((1, n_slots + 1, m_slots + 1), bool)
        rows, cols = list(range(n3d)) + [n_slots], list(range(n2d)) + [m_slots]
        matches[np.ix_([0], rows, cols)] = batch["matches_bin"]
        padded.update(matches_bin=matches, R=batch["R"], t=batch["t"], K=batch["K"],
                      sample_valid=batch["sample_valid"])
        batches.append(padded)
    return {key: np.stack([b[key] for b in batches]) for key in batches[0]}


def unpadded_outputs(outputs, index, n2d, n3d):
    """Sample `index` of vmapped padded outputs, cut back to the case's own shapes."""
    cut = {}
    for key, value in outputs.items():
        value = np.asarray(value[index])                  # (1, ...)
        if key in ("ot_cost", "scores", "log_scores", "mutual_mask", "match_probs"):
            rows = list(range(n3d)) + [value.shape[1] - 1]
            cols = list(range(n2d)) + [value.shape[2] - 1]
            cut[key] = value[:, rows][:, :, cols]
        elif key == "u":
            cut[key] = np.concatenate([value[:, :n3d], value[:, -1:]], axis=1)
        elif key == "v":
            cut[key] = np.concatenate([value[:, :n2d], value[:, -1:]], axis=1)
        elif key.startswith(("desc2d", "knn_idx2d")) or re.fullmatch(r"self\d+_x\d_2d", key):
            cut[key] = value[:, :n2d]
        elif key.startswith(("desc3d", "knn_idx3d")) or re.fullmatch(r"self\d+_x\d_3d", key):
            cut[key] = value[:, :n3d]
    return cut


@pytest.fixture(scope="module", params=sorted(ARCHITECTURES))
def gradient_cases_report(request):
    """{case: (rows, per-tensor gradient results)} for both gradient cases of a fixture."""
    fixture = request.param
    directory = require_shared(fixture)
    config = config_for(fixture)
    params = torch_mapping.state_dict_to_params(
        torch_reader.read_state_dict(directory / "reference.ckpt"), config)
    cases = [dict(np.load(directory / f"case_{name}.npz")) for name in GRADIENT_CASES]
    iters = max(int(case["sinkhorn_iters"]) for case in cases)
    net = model_lib.A2GNN(config)

    def forward_and_loss(p, batch):
        outputs = net.apply({"params": p}, batch, iters=iters, return_intermediates=True)
        loss, pieces = losses.total_loss(outputs, batch, parity.RPTHRES, config.loss_log_eps)
        return loss, (pieces, outputs)

    per_sample = jax.jit(jax.vmap(jax.value_and_grad(forward_and_loss, has_aux=True),
                                  in_axes=(None, 0)))
    batches = padded_case_batches(cases, *PADDED_SLOTS)
    (_, (pieces, outputs)), grads = jax.device_get(per_sample(params, batches))
    report = {}
    for index, (name, case) in enumerate(zip(GRADIENT_CASES, cases)):
        n2d, n3d = len(case["pts2d_bvs"]), len(case["pts3d_bvs"])
        rows = parity.compare_case(unpadded_outputs(outputs, index, n2d, n3d),
                                   {key: value[index] for key, value in pieces.items()}, case)
        sample_grads = jax.tree_util.tree_map(lambda g: g[index], grads)
        grad_rows, per_tensor = parity.compare_gradients(
            torch_mapping.params_to_state_dict(sample_grads, config, include_aliases=False),
            dict(np.load(directory / f"grads_{name}.npz")))
        report[name] = (rows + grad_rows, per_tensor)
    return fixture, report


def test_gradient_cases_match_reference_padded(gradient_cases_report):
    fixture, report = gradient_cases_report
    for name, (rows, per_tensor) in report.items():
        failed = [(row["stage"], row["rel"], row.get("note", "")) for row in rows if not row["ok"]]
        assert not failed, (fixture, name, failed)
        stages = {row["stage"] for row in rows}
        assert {"desc2d_att2", "knn_idx3d", "ot_scores", "mutual_mask", "match_probs",
                "loss"} <= stages
        assert len(per_tensor) == (221 if fixture == "parity" else 121)
        assert all(result["ok"] for result in per_tensor.values())


def test_cli_reports_unreadable_inputs_with_exit_2(tmp_path, capsys):
    status = parity.main(["--checkpoint", str(tmp_path / "missing.ckpt"),
                          "--fixtures", str(tmp_path)])
    assert status == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "missing.ckpt" in err and err.count("\n") == 1


def test_truncated_fixture_is_refused_naming_the_file(tmp_path, capsys):
    directory = require_shared("parity")
    truncated = tmp_path / "case_10x12.npz"
    truncated.write_bytes((directory / "case_10x12.npz").read_bytes()[:-200])
    with pytest.raises(ValueError, match="case_10x12.npz: unreadable or truncated fixture"):
        parity.read_fixture(truncated, parity.CASE_KEYS)

    status = parity.main(["--checkpoint", str(directory / "reference.ckpt"),
                          "--fixtures", str(tmp_path)])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1
    assert f"error: {truncated}: unreadable or truncated fixture" in err


@pytest.mark.parametrize("offset,ok", [(5e-7, True), (2e-6, False)])
def test_real_gradient_passes_by_relative_error_or_the_absolute_floor(offset, ok):
    # A tiny bias gradient: 5e-7 off is 5e-3 relative, yet every entry is within 1e-6.
    reference = {"matcher.attn.proj.0.bias": np.array([1e-4, -1e-4, 0.0])}
    ours = {name: value + offset for name, value in reference.items()}
    big = {"matcher.attn.proj.0.weight": np.full(3, 10.0)}
    rows, per_tensor = parity.compare_gradients({**ours, **big}, {**reference, **big})

    result = per_tensor["matcher.attn.proj.0.bias"]
    assert result["kind"] == "real" and result["rel_frobenius"] > parity.GRAD_REL_TOL
    assert result["ok"] is ok and rows[0]["ok"] is ok


def test_format_report_last_line():
    case = dict(np.load(require_shared("parity") / "case_10x12.npz"))
    outputs, pieces = fixture_as_outputs(case)
    rows = parity.compare_case(outputs, pieces, case)
    report = parity.summarise({"architecture": "a2gnn", "checkpoint": "-",
                               "cases": {"10x12": {"rows": rows, "ok": True}}})
    match = LAST_LINE.fullmatch(parity.format_report(report).splitlines()[-1])
    assert match and match.group(1) == "1" and match.group(5) == "yes"


@pytest.mark.slow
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
