"""Settings are checked where they are read, and training and start-up fail fast.

* Every bad value of the settings list (a model.yaml's match_threshold 2.0 or missing
  num_neighbors, train.anchor_weight=inf, train.rpthres=-1, data.npts=[5,3],
  data.val_buckets=[], NaN, negatives, pad sizes below the kNN graph's k) is a one-line
  ConfigError naming the file, the key and the value, before anything trains; the shipped
  model.yaml files and configs still load, to the values their files hold.
* Training stops with a TrainingError naming the step when its parameters stop being
  finite (the checkpoint before stays, finite; nothing is exported), and when every step
  was skipped (no checkpoint, no export).
* Distributed start-up: malformed coordinator addresses are refused at parse time, an
  unresolvable host at once, an unanswering coordinator after the timeout; the line on
  stderr names the address waited for.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import pathlib
import re
import socket
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from a2gnn_jax import config as config_lib
from a2gnn_jax import training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ConfigError, ModelConfig, load_model_config, to_dict
from a2gnn_jax.experiment import DataConfig, SourceConfig, TrainConfig, load_experiment
from helpers import tiny_experiment

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
QUICK = REPO_ROOT / "configs" / "synthetic_quick.yaml"
SHIPPED_MODELS = [REPO_ROOT / "weights" / "a2gnn" / "model.yaml",
                  REPO_ROOT / "weights" / "gomatch" / "model.yaml",
                  REPO_ROOT / "configs" / "a2gnn.yaml", REPO_ROOT / "configs" / "gomatch.yaml"]


def assert_one_line(error: BaseException, *parts: str) -> None:
    message = str(error)
    assert "\n" not in message, message
    for part in parts:
        assert part in message, (part, message)


# -------------------------------------------------------------------- settings ranges
@pytest.mark.parametrize("override, named", [
    ("train.anchor_weight=inf", "train.anchor_weight=inf"),
    ("train.anchor_weight=.nan", "train.anchor_weight=nan"),
    ("train.rpthres=-1", "train.rpthres=-1"),
    ("train.rpthres=0", "train.rpthres=0"),
    ("train.lr=-0.001", "train.lr=-0.001"),
    ("train.seed=-1", "train.seed=-1"),
    ("data.npts=[5,3]", "data.npts=[5, 3]"),
    ("data.npts=[0,3]", "data.npts=[0, 3]"),
    ("data.val_npts=[10]", "data.val_npts=[10]"),
    ("data.outlier_rate=[0.5,1.5]", "data.outlier_rate=[0.5, 1.5]"),
    ("data.val_buckets=[]", "data.val_buckets=[]"),
    ("data.buckets=[0,256]", "data.buckets=[0, 256]"),
    ("data.train.0.npts=[5,3]", "data.train.0.npts=[5, 3]"),
    ("data.inls2d_thres=-1", "data.inls2d_thres=-1"),
    ("model.match_threshold=2.0", "model.match_threshold=2.0"),
    ("model.match_threshold=1.0", "model.match_threshold=1.0"),
    ("model.sinkhorn_eps=.nan", "model.sinkhorn_eps=nan"),
    ("model.bin_score_init=.inf", "model.bin_score_init=inf"),
    ("model.num_heads=true", "model.num_heads=True"),
])
def test_a_bad_value_is_named_with_its_file_key_and_value(override, named):
    with pytest.raises(ConfigError) as caught:
        load_experiment(QUICK, [override])
    assert_one_line(caught.value, str(QUICK), named)


@pytest.mark.parametrize("overrides, named", [
    # Pad sizes the kNN graph cannot take k = 9 neighbours among (configs/a2gnn.yaml).
    (["data.npts=[4,8]", "data.buckets=[8]"], "data.buckets=[8]"),
    (["data.val_npts=[4,8]", "data.val_buckets=[8,256]"], "data.val_buckets=[8, 256]"),
    # Samples may hold more points than the largest pad size.
    (["data.val_npts=[10,512]"], "data.val_buckets=[256]"),
    (["data.train.0.npts=[16,512]"], "data.train.0.npts[1]=512"),
    # The pull toward the start overshoots by more than it pulls.
    (["train.lr=0.1", "train.anchor_weight=20"], "train.anchor_weight=20.0"),
])
def test_settings_that_do_not_fit_together_are_named(overrides, named):
    with pytest.raises(ConfigError) as caught:
        load_experiment(QUICK, overrides)
    assert_one_line(caught.value, str(QUICK), named)


def test_the_knn_bound_follows_the_model():
    # GoMatch's graph takes 10 neighbours: a pad size of 9 serves A2-GNN (k = 9) only.
    overrides = ["data.val_npts=[4,256]", "data.val_buckets=[9,256]"]
    assert load_experiment(QUICK, overrides).model.num_neighbors == 9
    with pytest.raises(ConfigError) as caught:
        load_experiment(QUICK, overrides + ["model=gomatch"])
    assert_one_line(caught.value, "data.val_buckets=[9, 256]", "model.num_neighbors=10")


def test_python_configs_are_held_to_the_same_ranges():
    for build, named in ((lambda: TrainConfig(anchor_weight=math.inf), "train.anchor_weight=inf"),
                         (lambda: TrainConfig(rpthres=-1.0), "train.rpthres=-1.0"),
                         (lambda: DataConfig(npts=(5, 3)), "data.npts=[5, 3]"),
                         (lambda: DataConfig(val_buckets=()), "data.val_buckets=[]"),
                         (lambda: SourceConfig(npts=(5, 3)), "source.npts=[5, 3]"),
                         (lambda: ModelConfig(match_threshold=2.0), "model.match_threshold=2.0")):
        with pytest.raises(ConfigError) as caught:
            build()
        assert_one_line(caught.value, named)


def test_every_setting_declares_its_range():
    # Nested settings classes (SyntheticConfig, ColorJitter, RansacSettings) check their own.
    for cls in (ModelConfig, SourceConfig, DataConfig, TrainConfig):
        for field in dataclasses.fields(cls):
            nested = dataclasses.is_dataclass(field.default)
            assert nested or config_lib.SPEC in field.metadata, f"{cls.__name__}.{field.name}"
    # The architecture fields a model YAML must name: all but the execution setting.
    assert set(config_lib.ARCHITECTURE_FIELDS) == \
        {field.name for field in dataclasses.fields(ModelConfig)} - {"compute_dtype"}


# ------------------------------------------------------------------- model YAML files
@pytest.mark.parametrize("path", SHIPPED_MODELS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_model_files_load_to_their_values(path):
    written = yaml.safe_load(path.read_text())
    loaded = to_dict(load_model_config(path))
    assert {key: loaded[key] for key in written} == written
    assert set(loaded) - set(written) <= {"compute_dtype"}


def test_a_model_yaml_without_an_architecture_field_is_refused(tmp_path):
    fields = yaml.safe_load((REPO_ROOT / "weights" / "gomatch" / "model.yaml").read_text())
    assert fields["num_neighbors"] == 10          # GoMatch's k; the default would be 9
    del fields["num_neighbors"]
    path = tmp_path / "model.yaml"
    path.write_text(yaml.safe_dump(fields))
    with pytest.raises(ConfigError) as caught:
        load_model_config(path)
    assert_one_line(caught.value, str(path), "missing", "'num_neighbors'")
    # The execution setting may be left out (configs/a2gnn.yaml has none).
    fields["num_neighbors"] = 10
    del fields["compute_dtype"]
    path.write_text(yaml.safe_dump(fields))
    assert load_model_config(path).compute_dtype == "float32"


def test_a_model_yaml_match_threshold_of_two_is_refused(tmp_path):
    text = (REPO_ROOT / "weights" / "gomatch" / "model.yaml").read_text()
    assert "match_threshold: 0.5\n" in text
    path = tmp_path / "model.yaml"
    path.write_text(text.replace("match_threshold: 0.5\n", "match_threshold: 2.0\n"))
    with pytest.raises(ConfigError) as caught:
        load_model_config(path)
    assert_one_line(caught.value, str(path), "model.match_threshold=2.0")


def test_a_model_section_without_base_names_every_field(tmp_path):
    with pytest.raises(ConfigError) as caught:
        load_experiment(QUICK, ["model={feature_dim: 16}"])
    assert_one_line(caught.value, str(QUICK), "missing", "'num_neighbors'")
    # With a base the section changes only the fields it names.
    config = load_experiment(QUICK, ["model={base: gomatch, feature_dim: 16}"])
    assert (config.model.feature_dim, config.model.num_neighbors) == (16, 10)


# ---------------------------------------------------------------------------- training
STEPS = 3


def _leaves(tree):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(jax.device_get(tree))]


def _run_with_step(monkeypatch, tmp_path, wrap):
    """`training.train` of the tiny experiment (3 steps, a checkpoint after each), its
    compiled train step wrapped by `wrap(real_step)`."""
    real = training.compiled_steps

    def compiled_steps(*args, **kwargs):
        optimizer, train_step, eval_step = real(*args, **kwargs)
        return optimizer, wrap(train_step), eval_step

    monkeypatch.setattr(training.loop, "compiled_steps", compiled_steps)
    config = tiny_experiment(STEPS, 1)
    workdir = tmp_path / "run"
    with pytest.raises(training.TrainingError) as caught:
        training.train(config, workdir, progress=False, devices=jax.devices()[:1])
    return config, workdir, caught.value


def _checkpoint_steps(workdir):
    directory = workdir / training.CHECKPOINT_DIR
    return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit()) \
        if directory.is_dir() else []


def test_nonfinite_parameters_stop_the_run_and_are_never_exported(monkeypatch, tmp_path):
    calls = []

    def wrap(real_step):
        def step(state, batch):
            state, metrics = real_step(state, batch)
            calls.append(1)
            if len(calls) == 2:      # the second step's update leaves NaN parameters
                state = state.replace(params=jax.tree.map(lambda x: x * jnp.nan, state.params))
            return state, metrics
        return step

    config, workdir, error = _run_with_step(monkeypatch, tmp_path, wrap)
    assert_one_line(error, "train step 2", "no longer finite", "checkpoint (step 1)")
    assert len(calls) == 2                         # stopped at once
    assert _checkpoint_steps(workdir) == [1]       # the step-1 checkpoint alone, finite:
    manager = orbax_io.make_checkpoint_manager(workdir / training.CHECKPOINT_DIR,
                                               keep_best_metric="val_loss")
    with manager:
        template = training.create_train_state(
            training.fresh_params(config.model, 0),
            training.make_optimizer(training.OptimizerSettings.of(config.train)))
        tree, _ = orbax_io.restore_step(manager, 1, training.checkpoint_tree(template))
    assert all(np.all(np.isfinite(leaf)) for leaf in _leaves(tree["params"]))
    assert not (workdir / training.PARAMS_DIR).exists()
    rows = [json.loads(line) for line in
            (workdir / training.METRICS_FILE).read_text().splitlines()]
    assert [row["step"] for row in rows] == [1]


def test_a_run_whose_every_step_was_skipped_exports_nothing(monkeypatch, tmp_path):
    def wrap(real_step):
        def step(state, batch):
            # No sample has a finite loss: the real step skips every update.
            return real_step(state, dict(batch, pts2d=batch["pts2d"] * jnp.nan))
        return step

    _, workdir, error = _run_with_step(monkeypatch, tmp_path, wrap)
    assert_one_line(error, "every step so far (1) was skipped",
                    "nothing was checkpointed or exported")
    assert _checkpoint_steps(workdir) == []
    assert not (workdir / training.PARAMS_DIR).exists()


# ------------------------------------------------------------------------- distributed
def _train_script():
    spec = importlib.util.spec_from_file_location("train_script", REPO_ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("address", ["node0", "node0:", ":8476", "node0:0", "node0:65536",
                                     "http://node0:8476", "node 0:8476", "node0:84a6"])
def test_a_malformed_coordinator_is_refused_at_parse_time(address, capsys):
    with pytest.raises(ConfigError) as caught:
        training.parse_coordinator(address)
    assert_one_line(caught.value, f"--coordinator={address!r}")
    with pytest.raises(SystemExit) as exited:
        _train_script().main(["--config", str(QUICK), "--workdir", "unused",
                              "--coordinator", address, "--num-processes", "2",
                              "--process-id", "1"])
    assert exited.value.code == 2
    assert "--coordinator" in capsys.readouterr().err


@pytest.mark.parametrize("address, expected", [
    ("10.0.0.1:8476", ("10.0.0.1", 8476)), ("node-0.cluster:1", ("node-0.cluster", 1)),
    ("[::1]:65535", ("::1", 65535))])
def test_a_coordinator_address_parses(address, expected):
    assert training.parse_coordinator(address) == expected


def test_an_unresolvable_coordinator_fails_at_once():
    start = time.monotonic()
    with pytest.raises(training.DistributedStartError) as caught:
        training.initialize_distributed("no-such-host.invalid:8476", 2, 1, timeout_s=60)
    assert_one_line(caught.value, "no-such-host.invalid:8476", "resolve")
    assert time.monotonic() - start < 30


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_an_unanswering_coordinator_fails_after_the_timeout(capsys):
    address = f"127.0.0.1:{_free_port()}"      # nothing listens there
    start = time.monotonic()
    with pytest.raises(training.DistributedStartError) as caught:
        training.initialize_distributed(address, 2, 1, timeout_s=2)
    waited = time.monotonic() - start
    assert 1.5 <= waited < 15, waited
    assert_one_line(caught.value, address, "2 s")
    assert f"waiting up to 2 s for the coordinator at {address}" in capsys.readouterr().err
    assert not jax.distributed.is_initialized()


def test_a_coordinator_the_others_never_join_ends_after_the_timeout():
    """Process 0 of 2, alone: JAX ends it once the timeout has passed (not after its
    default of 5 minutes); its stderr first names the address it served and waited on."""
    address = f"127.0.0.1:{_free_port()}"
    code = ("from a2gnn_jax import training; "
            f"training.initialize_distributed({address!r}, 2, 0, timeout_s=2)")
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=REPO_ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert done.returncode != 0
    assert time.monotonic() - start < 90
    assert re.search(rf"waiting up to 2 s for the coordinator at {re.escape(address)}",
                     done.stderr.splitlines()[0]), done.stderr[:2000]
