"""The convert CLI and load_any_checkpoint on the shared reference checkpoints.

Independent checks of a conversion: the parameter values are exactly the reference
tensors' values, each shared-encoder tensor once (a multiset comparison, blind to
layouts), their count follows from keys.txt, and `bin_score` equals the dustbin cost the
reference computed (`ot_cost[-1, -1]` of a parity case).
"""
from __future__ import annotations

import ast
import contextlib
import io
import math
import re

import jax
import numpy as np
import pytest

from a2gnn_jax import convert
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import load_model_config
from conftest import REPO_ROOT, require_shared

FIXTURES = {"a2gnn": "parity", "gomatch": "parity_gomatch"}


def unique_reference_values(keys_txt) -> tuple[int, int]:
    """(tensors, values) in keys.txt, the kp3d_enc aliases of the shared encoder excluded."""
    tensors = values = 0
    for line in keys_txt.read_text().splitlines():
        name, shape, _ = line.split("\t")
        if ".kp3d_enc." not in name:
            tensors += 1
            values += math.prod(ast.literal_eval(shape))
    return tensors, values


def sorted_values(arrays) -> np.ndarray:
    return np.sort(np.concatenate([np.asarray(a, np.float32).ravel() for a in arrays]))


@pytest.fixture(scope="module", params=sorted(FIXTURES))
def converted(request, tmp_path_factory):
    """(architecture, fixture folder, destination, exit code, stdout) of one CLI run."""
    architecture = request.param
    folder = require_shared(FIXTURES[architecture])
    destination = tmp_path_factory.mktemp(architecture) / "converted"
    out = io.StringIO()     # a module-scoped fixture cannot use capsys
    with contextlib.redirect_stdout(out):
        code = convert.main([str(folder / "reference.ckpt"), str(destination)])
    return architecture, folder, destination, code, out.getvalue()


def test_cli_writes_the_reference_parameters(converted):
    architecture, folder, destination, code, stdout = converted
    assert code == 0

    params, config, extra = orbax_io.restore_params(destination)

    assert config == load_model_config(REPO_ROOT / "configs" / f"{architecture}.yaml")
    n_tensors, n_values = unique_reference_values(folder / "keys.txt")
    leaves = jax.tree.leaves(params)
    assert len(leaves) == n_tensors
    assert sum(np.size(leaf) for leaf in leaves) == n_values
    reference = convert.read_checkpoint(folder / "reference.ckpt").state_dict
    unique = [v for k, v in reference.items() if ".kp3d_enc." not in k]
    np.testing.assert_array_equal(sorted_values(leaves), sorted_values(unique))
    case = np.load(folder / "case_10x12.npz")
    assert np.asarray(params["bin_score"]) == case["ot_cost"][-1, -1]

    assert extra["architecture"] == architecture
    assert (extra["epoch"], extra["global_step"]) == (0, 40)
    assert extra["hyper_parameters"]["att_layers"] == ["self", "cross", "self"]
    assert f"architecture:     {architecture} (from keys" in stdout
    assert f"{n_tensors} arrays, {n_values:,} values" in stdout
    assert str(destination) in stdout


