"""training: the train step against a numpy Adam, masking of non-finite samples, skipped
steps, learning on a fixed batch, exact resumption after a kill, the work-directory
config check, the params export, and one step on 2 devices against the loss gradient.

Sized for CI: one tiny network (TINY: 32 features, one encoder and one classifier block;
every branch of the released architecture still on) on 32 points per side, batch 2.
What costs time on a CPU is compiling, so each program compiles once per process: the
train / eval steps through `training.compiled_steps` (shared by the step tests and the
`train` calls of the resumption test), the init through `training.fresh_params`, the
reference gradient in one module fixture (also the reference of the 2-device step).
The released configurations' forward pass and gradients are checked against the
reference in test_parity.py; their train step here is `slow`, as is learning on
configs/synthetic_quick.yaml.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from a2gnn_jax import evaluation, training
from a2gnn_jax.network import losses
from a2gnn_jax.inference import pose as pose_lib
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ConfigError, ModelConfig, load_model_config
from a2gnn_jax.experiment import SourceConfig, TrainConfig, load_experiment
from a2gnn_jax.plot import read_metrics
from a2gnn_jax.network.model import A2GNN
from conftest import subprocess_xla_flags
from helpers import LR, POINTS, RPTHRES, TINY, TINY_FIELDS, leaves, tiny_experiment

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fixed_batch() -> dict:
    """Two training samples of the tiny experiment, padded to 32."""
    config = tiny_experiment(1, 1)
    loader, _ = training.make_loaders(config, 1)
    loader.prefetch = 0
    batch = next(iter(loader))
    chex.assert_shape(batch["matches_bin"], (2, POINTS + 1, POINTS + 1))
    assert batch["matches_bin"][:, :-1, :-1].sum() > 0      # some ground-truth matches
    return batch


@pytest.fixture(scope="module")
def steps_1dev():
    mesh = training.data_mesh(jax.devices()[:1])
    optimizer, train_step, _ = training.compiled_steps(TINY, LR, RPTHRES, mesh)
    return mesh, optimizer, train_step


def reference_gradient(config: ModelConfig, batch: dict, params) -> tuple:
    """(mean loss, (B,) per-sample losses, gradient of the mean), written out here from
    the model and `losses.total_loss` (all samples usable)."""
    model = A2GNN(config)
    device_batch = {key: jnp.asarray(batch[key]) for key in training.DEVICE_KEYS}

    def mean_loss(p):
        outputs = model.apply({"params": p}, device_batch)
        _, pieces = losses.total_loss(outputs, device_batch, RPTHRES, config.loss_log_eps)
        return jnp.mean(pieces["loss"]), pieces["loss"]

    (loss, per_sample), grads = jax.device_get(
        jax.jit(jax.value_and_grad(mean_loss, has_aux=True))(params))
    return float(loss), np.asarray(per_sample), grads


@pytest.fixture(scope="module")
def reference(fixed_batch):
    """Fresh tiny parameters (seed 0) and the reference loss / gradient at them."""
    params = jax.device_get(training.fresh_params(TINY, 0))
    loss, per_sample, grads = reference_gradient(TINY, fixed_batch, params)
    return params, loss, per_sample, grads


def fresh_state(optimizer, mesh, seed: int = 0, config: ModelConfig = TINY):
    params = training.fresh_params(config, seed)
    return training.replicate(training.create_train_state(params, optimizer), mesh)


# ------------------------------------------------------------------------ the step
def assert_step_is_numpy_adam(train_step, mesh, batch, params, loss, grads):
    """One step from `params` == numpy Adam (lr 1e-3, b 0.9 / 0.999, eps 1e-8) on `grads`,
    the reported loss == `loss`."""
    state = training.replicate(training.create_train_state(params, training.make_optimizer(LR)),
                               mesh)
    new_state, metrics = train_step(state, training.shard_batch(batch, mesh))
    metrics = jax.device_get(metrics)
    np.testing.assert_allclose(metrics["loss"], loss, rtol=1e-5)
    assert int(metrics["skipped"]) == 0 and int(metrics["n_usable"]) == 2
    assert int(jax.device_get(new_state.step)) == 1
    checked = total = 0
    for got, p, g in zip(leaves(new_state.params), leaves(params), leaves(grads)):
        g = g.astype(np.float64)
        m_hat = (0.1 * g) / (1 - 0.9)
        v_hat = (0.001 * g * g) / (1 - 0.999)
        expected = p - LR * m_hat / (np.sqrt(v_hat) + 1e-8)
        # The first Adam step is lr * sign(g): where g is round-off small its sign is
        # arbitrary (one compiled program vs another), so the exact value is checked where
        # |g| is clear of it.
        clear = np.abs(g) > 1e-4
        np.testing.assert_allclose(got[clear], expected[clear], rtol=1e-5, atol=1e-7)
        assert np.all(np.abs(got - p) <= LR * (1 + 1e-5) + 1e-7)
        checked += int(clear.sum())
        total += g.size
    assert checked > total / 2, (checked, total)


def test_step_is_adam_on_the_reference_loss(fixed_batch, steps_1dev, reference):
    mesh, _, train_step = steps_1dev
    params, loss, per_sample, grads = reference
    np.testing.assert_allclose(loss, np.mean(per_sample), rtol=1e-6)
    assert_step_is_numpy_adam(train_step, mesh, fixed_batch, params, loss, grads)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["a2gnn", "gomatch"])
def test_released_config_step_is_adam_on_the_reference_loss(fixed_batch, name):
    """The same check on the released networks (about a minute each on 2 cores)."""
    config = load_model_config(REPO_ROOT / "configs" / f"{name}.yaml")
    mesh = training.data_mesh(jax.devices()[:1])
    _, train_step, _ = training.compiled_steps(config, LR, RPTHRES, mesh)
    params = jax.device_get(training.fresh_params(config, 0))
    loss, _, grads = reference_gradient(config, fixed_batch, params)
    assert_step_is_numpy_adam(train_step, mesh, fixed_batch, params, loss, grads)


def _with_nan_sample(batch: dict, which: int) -> dict:
    broken = {key: np.array(value) for key, value in batch.items()}
    broken["pts2d"][which] = np.nan
    return broken


def test_nonfinite_sample_is_left_out_and_counted(fixed_batch, steps_1dev, reference):
    mesh, optimizer, train_step = steps_1dev
    _, _, per_sample, _ = reference
    state = fresh_state(optimizer, mesh)
    new_state, metrics = train_step(state, training.shard_batch(_with_nan_sample(fixed_batch, 1),
                                                                mesh))
    metrics = jax.device_get(metrics)
    assert int(metrics["n_nonfinite"]) == 1 and int(metrics["n_usable"]) == 1
    assert int(jax.device_get(new_state.nonfinite_samples)) == 1
    # The reported loss is the other sample's alone; the parameters stay finite.
    np.testing.assert_allclose(metrics["loss"], per_sample[0], rtol=1e-5)
    assert all(np.all(np.isfinite(leaf)) for leaf in leaves(new_state.params))


def test_step_without_usable_sample_is_skipped(fixed_batch, steps_1dev):
    mesh, optimizer, train_step = steps_1dev
    state = fresh_state(optimizer, mesh)
    broken = _with_nan_sample(_with_nan_sample(fixed_batch, 0), 1)
    new_state, metrics = train_step(state, training.shard_batch(broken, mesh))
    assert int(jax.device_get(metrics["skipped"])) == 1
    assert int(jax.device_get(new_state.skipped_steps)) == 1
    assert int(jax.device_get(new_state.nonfinite_samples)) == 2
    assert int(jax.device_get(new_state.step)) == 1
    for got, before in zip(leaves((new_state.params, new_state.opt_state)),
                           leaves((state.params, state.opt_state))):
        np.testing.assert_array_equal(got, before)


@pytest.fixture(scope="module")
def sgd_steps_by_microbatches():
    """SGD(1.0) train steps (new params = params - gradient), one per chunk count."""
    mesh = training.data_mesh(jax.devices()[:1])
    optimizer = optax.sgd(1.0)
    return mesh, optimizer, {m: training.compile_train_step(
        training.make_train_step(TINY, optimizer, RPTHRES, microbatches=m), mesh) for m in (2,)}


# One chunk is the plain step, which test_step_is_adam_on_the_reference_loss checks
# against the same reference gradient (through Adam).
@pytest.mark.parametrize("microbatches", [2])
def test_microbatched_step_is_the_mean_of_chunk_gradients(fixed_batch, reference,
                                                          sgd_steps_by_microbatches, microbatches):
    """One SGD(1.0) step with the batch in 2 sequential chunks: params move by the
    mean over the chunks of the reference gradient of each chunk's mean loss (written
    out above; each chunk run as a batch of its own, as the step runs it: programs of
    another batch size round differently, and a near-tie of a max or an assignment can
    then tip a gradient entry by 1e-3)."""
    params, loss, _, _ = reference
    mesh, optimizer, steps = sgd_steps_by_microbatches
    chunk_grads = [reference_gradient(TINY, {key: value[c::microbatches]
                                             for key, value in fixed_batch.items()}, params)[2]
                   for c in range(microbatches)]
    grads = jax.tree.map(lambda *g: sum(g) / microbatches, *chunk_grads)
    state = training.replicate(training.create_train_state(params, optimizer), mesh)
    new_state, metrics = steps[microbatches](state, training.shard_batch(fixed_batch, mesh))
    metrics = jax.device_get(metrics)
    np.testing.assert_allclose(metrics["loss"], loss, rtol=1e-5)
    assert int(metrics["n_usable"]) == 2 and int(metrics["skipped"]) == 0
    grad_leaves = leaves(grads)
    scale = max(float(np.max(np.abs(g))) for g in grad_leaves)
    for i, (p, got, g) in enumerate(zip(leaves(params), leaves(new_state.params), grad_leaves)):
        # Half the gradient (one chunk) or the sum of both would be off by its own size.
        np.testing.assert_allclose(p - got, g, rtol=1e-3, atol=1e-4 * scale,
                                   err_msg=f"parameter leaf {i}")


def test_microbatched_step_leaves_out_a_nonfinite_sample(fixed_batch, reference,
                                                         sgd_steps_by_microbatches):
    _, _, per_sample, _ = reference
    mesh, optimizer, steps = sgd_steps_by_microbatches
    state = fresh_state(optimizer, mesh)
    new_state, metrics = steps[2](state, training.shard_batch(_with_nan_sample(fixed_batch, 1),
                                                              mesh))
    metrics = jax.device_get(metrics)
    assert int(metrics["n_nonfinite"]) == 1 and int(metrics["n_usable"]) == 1
    np.testing.assert_allclose(metrics["loss"], per_sample[0], rtol=1e-5)
    assert all(np.all(np.isfinite(leaf)) for leaf in leaves(new_state.params))


def test_microbatches_must_divide_the_batch(fixed_batch):
    config = tiny_experiment(1, 1)
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, microbatches=3))
    with pytest.raises(ConfigError, match="train.microbatches=3 does not divide the 2 samples"):
        training.make_loaders(config, 1)
    step = training.make_train_step(TINY, optax.sgd(1.0), RPTHRES, microbatches=3)
    state = training.create_train_state(jax.device_get(training.fresh_params(TINY, 0)), optax.sgd(1.0))
    with pytest.raises(ValueError, match="does not split into microbatches=3"):
        step(state, {key: fixed_batch[key] for key in training.DEVICE_KEYS})


def test_a_few_dozen_steps_lower_the_loss_on_a_fixed_batch(fixed_batch, steps_1dev):
    mesh, optimizer, train_step = steps_1dev
    state = fresh_state(optimizer, mesh)
    batch = training.shard_batch(fixed_batch, mesh)
    history = []
    for _ in range(30):
        state, metrics = train_step(state, batch)
        history.append(jax.device_get(metrics))
    first, last = history[0], history[-1]
    assert last["loss_m"] < 0.8 * first["loss_m"], (first["loss_m"], last["loss_m"])
    assert last["loss"] < 0.8 * first["loss"]
    assert all(int(m["skipped"]) == 0 for m in history)


# --------------------------------------------------------------- weight averaging
EMA_DECAY = 0.75


@pytest.fixture(scope="module")
def ema_sgd_step():
    """SGD(0.1) train step that keeps a moving average of the parameters."""
    mesh = training.data_mesh(jax.devices()[:1])
    optimizer = optax.sgd(0.1)
    step = training.compile_train_step(
        training.make_train_step(TINY, optimizer, RPTHRES, ema_decay=EMA_DECAY), mesh)
    return mesh, optimizer, step


def test_moving_average_is_the_closed_form_and_skips_with_the_step(fixed_batch, ema_sgd_step):
    """Three steps, then a skipped one: the average is the numpy recursion over the
    parameters after each applied step, from the initial parameters; the skipped step
    leaves it where it was."""
    mesh, optimizer, step = ema_sgd_step
    params = jax.device_get(training.fresh_params(TINY, 0))
    state = training.replicate(training.create_train_state(params, optimizer, ema=True), mesh)
    expected = [np.asarray(leaf, np.float64) for leaf in leaves(params)]
    batch = training.shard_batch(fixed_batch, mesh)
    for _ in range(3):
        state, _ = step(state, batch)
        expected = [EMA_DECAY * e + (1 - EMA_DECAY) * p
                    for e, p in zip(expected, leaves(state.params))]
    moved = False
    for got, want, p in zip(leaves(state.ema_params), expected, leaves(params)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
        moved |= bool(np.any(np.abs(got - p) > 1e-6))
    assert moved                                     # the steps changed the average
    broken = _with_nan_sample(_with_nan_sample(fixed_batch, 0), 1)
    skipped, metrics = step(state, training.shard_batch(broken, mesh))
    assert int(jax.device_get(metrics["skipped"])) == 1
    for got, before in zip(leaves(skipped.ema_params), leaves(state.ema_params)):
        np.testing.assert_array_equal(got, before)


def test_moving_average_needs_its_state():
    step = training.make_train_step(TINY, optax.sgd(0.1), RPTHRES, ema_decay=EMA_DECAY)
    state = training.create_train_state(jax.device_get(training.fresh_params(TINY, 0)),
                                        optax.sgd(0.1))
    with pytest.raises(ValueError, match="without ema_params"):
        step(state, {})
    with pytest.raises(ValueError, match="ema_decay=1.0"):
        training.make_train_step(TINY, optax.sgd(0.1), RPTHRES, ema_decay=1.0)


# ----------------------------------------------------------------- work directory
def test_a_run_with_a_moving_average_validates_and_exports_it(tmp_path, monkeypatch):
    """train() with train.ema_decay: the resumed checkpoint holds the average beside the
    parameters, the logged validation is the average's and the export is the best
    step's average. (The same run validates with COLMAP's LO-RANSAC,
    train.validation_ransac, which must reach every validation PnP call.)"""
    seen = []
    solve = pose_lib.estimate_pose

    def recording(*args, **options):
        seen.append(options)
        return solve(*args, **options)

    monkeypatch.setattr(pose_lib, "estimate_pose", recording)
    lo = pose_lib.RansacSettings.for_method("colmap", 200)
    config = tiny_experiment(4, 2)
    config = dataclasses.replace(config, train=dataclasses.replace(
        config.train, ema_decay=EMA_DECAY, validation_ransac=lo))
    one_device = jax.devices()[:1]
    result = training.train(config, tmp_path, progress=False, devices=one_device)
    assert len(seen) == 4          # two validations of the two samples
    assert all(options == lo.options() for options in seen)
    manager = orbax_io.make_checkpoint_manager(tmp_path / "checkpoints",
                                               keep_best_metric="val_loss")
    with manager:
        template = training.create_train_state(training.fresh_params(TINY, 0),
                                               training.make_optimizer(LR), ema=True)
        best_tree, _ = orbax_io.restore_step(manager, result.best_step,
                                             training.checkpoint_tree(template))
        best_state = training.TrainState(**best_tree)
    exported, _, _ = orbax_io.restore_params(tmp_path / "params")
    differs = False
    for got, ema, raw in zip(leaves(exported), leaves(best_state.ema_params),
                             leaves(best_state.params)):
        np.testing.assert_array_equal(got, ema)
        differs |= not np.array_equal(ema, raw)
    assert differs
    # The best step's logged validation loss is that of the average.
    _, eval_step = training.compiled_steps(TINY, LR, RPTHRES, training.data_mesh(one_device),
                                           1, EMA_DECAY)[1:]
    _, val_loader = training.make_loaders(config, 1)
    scores = training.validate(eval_step, best_state.ema_params, list(val_loader),
                               training.data_mesh(one_device), 1)
    logged = {r["step"]: r for r in _rows(tmp_path / "metrics.jsonl")}[result.best_step]
    assert logged["val_loss"] == pytest.approx(scores["val_loss"], rel=1e-5)


def test_workdir_refuses_another_config_but_accepts_more_steps(tmp_path):
    config = tiny_experiment(4, 2)
    training.prepare_workdir(tmp_path, config)
    (tmp_path / training.CHECKPOINT_DIR / "2").mkdir(parents=True)   # a checkpointed run
    more_steps = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=9))
    training.prepare_workdir(tmp_path, more_steps)
    saved = (tmp_path / training.CONFIG_FILE).read_text()
    assert "steps: 9" in saved
    other_lr = dataclasses.replace(config, train=dataclasses.replace(config.train, lr=2e-3))
    with pytest.raises(training.ConfigMismatchError, match=r"train\.lr: saved 0\.001, now 0\.002"):
        training.prepare_workdir(tmp_path, other_lr)
    other_model = dataclasses.replace(config, model=dataclasses.replace(TINY, num_neighbors=12))
    with pytest.raises(training.ConfigMismatchError, match=r"model\.num_neighbors"):
        training.prepare_workdir(tmp_path, other_model)


def test_a_start_that_failed_before_its_first_checkpoint_leaves_the_workdir_fresh(tmp_path):
    missing = str(tmp_path / "missing")
    config = tiny_experiment(4, 2)
    failing = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                    init_from=missing))
    with pytest.raises(FileNotFoundError, match="missing"):
        training.train(failing, tmp_path / "run", progress=False)
    training.append_metrics(tmp_path / "run" / training.METRICS_FILE, {"step": 1, "loss": 2.0})

    training.prepare_workdir(tmp_path / "run", config)      # the corrected start is accepted

    assert load_experiment(tmp_path / "run" / training.CONFIG_FILE) == config
    assert (tmp_path / "run" / "metrics.jsonl.stale").read_text() == '{"step": 1, "loss": 2.0}\n'
    assert not (tmp_path / "run" / training.METRICS_FILE).exists()


def test_resume_trims_a_partial_last_metrics_line(tmp_path):
    config = tiny_experiment(4, 2)
    training.prepare_workdir(tmp_path, config)
    (tmp_path / training.CHECKPOINT_DIR / "2").mkdir(parents=True)
    path = tmp_path / training.METRICS_FILE
    for step in (1, 2):
        training.append_metrics(path, {"step": step, "loss": float("nan")})
    whole = path.read_bytes()
    path.write_bytes(whole + b'{"step": 3, "lo')        # killed during the third append

    training.prepare_workdir(tmp_path, config)

    assert path.read_bytes() == whole
    assert [row["step"] for row in read_metrics(path)] == [1, 2]
    # A corrupt complete line is refused at the start, naming the file and line.
    path.write_bytes(b'{"step": 1}\n{"step": 2,,}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2: not a JSON object"):
        training.prepare_workdir(tmp_path, config)


def test_config_differences_lists_every_changed_key():
    saved = {"a": {"b": 1, "c": [1, 2]}, "train": {"steps": 3}}
    now = {"a": {"b": 2, "c": [1, 2], "d": 0}, "train": {"steps": 5}}
    assert training.config_differences(saved, now) == [
        "a.b: saved 1, now 2", "a.d: saved '<absent>', now 0"]


# -------------------------------------------------------------------- resumption
def _rows(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_resume_after_kill_equals_uninterrupted_run(tmp_path):
    """Killed after step 3 (checkpoint at 2), rerun with train.steps raised to 6: the
    parameters equal those of an uninterrupted 6-step run exactly."""
    interrupted, straight = tmp_path / "interrupted", tmp_path / "straight"
    one_device = jax.devices()[:1]
    training.train(tiny_experiment(4, 2), interrupted, progress=False, stop_after=3,
                   devices=one_device)
    assert sorted(int(p.name) for p in (interrupted / "checkpoints").iterdir()
                  if p.name.isdigit()) == [2]
    resumed = training.train(tiny_experiment(6, 2), interrupted, progress=False,
                             devices=one_device)
    reference = training.train(tiny_experiment(6, 2), straight, progress=False,
                               devices=one_device)
    assert resumed.step == reference.step == 6

    def final_state(workdir):
        manager = orbax_io.make_checkpoint_manager(workdir / "checkpoints",
                                                   keep_best_metric="val_loss")
        with manager:
            template = training.create_train_state(training.fresh_params(TINY, 0),
                                                   training.make_optimizer(LR))
            return orbax_io.restore_latest(manager, training.checkpoint_tree(template))

    step_a, state_a, data_a = final_state(interrupted)
    step_b, state_b, data_b = final_state(straight)
    assert step_a == step_b == 6
    assert data_a == data_b
    for a, b in zip(leaves(state_a), leaves(state_b)):
        np.testing.assert_array_equal(a, b)

    # metrics.jsonl: the resumed run appended (step 3 twice), with the same numbers.
    rows_a, rows_b = _rows(interrupted / "metrics.jsonl"), _rows(straight / "metrics.jsonl")
    assert [r["step"] for r in rows_a] == [1, 2, 3, 3, 4, 5, 6]
    assert [r["step"] for r in rows_b] == [1, 2, 3, 4, 5, 6]
    by_step_a = {r["step"]: r for r in rows_a}
    for row in rows_b:
        assert by_step_a[row["step"]]["loss"] == row["loss"]
    assert "val_auc_5px" in rows_b[-1] and "val_R_err_q50" in rows_b[-1]

    # The exported params are the best checkpoint's, loadable as a params checkpoint.
    params, model_config, extra = orbax_io.restore_params(straight / "params")
    assert model_config == TINY
    assert extra["step"] == reference.best_step
    best_val = min(r["val_loss"] for r in rows_b if "val_loss" in r)
    assert extra["val_loss"] == pytest.approx(best_val)

    # The plotter reads the work directory.
    from a2gnn_jax import plot
    image = plot.plot_curves(interrupted)
    assert image.exists() and image.stat().st_size > 0
    compared = plot.main([str(interrupted), str(straight), "--out", str(tmp_path / "cmp.png")])
    assert compared == 0 and (tmp_path / "cmp.png").stat().st_size > 0
    assert plot.main([str(interrupted), str(straight)]) == 2     # several runs need --out


# ------------------------------------------------------------- data parallelism
# One plain SGD step (lr 1, so the update is the gradient itself) on 2 devices against
# the reference gradient of the mean loss over the global batch (the fixture above, one
# device). SGD, not Adam: the first Adam step is lr * sign(g), and the gradients of the
# biases that feed an instance norm are zero in theory, round-off in practice, so their
# sign depends on the summation order.
TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import jax, numpy as np, optax
    from a2gnn_jax import training
    from a2gnn_jax.config import ModelConfig
    from a2gnn_jax.network import geometry
    from a2gnn_jax.network.model import init_params
    assert len(jax.devices()) == 2, jax.devices()
    config = ModelConfig(**MODEL_FIELDS)
    arrays = np.load(INPUTS)
    batch = {key: arrays["batch_" + key] for key in training.DEVICE_KEYS}
    treedef = jax.tree.structure(jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0))))
    params = jax.tree.unflatten(treedef, [arrays[f"param_{i}"] for i in range(treedef.num_leaves)])
    optimizer = optax.sgd(1.0)
    mesh = training.data_mesh()
    step = training.compile_train_step(training.make_train_step(config, optimizer, RPTHRES), mesh)
    sharded = training.shard_batch(batch, mesh)
    assert len(sharded["pts2d"].sharding.device_set) == 2
    state = training.replicate(training.create_train_state(params, optimizer), mesh)
    new_state, metrics = step(state, sharded)
    new_params = jax.tree.leaves(jax.device_get(new_state.params))
    np.savez(OUTPUTS, **{f"param_{i}": leaf for i, leaf in enumerate(new_params)},
             **{f"metric_{key}": value for key, value in jax.device_get(metrics).items()})
    try:
        training.shard_batch({k: v[:1] for k, v in batch.items()}, mesh)
    except ValueError as err:
        assert "cannot be split over 2 devices" in str(err), err
    else:
        raise AssertionError("an odd batch was split over 2 devices")
    print("TWO DEVICES DONE")
""")


