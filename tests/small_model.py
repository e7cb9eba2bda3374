"""The small A2-GNN configuration that the CLI tests compile in seconds, and random
weights of it saved as the CLI reads them."""
import pathlib

import jax
import numpy as np

from a2gnn_jax.network import model as model_lib
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ModelConfig

SMALL_MODEL = ModelConfig(feature_dim=16, encoder_blocks=1, classifier_blocks=1,
                          layers=("self", "cross"), sinkhorn_iters=5)


def save_random_checkpoint(directory: pathlib.Path, config: ModelConfig = SMALL_MODEL,
                           seed: int = 3) -> pathlib.Path:
    """Normal(0, 0.3) parameters of `config` (shapes traced, not compiled: fast) saved to
    `directory` with orbax; returns `directory`."""
    shapes = jax.eval_shape(
        lambda: model_lib.A2GNN(config).init(jax.random.PRNGKey(0),
                                             model_lib.dummy_batch(config)))
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda leaf: (0.3 * rng.normal(size=leaf.shape)).astype(leaf.dtype),
                          shapes["params"])
    orbax_io.save_params(directory, params, config)
    return directory
