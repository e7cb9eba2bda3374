"""Mutual assignment on the OT plan, as fixed-size pair slots for the classifier.

The reference (gomatch/utils/extract_matches.py `mutual_assignment`, A2-GNN's copy
with threshold 12, GoMatch's with 4) works on one unpadded sample in numpy. On the
inner block S of the plan (no dustbins) every 3D row i gives the pair
(i, argmax_j S[i, j]) and every 2D column j gives (argmax_i S[i, j], j); argmax
takes the first index on ties. Pairs found from both sides are mutual. With more
than `fallback_max` mutual pairs the assignment is the mutual pairs; otherwise it
is the union of all row and column pairs.

Here the batch is padded, so the pairs live in S = N + M fixed slots:
  slot i (i < N):      row i's pair; valid iff row i is valid and the pair is
                       mutual, or the sample is in fallback mode;
  slot N + j (j < M):  column j's pair; valid iff column j is valid, the sample is
                       in fallback mode, and the pair is not mutual (a mutual pair
                       already holds row slot argmax_i S[i, j]).
The valid slots hold each assigned cell exactly once, which is the set the
reference feeds to its classifier (`torch.where(mask)`, row-major). Its order
differs, which does not matter: the classifier is per pair plus instance norms,
whose statistics do not depend on order. The reference also duplicates a single
pair (m = 1 -> 2) to get a well-formed batch; with instance norm one point and two
equal points give the same statistics, so the one valid slot is equivalent.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Assignment(NamedTuple):
    """Output of `mutual_assignment`.

    Attributes:
      mutual_mask: (B, N+1, M+1) bool, the reference's assignment mask. Inner block:
        the assigned cells. Dustbin column of a valid row i: `bool(1 - #row i)`,
        dustbin row of a valid column j: `bool(1 - #column j)` (true for 0 and for
        2 or more entries, as the reference's cast of `1 - count`); corner, padded
        rows and padded columns false.
      pair_i3d: (B, S) int32 3D index of each slot (0 at padded slots).
      pair_i2d: (B, S) int32 2D index of each slot (0 at padded slots).
      pair_valid: (B, S) bool, the slot holds an assigned pair.
      n_mutual: (B,) int32 number of mutual pairs.
      fallback: (B,) bool, the sample had `fallback_max` or fewer mutual pairs.
    """

    mutual_mask: jax.Array
    pair_i3d: jax.Array
    pair_i2d: jax.Array
    pair_valid: jax.Array
    n_mutual: jax.Array
    fallback: jax.Array


def _first_argmax(values: jax.Array, mask: jax.Array, axis: int) -> jax.Array:
    """Index of the largest valid entry along `axis`, the first one on ties.

    As a max and then the first index holding it: XLA:CPU runs these two plain
    reductions several times faster than `argmax`'s (value, index) pair reduction,
    along either axis. A slice without a valid entry (or with a NaN) gives 0, as
    `argmax` of all -inf does.
    """
    masked = jnp.where(mask, values, -jnp.inf)
    best = jnp.max(masked, axis=axis, keepdims=True)
    size = values.shape[axis]
    positions = jax.lax.broadcasted_iota(jnp.int32, masked.shape, axis)
    first = jnp.min(jnp.where(masked == best, positions, size), axis=axis)
    return jnp.where(first < size, first, 0)


def mutual_assignment(scores: jax.Array, mask3d: jax.Array, mask2d: jax.Array,
                      fallback_max: int) -> Assignment:
    """The reference mutual assignment, batched over padded samples.

    Args:
      scores: (B, N+1, M+1) OT plan, dustbins at the last row and column.
      mask3d: (B, N) bool valid 3D points; mask2d: (B, M) bool valid 2D points.
      fallback_max: with this many mutual pairs or fewer, keep the union of the
        row and column pairs (A2-GNN: 12, GoMatch: 4).
    Returns:
      Assignment (see its docstring; S = N + M).
    """
    batch, rows, cols = scores.shape
    n3d, n2d = rows - 1, cols - 1
    if mask3d.shape != (batch, n3d) or mask2d.shape != (batch, n2d):
        raise ValueError(
            f"mutual_assignment: scores has shape {scores.shape} (B, N+1, M+1) but "
            f"mask3d is {mask3d.shape} and mask2d {mask2d.shape}; expected "
            f"{(batch, n3d)} and {(batch, n2d)}")
    inner = scores[:, :n3d, :n2d]
    valid = mask3d[:, :, None] & mask2d[:, None, :]
    row_best = _first_argmax(inner, valid, axis=2)           # (B, N) column of row i
    col_best = _first_argmax(inner, valid, axis=1)           # (B, M) row of column j

    # A row has a pair only if its sample has a valid column (and vice versa).
    row_has_pair = mask3d & jnp.any(mask2d, axis=1, keepdims=True)
    col_has_pair = mask2d & jnp.any(mask3d, axis=1, keepdims=True)
    row_mutual = row_has_pair & (jnp.take_along_axis(col_best, row_best, axis=1)
                                 == jnp.arange(n3d)[None, :])
    col_mutual = col_has_pair & (jnp.take_along_axis(row_best, col_best, axis=1)
                                 == jnp.arange(n2d)[None, :])
    n_mutual = jnp.sum(row_mutual, axis=1).astype(jnp.int32)
    fallback = n_mutual <= fallback_max

    row_slot_valid = row_has_pair & (row_mutual | fallback[:, None])
    col_slot_valid = col_has_pair & ~col_mutual & fallback[:, None]

    row_cells = (jnp.arange(n2d)[None, None, :] == row_best[:, :, None]) \
        & row_slot_valid[:, :, None]
    col_cells = (jnp.arange(n3d)[None, :, None] == col_best[:, None, :]) \
        & col_slot_valid[:, None, :]
    assigned = row_cells | col_cells                          # (B, N, M)

    row_count = jnp.sum(assigned, axis=2)
    col_count = jnp.sum(assigned, axis=1)
    dustbin_col = mask3d & (row_count != 1)
    dustbin_row = mask2d & (col_count != 1)
    mutual_mask = jnp.concatenate([assigned, dustbin_col[:, :, None]], axis=2)
    last_row = jnp.concatenate([dustbin_row, jnp.zeros((batch, 1), bool)], axis=1)
    mutual_mask = jnp.concatenate([mutual_mask, last_row[:, None, :]], axis=1)

    pair_i3d = jnp.concatenate([jnp.broadcast_to(jnp.arange(n3d, dtype=jnp.int32),
                                                 (batch, n3d)), col_best], axis=1)
    pair_i2d = jnp.concatenate([row_best, jnp.broadcast_to(
        jnp.arange(n2d, dtype=jnp.int32), (batch, n2d))], axis=1)
    pair_valid = jnp.concatenate([row_slot_valid, col_slot_valid], axis=1)
    real = jnp.concatenate([mask3d, mask2d], axis=1)
    return Assignment(
        mutual_mask=mutual_mask,
        pair_i3d=jnp.where(real, pair_i3d, 0),
        pair_i2d=jnp.where(real, pair_i2d, 0),
        pair_valid=pair_valid,
        n_mutual=n_mutual,
        fallback=fallback,
    )


def scatter_pair_values(values: jax.Array, assignment: Assignment, n3d: int,
                        n2d: int) -> jax.Array:
    """Places per-slot values at their cells: the reference's `match_probs`.

    Args:
      values: (B, S) one value per slot (classifier probabilities).
      assignment: the slots (`pair_i3d`, `pair_i2d`, `pair_valid`, (B, S)).
      n3d, n2d: the padded sizes N and M.
    Returns:
      (B, N+1, M+1): `values` at the cells of valid slots, -1 everywhere else
      (dustbin row and column always -1). Valid slots hold distinct cells, so
      no cell is written twice.
    """
    batch, slots = values.shape
    if assignment.pair_valid.shape != (batch, slots):
        raise ValueError(
            f"scatter_pair_values: values has shape {values.shape} but the "
            f"assignment has {assignment.pair_valid.shape} slots")
    size = (n3d + 1) * (n2d + 1)
    flat = assignment.pair_i3d * (n2d + 1) + assignment.pair_i2d
    flat = jnp.where(assignment.pair_valid, flat, size)       # out of range: dropped
    out = jnp.full((batch, size), -1.0, values.dtype)
    out = out.at[jnp.arange(batch)[:, None], flat].set(values, mode="drop")
    return out.reshape(batch, n3d + 1, n2d + 1)