def test_one_step_on_two_devices_is_the_global_batch_gradient(tmp_path, fixed_batch, reference):
    """Each of the two devices runs one sample: the step is the mean of the two
    one-sample gradients, each written out on one device in the shape a device runs
    (batch 1). The batch-2 gradient of one program is the same mean only up to the
    round-off of another compiled program: measured up to 1.4e-3 of the largest entry on
    a Zen 4 host (2e-5 on earlier ones), so the per-device programs are the reference."""
    params, loss, _, _ = reference
    per_sample = [reference_gradient(TINY, {key: value[b:b + 1] for key, value in fixed_batch.items()},
                                     params)[2] for b in range(2)]
    grads = jax.tree.map(lambda a, b: (a + b) / 2, *per_sample)
    inputs, outputs = tmp_path / "inputs.npz", tmp_path / "outputs.npz"
    np.savez(inputs, **{f"batch_{key}": fixed_batch[key] for key in training.DEVICE_KEYS},
             **{f"param_{i}": leaf for i, leaf in enumerate(leaves(params))})
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=subprocess_xla_flags("--xla_force_host_platform_device_count=2"))
    script = (f"MODEL_FIELDS = {TINY_FIELDS!r}\nRPTHRES = {RPTHRES!r}\n"
              f"INPUTS = {str(inputs)!r}\nOUTPUTS = {str(outputs)!r}\n" + TWO_DEVICE_SCRIPT)
    result = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO_ROOT,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "TWO DEVICES DONE" in result.stdout
    got = dict(np.load(outputs))
    np.testing.assert_allclose(got["metric_loss"], loss, rtol=1e-5)
    grad_leaves = leaves(grads)
    grad_norm = np.sqrt(sum(np.sum(g.astype(np.float64) ** 2) for g in grad_leaves))
    np.testing.assert_allclose(got["metric_grad_norm"], grad_norm, rtol=1e-5)
    assert int(got["metric_n_usable"]) == 2 and int(got["metric_skipped"]) == 0
    scale = max(float(np.max(np.abs(g))) for g in grad_leaves)
    for i, (p, g) in enumerate(zip(leaves(params), grad_leaves)):
        # p - new = g up to float32 round-off; a gradient of half the batch, or a sum
        # instead of the mean, would be off by its own size.
        np.testing.assert_allclose(p - got[f"param_{i}"], g, rtol=1e-4, atol=1e-5 * scale,
                                   err_msg=f"parameter leaf {i}")