def test_load_any_checkpoint_gives_the_same_from_both_kinds(converted):
    architecture, folder, destination, _, _ = converted
    from_directory, config_directory = convert.load_any_checkpoint(destination)
    from_torch, config_torch = convert.load_any_checkpoint(folder / "reference.ckpt")

    assert config_directory == config_torch
    assert jax.tree.structure(from_directory) == jax.tree.structure(from_torch)
    for a, b in zip(jax.tree.leaves(from_directory), jax.tree.leaves(from_torch)):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cli_refuses_to_overwrite_then_overwrites(converted, capsys):
    _, folder, destination, _, _ = converted
    before = (destination / orbax_io.EXTRA_FILE).read_text()

    assert convert.main([str(folder / "reference.ckpt"), str(destination)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (destination / orbax_io.EXTRA_FILE).read_text() == before

    assert convert.main([str(folder / "reference.ckpt"), str(destination), "--overwrite"]) == 0


def test_cli_wrong_architecture_is_a_clear_error(tmp_path, capsys):
    folder = require_shared("parity")
    code = convert.main([str(folder / "reference.ckpt"), str(tmp_path / "out"), "--arch", "gomatch"])

    assert code == 2
    err = capsys.readouterr().err
    assert "unexpected keys" in err and "color_enc" in err
    assert not (tmp_path / "out").exists()


def test_cli_explicit_config(tmp_path):
    folder = require_shared("parity")
    yaml_text = (REPO_ROOT / "configs" / "a2gnn.yaml").read_text()
    custom = tmp_path / "custom.yaml"
    custom.write_text(yaml_text.replace("match_threshold: 0.5", "match_threshold: 0.25"))

    code = convert.main([str(folder / "reference.ckpt"), str(tmp_path / "out"),
                         "--config", str(custom)])

    assert code == 0
    assert orbax_io.restore_params(tmp_path / "out")[1].match_threshold == 0.25


def test_cli_bad_source_names_the_file(tmp_path, capsys):
    source = tmp_path / "not_a_checkpoint.ckpt"
    source.write_bytes(b"hello")

    assert convert.main([str(source), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(source) in err and "not a torch checkpoint" in err


@pytest.mark.parametrize("architecture", sorted(FIXTURES))
def test_packaged_model_configs_are_found(architecture):
    path = convert.model_config_path(architecture)
    assert path == REPO_ROOT / "configs" / f"{architecture}.yaml"
    assert load_model_config(path).use_color_encoder == (architecture == "a2gnn")


def test_load_any_checkpoint_missing_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        convert.load_any_checkpoint(tmp_path / "absent")


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    """A saved parameter checkpoint of a small A2-GNN (zero weights: only shapes matter)."""
    from a2gnn_jax.checkpoints.torch_mapping import param_shapes
    from a2gnn_jax.config import ModelConfig
    config = ModelConfig(feature_dim=16, encoder_blocks=1, classifier_blocks=1)
    params = jax.tree_util.tree_map(np.zeros, param_shapes(config),
                                    is_leaf=lambda x: isinstance(x, tuple))
    return orbax_io.save_params(tmp_path_factory.mktemp("small") / "ckpt", params, config)


@pytest.mark.parametrize("edit,named", [
    ("use_color_encoder=false", "the config does not use (8): color_encoder/"),
    ("layers=[self, cross, self, cross]", "needs that are not stored (12): layer_3/"),
    ("feature_dim=32", "mis-shaped parameters"),
])
def test_model_yaml_that_does_not_fit_the_parameters_is_refused(tmp_path, small_checkpoint,
                                                                 edit, named):
    import shutil
    import yaml
    from a2gnn_jax.config import apply_override
    from a2gnn_jax.checkpoints.torch_mapping import CheckpointMappingError
    copy = tmp_path / "copy"
    shutil.copytree(small_checkpoint, copy)
    model_yaml = copy / orbax_io.MODEL_FILE
    fields = yaml.safe_load(model_yaml.read_text())
    apply_override(fields, edit)
    model_yaml.write_text(yaml.safe_dump(fields))

    with pytest.raises(CheckpointMappingError, match=re.escape(str(model_yaml)) + ".*"
                       + re.escape(named)):
        convert.load_any_checkpoint(copy)
    params, config = convert.load_any_checkpoint(small_checkpoint)   # the original still loads
    assert config.use_color_encoder and "color_encoder" in params


def test_a_torch_checkpoint_with_non_finite_parameters_is_refused(tmp_path, monkeypatch):
    """Read straight from a .ckpt (evaluate, localize), as a restored orbax folder is."""
    path = tmp_path / "broken.ckpt"
    path.write_bytes(b"stand-in")
    params = {"encoder": {"kernel": np.array([[0.5, np.nan], [1.0, 2.0]], np.float32)}}
    monkeypatch.setattr(convert, "read_checkpoint", lambda p: object())
    monkeypatch.setattr(convert, "convert_checkpoint", lambda *args: (None, params, None))
    with pytest.raises(ValueError, match=r"broken\.ckpt.*encoder.kernel.*non-finite"):
        convert.load_any_checkpoint(path)
