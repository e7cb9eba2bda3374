"""The kNN graph of the self layers, over padded point sets with masks.

Shapes: B samples, N point slots (valid points first, then padding), k neighbours,
C channels (channels-last). A padded point is never chosen as a neighbour; a point
is never its own neighbour. With fewer than k + 1 valid points the trailing
neighbour slots are marked invalid (the reference's `k = min(k, n - 1)`), so every
reduction over neighbours must honour `valid`.

Neighbour features are gathered with `take_along_axis` from the (B, N, C) array:
nothing here builds an N x N x C tensor (only the N x N distance matrix).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# The reference clamps squared distances from below before its top-k.
MIN_SQUARED_DISTANCE = 1e-12


class KnnGraph(NamedTuple):
    """k nearest neighbours of every point slot.

    Attributes:
      idx: (B, N, k) int32 neighbour indices, nearest first. Invalid slots point at
        the point itself, so gathers through them stay in bounds.
      valid: (B, N, k) bool, true where the slot holds a real neighbour of a valid point.
    """
    idx: jax.Array
    valid: jax.Array


def pairwise_squared_distances(coords: jax.Array) -> jax.Array:
    """`|a|^2 + |b|^2 - 2 a.b`, clamped at 1e-12, as the reference computes it.

    Args:
      coords: (B, N, D).
    Returns:
      (B, N, N).
    """
    sq_norms = jnp.sum(coords * coords, axis=-1)
    dots = jnp.einsum("bnd,bmd->bnm", coords, coords)
    dist = sq_norms[:, :, None] + sq_norms[:, None, :] - 2.0 * dots
    return jnp.maximum(dist, MIN_SQUARED_DISTANCE)


def knn_graph(coords: jax.Array, mask: jax.Array, k: int) -> KnnGraph:
    """Masked kNN by squared Euclidean distance with `lax.top_k`.

    Args:
      coords: (B, N, D) point coordinates (bearing vectors).
      mask: (B, N) bool, valid points.
      k: neighbours per point (static); needs N >= k.
    Returns:
      KnnGraph with (B, N, k) idx / valid.
    """
    num_slots = coords.shape[1]
    if k > num_slots:
        raise ValueError(f"knn_graph: k={k} neighbours but only {num_slots} point slots")
    dist = pairwise_squared_distances(coords)
    not_self = ~jnp.eye(num_slots, dtype=bool)[None]
    candidate = not_self & mask[:, None, :]
    # top_k takes the largest: negate, with +inf distance (never chosen) on excluded pairs.
    neg_dist = jnp.where(candidate, -dist, -jnp.inf)
    neg_top, idx = jax.lax.top_k(neg_dist, k)
    valid = jnp.isfinite(neg_top) & mask[:, :, None]
    self_idx = jnp.broadcast_to(jnp.arange(num_slots, dtype=jnp.int32)[None, :, None], idx.shape)
    idx = jnp.where(valid, idx.astype(jnp.int32), self_idx)
    return KnnGraph(idx=idx, valid=valid)


def knn_indices_for_output(graph: KnnGraph) -> jax.Array:
    """(B, N, k) int32 neighbour indices with -1 at invalid slots (for inspection, parity)."""
    return jnp.where(graph.valid, graph.idx, -1)


def gather_neighbors(x: jax.Array, idx: jax.Array) -> jax.Array:
    """Features of every point's neighbours.

    Args:
      x: (B, N, C); idx: (B, N, k) int indices into the N axis.
    Returns:
      (B, N, k, C).
    """
    batch, num_points, num_neighbors = idx.shape
    flat_idx = idx.reshape(batch, num_points * num_neighbors, 1)
    gathered = jnp.take_along_axis(x, flat_idx, axis=1)
    return gathered.reshape(batch, num_points, num_neighbors, x.shape[-1])


def edge_features(x: jax.Array, idx: jax.Array) -> jax.Array:
    """DGCNN edge features `cat[x_i, x_j - x_i]` (centre first).

    The layers never build this (they apply the edge convolution in factorised
    form); it is the definition those layers are tested against.

    Args:
      x: (B, N, C); idx: (B, N, k).
    Returns:
      (B, N, k, 2C).
    """
    neighbors = gather_neighbors(x, idx)
    centre = jnp.broadcast_to(x[:, :, None, :], neighbors.shape)
    return jnp.concatenate([centre, neighbors - centre], axis=-1)


def cosine_angles(coords: jax.Array, graph: KnnGraph) -> jax.Array:
    """Cosine of the angle between point i and each neighbour j, as 2-vectors.

    The reference divides by `|c_i| |c_j|` unguarded (NaN at the origin); here a zero
    norm product gives 0, and invalid slots give 0.

    Args:
      coords: (B, N, D); graph: kNN graph with (B, N, k) indices.
    Returns:
      (B, N, k).
    """
    neighbors = gather_neighbors(coords, graph.idx)
    dots = jnp.einsum("bnd,bnkd->bnk", coords, neighbors)
    norm_products = (jnp.linalg.norm(coords, axis=-1)[:, :, None]
                     * jnp.linalg.norm(neighbors, axis=-1))
    defined = (norm_products > 0) & graph.valid
    return jnp.where(defined, dots / jnp.where(defined, norm_products, 1.0), 0.0)


def group_rings(x: jax.Array, num_groups: int) -> jax.Array:
    """Splits the k neighbour axis into `num_groups` rings of k / num_groups, nearest first.

    The ring's neighbours are flattened into the channel axis as (position, channel),
    matching a (1, k / num_groups) convolution kernel with stride k / num_groups.

    Args:
      x: (B, N, k, C) per-neighbour values, neighbours sorted nearest first.
    Returns:
      (B, N, num_groups, (k / num_groups) * C).
    """
    batch, num_points, num_neighbors, channels = x.shape
    if num_neighbors % num_groups:
        raise ValueError(f"group_rings: k={num_neighbors} not divisible by {num_groups} rings")
    ring_size = num_neighbors // num_groups
    return x.reshape(batch, num_points, num_groups, ring_size * channels)