def test_validation_scene_names_pool_entries_that_share_a_name():
    """Entries named alike pool into one scene; unnamed repeats of a dataset stay apart."""
    entries = (SourceConfig(kind="released", root="a", dataset="castle"),
               SourceConfig(kind="released", root="a", dataset="castle", retrieval_rank=2,
                            name="castle"),
               SourceConfig(kind="released", root="b", dataset="museum"),
               SourceConfig(kind="released", root="b", dataset="museum"))

    class Located:
        def locate(self, index):
            return index // 10, index % 10

    scene_of = training.validation_scene_names(Located(), entries)
    assert [scene_of(10 * entry) for entry in range(4)] == [
        "castle", "castle", "museum2", "museum3"]
    rank_of = training.validation_ranks(Located(), entries)
    assert [rank_of(10 * entry + 3) for entry in range(4)] == [1, 2, 1, 1]


def test_validation_reports_each_scene_and_their_mean():
    """Two validation entries; a stand-in eval step accepts the ground-truth pairs of the
    first entry's samples and nothing of the second's: a positive AUC@5 and exactly 0, and
    (two queries each) both the scene mean and the pooled AUC half the first's."""
    base = tiny_experiment(1, 1)
    second = dataclasses.replace(base.data.val[0], seed=2)
    config = dataclasses.replace(base, data=dataclasses.replace(
        base.data, val=(base.data.val[0], second)))
    _, val_loader = training.make_loaders(config, 1)
    scene_of = training.validation_scene_names(val_loader.source, config.data.val)
    assert [scene_of(index) for index in range(4)] == ["synthetic0"] * 2 + ["synthetic1"] * 2

    batches = list(val_loader)
    in_order = iter(batches)      # the device batch carries no index: validate goes in order

    def ground_truth_step(params, batch):
        host = next(in_order)
        matches = np.asarray(host["matches_bin"])[:, :-1, :-1]
        has_pair = matches.any(axis=2)
        first_entry = np.array([scene_of(int(i)) == "synthetic0" for i in host["index"]])
        count = len(matches)
        zeros = np.zeros(count, np.float32)
        return dict(loss=zeros, loss_m=zeros, loss_or=zeros, cls_precision=zeros,
                    cls_recall=zeros, finite=np.ones(count, bool),
                    accepted=has_pair & first_entry[:, None],
                    pair_i3d=np.broadcast_to(np.arange(matches.shape[1]), has_pair.shape),
                    pair_i2d=matches.argmax(axis=2))

    row = training.validate(ground_truth_step, None, batches, training.data_mesh(),
                            pose_threads=1, scene_of=scene_of)
    assert row["val_auc_5px_synthetic0"] > 10.0 and row["val_auc_5px_synthetic1"] == 0.0
    assert row["val_scene_mean_auc_5px"] == pytest.approx(row["val_auc_5px_synthetic0"] / 2)
    assert row["val_auc_5px"] == pytest.approx(row["val_auc_5px_synthetic0"] / 2)
    assert row["val_n_queries"] == 4
    assert "val_protocol_scene_mean_auc_5px" not in row     # every entry at rank 1
    # Every accepted pair is a ground-truth pair; the second scene accepts none.
    assert row["val_match_precision"] == 1.0
    assert row["val_match_precision_synthetic0"] == 1.0
    assert row["val_match_precision_synthetic1"] == 0.0

    # The second entry's samples as rank-2 pairs: the protocol figures score the first
    # entry's samples alone (the second scene has none: 0).
    in_order = iter(batches)
    ranked = training.validate(ground_truth_step, None, batches, training.data_mesh(),
                               pose_threads=1, scene_of=scene_of,
                               rank_of=lambda index: 1 if scene_of(index) == "synthetic0" else 2)
    assert ranked["val_protocol_auc_5px_synthetic0"] == row["val_auc_5px_synthetic0"]
    assert ranked["val_protocol_auc_5px_synthetic1"] == 0.0
    assert ranked["val_protocol_scene_mean_auc_5px"] == pytest.approx(
        row["val_scene_mean_auc_5px"])


