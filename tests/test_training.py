"""training: the train step against a numpy Adam, masking of non-finite samples, skipped
steps, learning on a fixed batch, exact resumption after a kill, the work-directory
config check, the params export, and one step on 2 devices == one step on 1 device.

The network is the released A2-GNN configuration throughout; sizes are kept small by the
point counts (one 128 bucket) and batch 2. The train step compiles once per process
(`training.compiled_steps` caches it), so the tests share it.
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
import pytest

from a2gnn_jax import losses, training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data.synthetic import SyntheticConfig
from a2gnn_jax.experiment import DataConfig, ExperimentConfig, SourceConfig, TrainConfig
from a2gnn_jax.model import A2GNN, init_params

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL = ModelConfig()
LR = 1e-3
RPTHRES = 0.01
SCENE = SyntheticConfig(max_keypoints=256, sfm_features=1024)


def tiny_experiment(steps: int, eval_every: int) -> ExperimentConfig:
    """Synthetic data capped at 128 points per side, batch 2, one pad size."""
    data = DataConfig(
        train=(SourceConfig(kind="synthetic", num_samples=8, seed=0, scene=SCENE),),
        val=(SourceConfig(kind="synthetic", num_samples=2, seed=1, scene=SCENE),),
        npts=(32, 128), val_npts=(10, 128), buckets=(128,), val_buckets=(128,), prefetch=1)
    train = TrainConfig(steps=steps, batch_size=2, val_batch_size=2, lr=LR, rpthres=RPTHRES,
                        log_every=1, eval_every=eval_every, pose_threads=1)
    return ExperimentConfig(model=MODEL, data=data, train=train)


@pytest.fixture(scope="module")
def fixed_batch() -> dict:
    """Two training samples of the tiny experiment, padded to 128."""
    config = tiny_experiment(1, 1)
    loader, _ = training.make_loaders(config, 1)
    loader.prefetch = 0
    return next(iter(loader))


@pytest.fixture(scope="module")
def steps_1dev():
    mesh = training.data_mesh(jax.devices()[:1])
    optimizer, train_step, eval_step = training.compiled_steps(MODEL, LR, RPTHRES, mesh)
    return mesh, optimizer, train_step


def fresh_state(optimizer, mesh, seed: int = 0):
    params = init_params(MODEL, jax.random.PRNGKey(seed))
    return training.replicate(training.create_train_state(params, optimizer), mesh)


def leaves(tree):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(jax.device_get(tree))]


# ------------------------------------------------------------------------ the step
def test_step_is_adam_on_the_reference_loss(fixed_batch, steps_1dev):
    """One step == numpy Adam (lr 1e-3, b 0.9 / 0.999, eps 1e-8) on the gradient of the
    mean per-sample loss, the loss recomputed here from the model outputs."""
    mesh, optimizer, train_step = steps_1dev
    chex.assert_shape(fixed_batch["matches_bin"], (2, 129, 129))
    state = fresh_state(optimizer, mesh)
    params = jax.device_get(state.params)
    model = A2GNN(MODEL)

    def mean_loss(p):
        batch = {k: jnp.asarray(fixed_batch[k]) for k in training.DEVICE_KEYS}
        outputs = model.apply({"params": p}, batch)
        loss, pieces = losses.total_loss(outputs, batch, RPTHRES, MODEL.loss_log_eps)
        return loss, pieces["loss"]

    (loss, per_sample), grads = jax.value_and_grad(mean_loss, has_aux=True)(params)
    np.testing.assert_allclose(float(loss), np.mean(np.asarray(per_sample)), rtol=1e-6)
    new_state, metrics = train_step(state, training.shard_batch(fixed_batch, mesh))
    metrics = jax.device_get(metrics)
    np.testing.assert_allclose(metrics["loss"], float(loss), rtol=1e-5)
    assert int(metrics["skipped"]) == 0 and int(metrics["n_usable"]) == 2
    assert int(jax.device_get(new_state.step)) == 1
    checked = 0
    for got, p, g in zip(leaves(new_state.params), leaves(params), leaves(grads)):
        g = g.astype(np.float64)
        m_hat = (0.1 * g) / (1 - 0.9)
        v_hat = (0.001 * g * g) / (1 - 0.999)
        expected = p - LR * m_hat / (np.sqrt(v_hat) + 1e-8)
        # The first Adam step is lr * sign(g): where g is round-off small its sign is
        # arbitrary (jit vs eager), so the exact value is checked where |g| is clear of it.
        clear = np.abs(g) > 1e-4
        np.testing.assert_allclose(got[clear], expected[clear], rtol=1e-5, atol=1e-7)
        assert np.all(np.abs(got - p) <= LR * (1 + 1e-5) + 1e-7)
        checked += int(clear.sum())
    assert checked > 1000


def _with_nan_sample(batch: dict, which: int) -> dict:
    broken = {key: np.array(value) for key, value in batch.items()}
    broken["pts2d"][which] = np.nan
    return broken


def test_nonfinite_sample_is_left_out_and_counted(fixed_batch, steps_1dev):
    mesh, optimizer, train_step = steps_1dev
    state = fresh_state(optimizer, mesh)
    new_state, metrics = train_step(state, training.shard_batch(_with_nan_sample(fixed_batch, 1),
                                                                mesh))
    metrics = jax.device_get(metrics)
    assert int(metrics["n_nonfinite"]) == 1 and int(metrics["n_usable"]) == 1
    assert int(jax.device_get(new_state.nonfinite_samples)) == 1
    assert np.isfinite(metrics["loss"])
    # Whatever happened to the gradient, the parameters stay finite.
    assert all(np.all(np.isfinite(leaf)) for leaf in leaves(new_state.params))
    # The reported loss is the other sample's alone.
    _, alone_metrics = train_step(state, training.shard_batch(
        {k: v[:1].repeat(2, axis=0) for k, v in fixed_batch.items()}, mesh))
    np.testing.assert_allclose(metrics["loss"], float(jax.device_get(alone_metrics["loss"])),
                               rtol=1e-5)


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


# ----------------------------------------------------------------- work directory
def test_workdir_refuses_another_config_but_accepts_more_steps(tmp_path):
    config = tiny_experiment(4, 2)
    training.prepare_workdir(tmp_path, config)
    more_steps = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=9))
    training.prepare_workdir(tmp_path, more_steps)
    saved = (tmp_path / training.CONFIG_FILE).read_text()
    assert "steps: 9" in saved
    other_lr = dataclasses.replace(config, train=dataclasses.replace(config.train, lr=2e-3))
    with pytest.raises(training.ConfigMismatchError, match=r"train\.lr: saved 0\.001, now 0\.002"):
        training.prepare_workdir(tmp_path, other_lr)
    other_model = dataclasses.replace(config, model=dataclasses.replace(MODEL, num_neighbors=12))
    with pytest.raises(training.ConfigMismatchError, match=r"model\.num_neighbors"):
        training.prepare_workdir(tmp_path, other_model)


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
    training.train(tiny_experiment(4, 2), interrupted, progress=False, stop_after=3,
                   devices=jax.devices()[:1])
    assert sorted(int(p.name) for p in (interrupted / "checkpoints").iterdir()
                  if p.name.isdigit()) == [2]
    resumed = training.train(tiny_experiment(6, 2), interrupted, progress=False,
                             devices=jax.devices()[:1])
    reference = training.train(tiny_experiment(6, 2), straight, progress=False,
                               devices=jax.devices()[:1])
    assert resumed.step == reference.step == 6

    def final_params(workdir):
        manager = orbax_io.make_checkpoint_manager(workdir / "checkpoints",
                                                   keep_best_metric="val_loss")
        with manager:
            template = training.create_train_state(init_params(MODEL, jax.random.PRNGKey(0)),
                                                   training.make_optimizer(LR))
            step, state, data_state = orbax_io.restore_latest(manager, template)
        return step, state, data_state

    step_a, state_a, data_a = final_params(interrupted)
    step_b, state_b, data_b = final_params(straight)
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
    assert model_config == MODEL
    assert extra["step"] == reference.best_step
    best_val = min(r["val_loss"] for r in rows_b if "val_loss" in r)
    assert extra["val_loss"] == pytest.approx(best_val)

    # The plotter reads the work directory.
    from a2gnn_jax import plot
    image = plot.plot_curves(interrupted)
    assert image.exists() and image.stat().st_size > 0


# ------------------------------------------------------------- data parallelism
# Plain SGD here: the first Adam step is lr * sign(g), and the gradients of the biases
# that feed an instance norm are exactly zero in theory, round-off in practice, so
# their sign (and an Adam step of +-lr) depends on the summation order. SGD keeps the
# comparison about the data-parallel step itself.
TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import jax, numpy as np, optax
    from a2gnn_jax import training
    from a2gnn_jax.config import ModelConfig
    from a2gnn_jax.model import init_params
    assert len(jax.devices()) == 2, jax.devices()
    batch = dict(np.load(BATCH))
    optimizer = optax.sgd(1e-3)
    step_fn = training.make_train_step(ModelConfig(), optimizer, 0.01)
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = training.data_mesh(devices)
        step = training.compile_train_step(step_fn, mesh)
        state = training.create_train_state(init_params(ModelConfig(), jax.random.PRNGKey(0)),
                                            optimizer)
        sharded = training.shard_batch(batch, mesh)
        assert len(sharded["pts2d"].sharding.device_set) == len(devices)
        new_state, metrics = step(training.replicate(state, mesh), sharded)
        results.append((jax.device_get(new_state.params), jax.device_get(metrics)))
    (p1, m1), (p2, m2) = results
    worst = max(float(np.max(np.abs(a - b))) for a, b in
                zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
    print("MAXDIFF", worst, "LOSS", float(m1["loss"]), float(m2["loss"]))
    assert worst <= 1e-5, worst
    for key in ("loss", "grad_norm", "loss_m", "loss_or"):
        assert abs(float(m1[key]) - float(m2[key])) <= 1e-5 * max(1.0, abs(float(m1[key]))), key
    try:
        training.shard_batch({k: v[:1] for k, v in batch.items()}, training.data_mesh())
    except ValueError as err:
        assert "cannot be split over 2 devices" in str(err), err
    else:
        raise AssertionError("an odd batch was split over 2 devices")
""")


def test_one_step_on_two_devices_equals_one_device(tmp_path, fixed_batch):
    path = tmp_path / "batch.npz"
    np.savez(path, **{key: fixed_batch[key] for key in training.DEVICE_KEYS})
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    script = f"BATCH = {str(path)!r}\n" + TWO_DEVICE_SCRIPT
    result = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO_ROOT,
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "MAXDIFF" in result.stdout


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
    untrained = training.validate(eval_step, init_params(config.model, jax.random.PRNGKey(
        config.train.seed)), list(val_loader), mesh)
    result = training.train(config, tmp_path, progress=False)
    final = [r for r in _rows(tmp_path / "metrics.jsonl") if "val_loss" in r][-1]
    assert result.step == final["step"] == config.train.steps
    assert final["val_loss_m"] < untrained["val_loss_m"]
    assert final["val_cls_precision"] > untrained["val_cls_precision"]
