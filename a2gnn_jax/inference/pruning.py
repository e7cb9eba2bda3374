"""Query pruning: match again on the query keypoints the first pass finds matchable.

A query photo has a keypoint at every corner it detects, and most of them have no 3D
point in the database image: 74-85 % of the validation queries' keypoints
(docs/training.md, "The recipe and what each choice rests on"), where the network's
training samples have 50-90 % and at most 256 points a side. At 50 % the shipped weights localise british_museum as well as the
oracle; at its own 85 % they do not. The first pass's transport plan says which
keypoints are likely to have a partner: the share of a keypoint's column outside the
dustbin. A second pass on the `keep` keypoints with the largest share meets the network
nearer the density and outlier rate it was trained at; its accepted cells are mapped
back to the query's own keypoint indices (and, in `evaluation.match_with_rolls`, united
with the first pass's). The idea is LightGlue's point pruning, done between two passes
of the whole network instead of between layers.

All functions are traceable; `keep` is static.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp

from a2gnn_jax.network.model import MIN_POINTS_PER_SIDE as MIN_KEEP   # `model.check_batch`'s


def check_keep(keep: int) -> int:
    """`keep` as an int: 0 (no pruning) or at least `MIN_KEEP`."""
    if isinstance(keep, bool) or int(keep) != keep or not (keep == 0 or keep >= MIN_KEEP):
        raise ValueError(f"query pruning keep={keep!r}: expected 0 (off) or an integer "
                         f">= {MIN_KEEP} (the model's minimum of points a side)")
    return int(keep)


def matchable_share(scores: jax.Array, mask2d: jax.Array) -> jax.Array:
    """(B, M) share of each query keypoint's transport-plan column that lies outside the
    dustbin row; -1 at padded keypoints, so they rank below every real one.

    Args:
      scores: (B, N+1, M+1) transport plan (last row / column: the dustbins).
      mask2d: (B, M) or (1, M) valid keypoints.
    """
    columns = scores[:, :, :-1]
    inner = jnp.sum(columns[:, :-1, :], axis=1)
    total = jnp.sum(columns, axis=1)
    share = inner / jnp.where(total > 0, total, 1.0)
    return jnp.where(jnp.broadcast_to(mask2d, share.shape), share, -1.0)


def most_matchable(share: jax.Array, mask2d: jax.Array, keep: int
                   ) -> tuple[jax.Array, jax.Array]:
    """The `keep` keypoints with the largest share, valid ones first, each group in the
    query's own order. Returns (indices (B, keep) int32 into the query's M keypoints,
    valid (B, keep) bool: fewer than `keep` valid keypoints leave padded slots)."""
    mask2d = jnp.broadcast_to(mask2d, share.shape)
    _, chosen = jax.lax.top_k(share, keep)
    chosen = jnp.sort(chosen, axis=1)
    valid = jnp.take_along_axis(mask2d, chosen, axis=1)
    # A stable sort on "not valid" puts the valid slots first, as the model's masks need.
    order = jnp.argsort(~valid, axis=1, stable=True)
    return (jnp.take_along_axis(chosen, order, axis=1).astype(jnp.int32),
            jnp.take_along_axis(valid, order, axis=1))


def take_query(inputs: Mapping[str, jax.Array], indices: jax.Array, valid: jax.Array
               ) -> dict[str, jax.Array]:
    """The inputs with the query side cut to `indices` (B, K) and its mask `valid`:
    every `*2d` key gathered per sample (a shared 2D batch of 1 is broadcast to B);
    the 3D keys unchanged."""
    batch = indices.shape[0]
    out = dict(inputs)
    for key, value in inputs.items():
        if not key.endswith("2d") or key == "mask2d":
            continue
        value = jnp.broadcast_to(value, (batch,) + value.shape[1:])
        out[key] = jnp.take_along_axis(value, indices[..., None], axis=1)
    out["mask2d"] = valid
    return out


def cells_to_query(cells: jax.Array, indices: jax.Array, valid: jax.Array,
                   num_keypoints: int) -> jax.Array:
    """(B, N, K) cells of the pruned query -> (B, N, M = num_keypoints) cells of the
    query's own keypoints (zero / False where no kept keypoint lands; padded slots
    dropped)."""
    cells = jnp.where(valid[:, None, :], cells, jnp.zeros((), cells.dtype))
    batch, n3d, _ = cells.shape
    # A padded slot's index may repeat a real one's; send it out of range instead.
    columns = jnp.where(valid, indices, num_keypoints)[:, None, :]
    full = jnp.zeros((batch, n3d, num_keypoints), cells.dtype)
    return full.at[jnp.arange(batch)[:, None, None], jnp.arange(n3d)[None, :, None],
                   columns].set(cells, mode="drop")