def test_validation_takes_the_matchers_cells_and_the_plain_pass_losses():
    """A stand-in eval step that accepts nothing, and a stand-in matcher (validation's
    test-time passes) whose cells are the ground-truth pairs: the poses come from the
    matcher's cells (every accepted match right), the losses from the eval step."""
    config = tiny_experiment(1, 1)
    _, val_loader = training.make_loaders(config, 1)
    batches = list(val_loader)

    def step(params, batch):
        matches = np.asarray(batch["matches_bin"])[:, :-1, :-1]
        count = len(matches)
        loss = np.ones(count, np.float32)
        return dict(loss=loss, loss_m=loss, loss_or=loss, cls_precision=loss,
                    cls_recall=loss, finite=np.ones(count, bool),
                    accepted=np.zeros(matches.shape[:2], bool),
                    pair_i3d=np.broadcast_to(np.arange(matches.shape[1]), matches.shape[:2]),
                    pair_i2d=matches.argmax(axis=2))

    def ground_truth_cells(params, batch):
        return np.asarray(batch["matches_bin"])[:, :-1, :-1].astype(bool)

    plain = training.validate(step, None, batches, training.data_mesh(), pose_threads=1)
    passes = training.validate(step, None, batches, training.data_mesh(), pose_threads=1,
                               matcher=ground_truth_cells)
    assert plain["val_auc_5px"] == 0.0 and passes["val_auc_5px"] > 10.0
    assert passes["val_match_precision"] == 1.0
    assert plain["val_loss"] == passes["val_loss"] == pytest.approx(1.0)


