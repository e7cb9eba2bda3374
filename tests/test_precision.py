"""Mixed precision (`model.compute_dtype`): bfloat16 matmul inputs on float32 parameters
with float32 accumulation; an execution setting, so checkpoints cross precisions."""
import dataclasses

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from a2gnn_jax import evaluation
from a2gnn_jax.network import layers
from a2gnn_jax.network import model as model_lib
from a2gnn_jax import training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ConfigError, ModelConfig
from a2gnn_jax.experiment import ExperimentConfig, TrainConfig
from helpers import CONFIGS, M_MAX, N_MAX, SIZES, make_sample, pad_batch, random_params


def rounded_to_bfloat16(x: np.ndarray) -> np.ndarray:
    return np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float64)


@pytest.mark.parametrize("shape", [(3, 7, 64), (200, 128)])
def test_dense_in_bfloat16_vs_numpy(shape):
    """bfloat16 inputs, float32 accumulation: numpy on the bfloat16-rounded inputs in
    float64; float32 is the plain product."""
    rng = np.random.default_rng(shape[-1])
    x = rng.normal(size=shape).astype(np.float32)
    w = rng.normal(size=(shape[-1], 5)).astype(np.float32)
    ours = layers.dense(jnp.asarray(x), jnp.asarray(w), jnp.bfloat16)
    assert ours.dtype == jnp.float32
    expected = rounded_to_bfloat16(x) @ rounded_to_bfloat16(w)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=1e-5, atol=1e-4)
    exact = x.astype(np.float64) @ w.astype(np.float64)
    assert np.max(np.abs(np.asarray(ours) - exact)) > 1e-3      # the inputs were rounded
    np.testing.assert_array_equal(np.asarray(layers.dense(jnp.asarray(x), jnp.asarray(w))),
                                  np.asarray(jnp.asarray(x) @ jnp.asarray(w)))


def test_compute_dtype_is_checked_and_not_architecture():
    with pytest.raises(ConfigError, match=r"model.compute_dtype='float16'"):
        ModelConfig(compute_dtype="float16")
    bf16 = ModelConfig(compute_dtype="bfloat16")
    assert bf16 != ModelConfig() and bf16.architecture() == ModelConfig()
    assert dataclasses.replace(bf16, feature_dim=64).architecture() != ModelConfig()


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def both_precisions(request):
    """(config, params, batch, float32 outputs, bfloat16 outputs, both gradients)."""
    config = CONFIGS[request.param]
    params = random_params(config)
    rng = np.random.default_rng(4)
    batch = pad_batch([make_sample(rng, *size) for size in SIZES], M_MAX, N_MAX, filler=True)
    weights = rng.normal(size=(len(SIZES) + 1, N_MAX, config.feature_dim)).astype(np.float32)
    runs = {}
    for dtype in ("float32", "bfloat16"):
        net = model_lib.A2GNN(dataclasses.replace(config, compute_dtype=dtype))

        def loss(p):
            out = net.apply({"params": p}, batch)
            return jnp.sum(out["desc3d"] * weights) + jnp.sum(out["pair_logits"]), out
        (_, outputs), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
        runs[dtype] = jax.device_get((outputs, grads))
    return config, batch, runs


def cosine(a, b) -> float:
    a, b = np.ravel(a).astype(np.float64), np.ravel(b).astype(np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_bfloat16_forward_close_to_float32(both_precisions):
    config, batch, runs = both_precisions
    (f32, _), (bf16, _) = runs["float32"], runs["bfloat16"]
    for key, value in bf16.items():
        assert value.dtype == f32[key].dtype, key           # float32 outputs stay float32
    for side in ("2d", "3d"):
        mask = batch[f"mask{side}"]
        per_point = np.sum(f32[f"desc{side}"] * bf16[f"desc{side}"], -1)[mask]
        assert per_point.min() > 0.98, side                 # unit descriptors, cosine
        assert not np.array_equal(f32[f"desc{side}"], bf16[f"desc{side}"])
    np.testing.assert_allclose(bf16["scores"], f32["scores"], atol=0.05)


def test_bfloat16_gradients_float32_finite_and_aligned(both_precisions):
    _, _, runs = both_precisions
    (_, g32), (_, g16) = runs["float32"], runs["bfloat16"]
    leaves32, leaves16 = jax.tree.leaves(g32), jax.tree.leaves(g16)
    assert all(leaf.dtype == np.float32 and np.all(np.isfinite(leaf)) for leaf in leaves16)
    flat = lambda leaves: np.concatenate([np.ravel(leaf) for leaf in leaves])
    assert cosine(flat(leaves16), flat(leaves32)) > 0.95


def test_float32_checkpoint_runs_in_bfloat16(tmp_path):
    """compute_dtype is not compared where model configs are: a float32 checkpoint
    fine-tunes a bfloat16 run and evaluates in bfloat16."""
    config = CONFIGS["gomatch"]
    params = random_params(config)
    orbax_io.save_params(tmp_path / "ckpt", params, config)
    run = ExperimentConfig(model=dataclasses.replace(config, compute_dtype="bfloat16"),
                           train=TrainConfig(init_from=str(tmp_path / "ckpt")))
    loaded = training.initial_params(run)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(loaded), params)
    other = ExperimentConfig(model=dataclasses.replace(config, feature_dim=32),
                             train=TrainConfig(init_from=str(tmp_path / "ckpt")))
    with pytest.raises(training.ConfigMismatchError, match="feature_dim"):
        training.initial_params(other)
    _, eval_config = evaluation.load_checkpoint(tmp_path / "ckpt", "bfloat16")
    assert eval_config == run.model
