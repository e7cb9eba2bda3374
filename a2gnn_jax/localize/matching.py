"""The network's matches of one query against database images: the padded inputs of
each pair (`pad_inputs`) and evaluate's network call over them, `batch_size` pairs at a
time (`Matcher`). What retrieval ranks the candidates by and the solve path solves on."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from a2gnn_jax import evaluation
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data.batching import DEFAULT_BUCKETS, bucket_size
from a2gnn_jax.map.database import DatabaseImage
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.localize.query import QueryImage

DEFAULT_BATCH_SIZE = 8


def pad_inputs(query: QueryImage, databases: Sequence[DatabaseImage], batch_size: int,
               buckets: Sequence[int] = DEFAULT_BUCKETS) -> dict[str, np.ndarray]:
    """The network inputs of one query against each database image, padded.

    Returns (B = batch_size, M / N the 2D / 3D bucket): pts2d (B, M, 2), color2d
    (B, M, 3), mask2d (B, M), pts3d (B, N, 2), color3d (B, N, 3), mask3d (B, N),
    sample_valid (B,): sample b is the query against databases[b]; the rest are fillers
    with no valid point. Padding is zero.
    """
    if not 0 < len(databases) <= batch_size:
        raise ValueError(f"pad_inputs: {len(databases)} database images for a batch of "
                         f"{batch_size}")
    m = query.num_keypoints
    largest = max(len(image.point_ids) for image in databases)
    M, N = bucket_size(m, buckets), bucket_size(largest, buckets)
    if M is None or N is None:
        raise ValueError(f"pad_inputs: {m} keypoints / {largest} 3D points, more than the "
                         f"largest bucket {max(buckets)}")
    inputs = dict(
        pts2d=np.zeros((batch_size, M, 2), np.float32),
        color2d=np.zeros((batch_size, M, 3), np.float32),
        mask2d=np.zeros((batch_size, M), bool),
        pts3d=np.zeros((batch_size, N, 2), np.float32),
        color3d=np.zeros((batch_size, N, 3), np.float32),
        mask3d=np.zeros((batch_size, N), bool),
        sample_valid=np.zeros((batch_size,), bool))
    for b, image in enumerate(databases):
        n = len(image.point_ids)
        inputs["pts2d"][b, :m] = query.pts2d
        inputs["color2d"][b, :m] = query.color2d
        inputs["mask2d"][b, :m] = True
        inputs["pts3d"][b, :n] = image.pts3d
        inputs["color3d"][b, :n] = image.color3d
        inputs["mask3d"][b, :n] = True
        inputs["sample_valid"][b] = True
    return inputs


class Matcher:
    """Matches one query against database images, `batch_size` pairs per network call.

    The network call is evaluate's (`evaluation.NetworkMatcher.from_recipe`): a match is
    a pair of the mutual assignment whose outlier-classifier probability is above the
    recipe's match threshold (default: the config's `match_threshold`; 0: every pair),
    with the recipe's query rolls and pruning.
    """

    def __init__(self, params, config: ModelConfig, recipe: InferenceRecipe,
                 batch_size: int = DEFAULT_BATCH_SIZE,
                 buckets: Sequence[int] = DEFAULT_BUCKETS, database_cache=None):
        if batch_size < 1:
            raise ValueError(f"Matcher: batch_size must be >= 1, got {batch_size}")
        self.network = evaluation.NetworkMatcher.from_recipe(params, config, recipe, "localize",
                                                             database_cache)
        self.config = config
        self.threshold = self.network.threshold
        self.batch_size = batch_size
        self.buckets = tuple(buckets)

    def __call__(self, query: QueryImage, databases: Sequence[DatabaseImage]
                 ) -> list[np.ndarray]:
        """The scores of the accepted matches per database image: one (n_i, M) float
        array each (n_i its points, M the query's keypoints), > 0 where accepted, 0 else."""
        scores_per_image = []
        for start in range(0, len(databases), self.batch_size):
            chunk = list(databases[start:start + self.batch_size])
            accepted, scores = self.network.match(
                pad_inputs(query, chunk, self.batch_size, self.buckets))
            for b, image in enumerate(chunk):
                n, m = len(image.point_ids), query.num_keypoints
                scores_per_image.append(np.where(accepted[b, :n, :m], scores[b, :n, :m], 0.0))
        return scores_per_image