@pytest.mark.parametrize("rolls, prune", [((), 0), ((10.0,), 10)])
def test_validation_matcher_is_evaluate_pys_matcher(rolls, prune):
    """train.validation_query_rolls / validation_prune_query give the cells of
    evaluate.py's NetworkMatcher with the same --query-rolls / --prune-query (tested
    against closed forms and numpy in test_matcher_rolls.py and test_pruning.py)."""
    config = tiny_experiment(1, 1)
    _, val_loader = training.make_loaders(config, 1)
    batch = next(iter(val_loader))
    params = training.fresh_params(TINY, 0)
    matcher = training.validation_matcher(TINY, rolls, prune)
    if not rolls and not prune:
        assert matcher is None
        return
    expected, _ = evaluation.NetworkMatcher(params, TINY, "x", query_rolls_deg=rolls,
                                            prune_query=prune).match(batch)
    cells = matcher(params, batch)
    valid = np.asarray(batch["sample_valid"], bool)
    np.testing.assert_array_equal(cells[valid], expected[valid])


# ------------------------------------------------------------------ learning (slow)
@pytest.mark.slow
def test_synthetic_quick_lowers_val_loss_and_raises_precision(tmp_path):
    """A few hundred steps of configs/synthetic_quick.yaml (about 10 minutes on 2 cores)."""
    from a2gnn_jax.experiment import load_experiment
    config = load_experiment(REPO_ROOT / "configs/synthetic_quick.yaml")
    mesh = training.data_mesh()
    _, _, eval_step = training.compiled_steps(config.model, config.train.lr,
                                              config.train.rpthres, mesh)
    _, val_loader = training.make_loaders(config, mesh.size)
    untrained = training.validate(eval_step, training.fresh_params(config.model,
                                                                   config.train.seed),
                                  list(val_loader), mesh)
    result = training.train(config, tmp_path, progress=False)
    final = [r for r in _rows(tmp_path / "metrics.jsonl") if "val_loss" in r][-1]
    assert result.step == final["step"] == config.train.steps
    assert final["val_loss_m"] < untrained["val_loss_m"]
    assert final["val_cls_precision"] > untrained["val_cls_precision"]


