"""The benchmarks' inputs: random padded batches and parameters in the shapes of the
configured model, and the model a benchmark worker's spec names.

    params, config = bench_inputs.load_model({"checkpoint": "weights/a2gnn"})
    batch = bench_inputs.random_batch(config, 512, 512, samples=8, seed=0)

`bench` (the network's speed and memory), `bench_maps` (queries against large maps), the
experiments that time the network and the tests draw their synthetic inputs here.
"""
from __future__ import annotations

import dataclasses
import math

from a2gnn_jax.config import ModelConfig, from_dict


def random_batch(config: ModelConfig, n2d: int, n3d: int, samples: int,
                 seed: int = 0) -> dict:
    """An all-valid padded inference batch of distinct random points (numpy).

    Returns `pts2d` (S, n2d, 2), `mask2d` (S, n2d), `pts3d` (S, n3d, 2), `mask3d`
    (S, n3d), and `color2d` / `color3d` with the colour encoder, S = `samples`.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    batch = {
        "pts2d": rng.uniform(-0.8, 0.8, (samples, n2d, 2)).astype(np.float32),
        "pts3d": rng.uniform(-0.8, 0.8, (samples, n3d, 2)).astype(np.float32),
        "mask2d": np.ones((samples, n2d), bool),
        "mask3d": np.ones((samples, n3d), bool),
    }
    if config.use_color_encoder:
        batch["color2d"] = rng.uniform(-1, 1, (samples, n2d, 3)).astype(np.float32)
        batch["color3d"] = rng.uniform(-1, 1, (samples, n3d, 3)).astype(np.float32)
    return batch


def random_training_batch(config: ModelConfig, n2d: int, n3d: int, samples: int,
                          seed: int = 0) -> dict:
    """`random_batch` plus consistent training extras (identity pose, half the 3D
    points matched to noisy projections, the rest in the dustbins)."""
    import numpy as np

    rng = np.random.default_rng(seed + 1)
    batch = random_batch(config, n2d, n3d, samples, seed)
    depth = rng.uniform(2.0, 10.0, (samples, n3d, 1))
    image_xy = rng.uniform(-0.8, 0.8, (samples, n3d, 2))
    world = np.concatenate([image_xy * depth, depth], axis=-1).astype(np.float32)
    matches = np.zeros((samples, n3d + 1, n2d + 1), bool)
    num_matched = min(n2d, n3d) // 2
    for s in range(samples):
        columns = rng.permutation(n2d)[:num_matched]
        matches[s, np.arange(num_matched), columns] = True
        batch["pts2d"][s, columns] = image_xy[s, :num_matched] + rng.normal(
            0.0, 0.002, (num_matched, 2))
        matches[s, num_matched:n3d, n2d] = True
        unmatched = np.setdiff1d(np.arange(n2d), columns)
        matches[s, n3d, unmatched] = True
    batch.update({
        "pts3d_world": world,
        "R": np.broadcast_to(np.eye(3, dtype=np.float32), (samples, 3, 3)).copy(),
        "t": np.zeros((samples, 3), np.float32),
        "K": np.broadcast_to(np.eye(3, dtype=np.float32), (samples, 3, 3)).copy(),
        "matches_bin": matches,
        "sample_valid": np.ones(samples, bool),
    })
    return batch


def random_params(config: ModelConfig, seed: int = 0):
    """Parameters in the shapes of `A2GNN(config)`, drawn U(+-1/sqrt(fan_in)) like the
    torch default (fan_in = first kernel axis; biases use feature_dim), without
    compiling `init` (its compile would count in the peak RSS)."""
    import jax
    import numpy as np

    from a2gnn_jax.network import model as model_lib

    batch = model_lib.dummy_batch(config)
    shapes = jax.eval_shape(lambda: model_lib.A2GNN(config).init(jax.random.PRNGKey(0), batch))
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = getattr(path[-1], "key", "")
        if name == "bin_score":
            return np.full(leaf.shape, config.bin_score_init, np.float32)
        fan_in = leaf.shape[0] if len(leaf.shape) >= 2 else config.feature_dim
        bound = 1.0 / math.sqrt(fan_in)
        return rng.uniform(-bound, bound, leaf.shape).astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes["params"])


def load_model(spec: dict):
    """(params on the device, ModelConfig) of a worker spec."""
    import jax

    if spec.get("checkpoint"):
        from a2gnn_jax.convert import load_any_checkpoint
        params, config = load_any_checkpoint(spec["checkpoint"])
    else:
        config = from_dict(ModelConfig, spec["config"], where="bench config")
        params = random_params(config, spec["seed"])
    config = dataclasses.replace(config, compute_dtype=spec.get("precision", "float32"))
    return jax.device_put(params), config