# ------------------------------------------------------------ optimizer settings
def numpy_schedule(step: int, lr: float, warmup: int, decay: int, final: float,
                   cosine: bool) -> float:
    if step < warmup:
        return lr * step / warmup
    if not cosine:
        return lr
    if step >= decay:
        return lr * final
    progress = (step - warmup) / (decay - warmup)
    return lr * final + (lr - lr * final) * 0.5 * (1 + np.cos(np.pi * progress))


@pytest.mark.parametrize("schedule, warmup", [("warmup_cosine", 10), ("warmup_cosine", 0),
                                              ("constant", 10), ("constant", 0)])
def test_learning_rate_schedule_is_the_closed_form(schedule, warmup):
    settings = training.OptimizerSettings(lr=2e-3, lr_schedule=schedule, warmup_steps=warmup,
                                          decay_steps=110, final_lr_fraction=0.05)
    rate = training.learning_rate_schedule(settings)
    for step in (0, 1, 5, 9, 10, 11, 60, 109, 110, 500):
        want = numpy_schedule(step, 2e-3, warmup, 110, 0.05, schedule == "warmup_cosine")
        np.testing.assert_allclose(float(rate(step)), want, rtol=1e-5, atol=1e-12)


def test_clipped_scheduled_adam_is_numpy_adam_on_clipped_gradients():
    """Three updates of a two-leaf tree: global-norm clipping at 1.0 (the first gradient
    is 10x over it), Adam on the linear warm-up, against numpy."""
    settings = training.OptimizerSettings(lr=1e-2, warmup_steps=4, clip_grad_norm=1.0)
    optimizer = training.make_optimizer(settings)
    params = {"a": np.array([1.0, -2.0, 0.5], np.float32), "b": np.array([[0.3]], np.float32)}
    grads = [{"a": np.array([6.0, -8.0, 0.0]), "b": np.array([[0.0]])},
             {"a": np.array([0.1, 0.2, -0.1]), "b": np.array([[0.05]])},
             {"a": np.array([-0.3, 0.0, 0.4]), "b": np.array([[-2.0]])}]
    state = optimizer.init(params)
    got = params
    m = {k: np.zeros_like(v, np.float64) for k, v in params.items()}
    v = {k: np.zeros_like(x, np.float64) for k, x in params.items()}
    want = {k: x.astype(np.float64) for k, x in params.items()}
    for t, g in enumerate(grads, start=1):
        updates, state = optimizer.update(jax.tree.map(jnp.float32, g), state, got)
        got = optax.apply_updates(got, updates)
        norm = np.sqrt(sum(np.sum(x ** 2) for x in g.values()))
        scale = min(1.0, 1.0 / norm)
        lr = 1e-2 * min((t - 1) / 4, 1.0)
        for k in want:
            gk = g[k] * scale
            m[k] = 0.9 * m[k] + 0.1 * gk
            v[k] = 0.999 * v[k] + 0.001 * gk * gk
            m_hat, v_hat = m[k] / (1 - 0.9 ** t), v[k] / (1 - 0.999 ** t)
            want[k] = want[k] - lr * m_hat / (np.sqrt(v_hat) + 1e-8)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), want[k], rtol=1e-5, atol=1e-7)


def test_clipped_scheduled_sgd_is_the_closed_form():
    """SGD: each update is -lr(t) x the clipped gradient (numpy), on the warm-up."""
    settings = training.OptimizerSettings(optimizer="sgd", lr=1e-2, warmup_steps=4,
                                          clip_grad_norm=1.0)
    optimizer = training.make_optimizer(settings)
    params = {"a": np.array([1.0, -2.0, 0.5], np.float32)}
    grads = [np.array([6.0, -8.0, 0.0]), np.array([0.1, 0.2, -0.1]), np.array([-0.3, 0.0, 0.4])]
    state, got, want = optimizer.init(params), params, params["a"].astype(np.float64)
    for t, g in enumerate(grads, start=1):
        updates, state = optimizer.update({"a": jnp.float32(g)}, state, got)
        got = optax.apply_updates(got, updates)
        want = want - 1e-2 * min((t - 1) / 4, 1.0) * g * min(1.0, 1.0 / np.linalg.norm(g))
    np.testing.assert_allclose(np.asarray(got["a"]), want, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
@pytest.mark.parametrize("anchor_weight", [0.5, 20.0])
def test_pull_toward_start_is_the_closed_form(optimizer, anchor_weight):
    """Three clipped, warmed-up steps with the pull toward the starting weights: each
    update is -lr(t) * (Adam's direction, or the gradient, + weight * (w - w_start)),
    AdamW's decoupled form with the start in place of zero (numpy)."""
    settings = training.OptimizerSettings(optimizer=optimizer, lr=1e-2, warmup_steps=2,
                                          clip_grad_norm=1.0, anchor_weight=anchor_weight)
    tx = training.make_optimizer(settings)
    start = np.array([1.0, -2.0, 0.5])
    grads = [np.array([6.0, -8.0, 0.0]), np.array([0.1, 0.2, -0.1]), np.array([-0.3, 0.0, 0.4])]
    state, got = tx.init({"a": jnp.float32(start)}), {"a": jnp.float32(start)}
    want, m, v = start.copy(), np.zeros(3), np.zeros(3)
    for t, g in enumerate(grads, start=1):
        updates, state = tx.update({"a": jnp.float32(g)}, state, got)
        got = optax.apply_updates(got, updates)
        g = g * min(1.0, 1.0 / np.linalg.norm(g))
        if optimizer == "adam":
            m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
            direction = (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
        else:
            direction = g
        lr = 1e-2 * min((t - 1) / 2, 1.0)
        want = want - lr * (direction + anchor_weight * (want - start))
    np.testing.assert_allclose(np.asarray(got["a"]), want, rtol=1e-5, atol=1e-7)
    # A first step without a gradient (Adam's direction 0) at the full rate: the pull
    # alone shrinks the distance to the start by the factor 1 - lr * weight.
    tx = training.make_optimizer(dataclasses.replace(settings, warmup_steps=0))
    moved = {"a": jnp.float32(start + 1.0)}
    updates, _ = tx.update({"a": jnp.zeros(3)}, tx.init({"a": jnp.float32(start)}), moved)
    np.testing.assert_allclose(np.asarray(optax.apply_updates(moved, updates)["a"]) - start,
                               1.0 - 1e-2 * anchor_weight, rtol=1e-5)


def test_a_resumed_run_keeps_pulling_toward_its_first_start(tmp_path):
    """The start lives in the checkpointed optimizer state: after a kill and a resume the
    anchor is still the run's initial weights (not the resumed ones), and the resumed
    run ends where an uninterrupted one does."""
    def anchored(steps):
        config = tiny_experiment(steps, 2)
        return dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                     anchor_weight=5.0))
    one_device = jax.devices()[:1]
    interrupted, straight = tmp_path / "interrupted", tmp_path / "straight"
    training.train(anchored(4), interrupted, progress=False, stop_after=3, devices=one_device)
    training.train(anchored(4), interrupted, progress=False, devices=one_device)
    training.train(anchored(4), straight, progress=False, devices=one_device)
    config = anchored(4)
    start = training.initial_params(config)
    optimizer = training.make_optimizer(training.OptimizerSettings.of(config.train))

    def final_state(workdir):
        manager = orbax_io.make_checkpoint_manager(workdir / "checkpoints",
                                                   keep_best_metric="val_loss")
        with manager:
            template = training.create_train_state(start, optimizer)
            return orbax_io.restore_latest(manager, training.checkpoint_tree(template))

    (step_a, state_a, _), (step_b, state_b, _) = final_state(interrupted), final_state(straight)
    assert step_a == step_b == 4
    anchors = [leaf for leaf in jax.tree.leaves(state_a["opt_state"],
                                                 is_leaf=lambda x: isinstance(x, training.StartAnchorState))
               if isinstance(leaf, training.StartAnchorState)]
    assert len(anchors) == 1
    for kept, first in zip(leaves(anchors[0].start_params), leaves(start)):
        np.testing.assert_array_equal(kept, first)
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(state_a["params"]), leaves(start)))
    for a, b in zip(leaves(state_a), leaves(state_b)):
        np.testing.assert_array_equal(a, b)


def test_plain_settings_are_the_reference_adam():
    """No schedule, no clipping: the optimizer is optax.adam(lr) itself (same state tree
    as checkpoints written before the settings existed)."""
    params = {"w": jnp.ones((3,))}
    plain = training.make_optimizer(training.OptimizerSettings(lr=LR))
    assert jax.tree.structure(plain.init(params)) == \
        jax.tree.structure(optax.adam(LR).init(params))


@pytest.mark.parametrize("fields, message", [
    (dict(lr_schedule="linear"), "lr_schedule"),
    (dict(lr_schedule="warmup_cosine", warmup_steps=10, decay_steps=10), "decay_steps"),
    (dict(final_lr_fraction=1.5), "final_lr_fraction"),
    (dict(clip_grad_norm=-1.0), "clip_grad_norm"),
    (dict(warmup_steps=-1), "warmup_steps"),
    (dict(optimizer="lamb"), "optimizer"),
    (dict(ema_decay=1.0), "ema_decay"),
    (dict(ema_decay=-0.1), "ema_decay"),
    (dict(anchor_weight=-1.0), "anchor_weight"),
    (dict(validation_query_rolls=(12.0, 12.0)), "validation_query_rolls"),
    (dict(validation_query_rolls=(float("nan"),)), "validation_query_rolls"),
    (dict(validation_prune_query=4), "validation_prune_query"),
])
def test_optimizer_fields_are_checked(fields, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**fields)
