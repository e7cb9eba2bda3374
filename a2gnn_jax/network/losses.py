"""Training losses of A2-GNN / GoMatch over padded batches (reference: utils/loss.py).

Per sample the reference's loss is `loss_log + loss_cls`:
  loss_log: mean over the ground-truth cells of `matches_bin` (true matches, the
    unmatched 3D rows' dustbin column, the unmatched 2D columns' dustbin row) of
    `-log(P) + log_eps` (A2-GNN: log_eps = 1e-6 added AFTER the log; GoMatch: 0).
  loss_cls: over the pairs the classifier saw, label = reprojection error of the 3D
    world point under the GT pose, in normalised image coordinates, below
    `rpthres`; binary cross entropy weighted n_neg / n_pos on positives and 1 on
    negatives, mean over the pairs; exactly 0 when there is no positive.
The batch loss is the mean over samples; samples with a non-finite loss are left
out (the reference skips NaN batches).

Here `loss_log` is computed from `log_scores` directly instead of `log(exp(.))`:
equal up to float32 round-off, and finite where the plan underflows to 0.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp

# torch.nn.functional.binary_cross_entropy clamps each log term at -100.
BCE_LOG_FLOOR = -100.0


def matching_nll(log_scores: jax.Array, matches_bin: jax.Array,
                 log_eps: float) -> jax.Array:
    """Mean of `-log P + log_eps` over the ground-truth cells, per sample.

    Args:
      log_scores: (B, N+1, M+1) log of the OT plan (padded cells finite or -inf).
      matches_bin: (B, N+1, M+1) bool ground truth, dustbins at the last index.
      log_eps: constant added after the log (A2-GNN 1e-6, GoMatch 0).
    Returns:
      (B,) float32; 0 for a sample without ground-truth cells.
    """
    if log_scores.shape != matches_bin.shape:
        raise ValueError(f"matching_nll: log_scores has shape {log_scores.shape} but "
                         f"matches_bin has {matches_bin.shape}")
    terms = jnp.where(matches_bin, -log_scores + log_eps, 0.0)
    count = jnp.sum(matches_bin, axis=(1, 2))
    return jnp.sum(terms, axis=(1, 2)) / jnp.maximum(count, 1).astype(log_scores.dtype)


def pair_reprojection_errors(pts2d: jax.Array, pts3d_world: jax.Array, R: jax.Array,
                             t: jax.Array, pair_i3d: jax.Array,
                             pair_i2d: jax.Array) -> jax.Array:
    """Distance between a pair's bearing vector and its 3D point projected by (R, t).

    Args:
      pts2d: (B, M, 2) query bearing vectors; pts3d_world: (B, N, 3) world points.
      R: (B, 3, 3), t: (B, 3) GT world-to-query pose.
      pair_i3d, pair_i2d: (B, S) int pair indices.
    Returns:
      (B, S) float: `|pts2d[i2d] - (x/z, y/z)|` with `[x, y, z] = R @ X[i3d] + t`
      (may be inf or NaN at slots whose point lies on the camera plane).
    """
    points = jnp.take_along_axis(pts3d_world, pair_i3d[:, :, None], axis=1)
    bearings = jnp.take_along_axis(pts2d, pair_i2d[:, :, None], axis=1)
    cam = jnp.einsum("bsk,bjk->bsj", points, R) + t[:, None, :]
    projected = cam[:, :, :2] / cam[:, :, 2:3]
    return jnp.linalg.norm(bearings - projected, axis=-1)


def classifier_labels(pts2d: jax.Array, pts3d_world: jax.Array, R: jax.Array,
                      t: jax.Array, pair_i3d: jax.Array, pair_i2d: jax.Array,
                      rpthres: float) -> jax.Array:
    """(B, S) bool: the pair's reprojection error under the GT pose is below rpthres.

    Shapes as `pair_reprojection_errors`; a NaN error gives a negative label.
    """
    errors = pair_reprojection_errors(pts2d, pts3d_world, R, t, pair_i3d, pair_i2d)
    return jax.lax.stop_gradient(errors) < rpthres


def _clamped_log(p: jax.Array) -> jax.Array:
    """max(log p, -100) with a zero (not NaN) gradient where p = 0."""
    positive = p > 0
    return jnp.where(positive, jnp.maximum(jnp.log(jnp.where(positive, p, 1.0)),
                                           BCE_LOG_FLOOR), BCE_LOG_FLOOR)


def balanced_bce(predictions: jax.Array, labels: jax.Array, pair_valid: jax.Array,
                 from_logits: bool = False) -> jax.Array:
    """The reference's class-balanced binary cross entropy, per sample.

    `mean over valid pairs of w * bce` with `w = n_neg / n_pos` on positives and 1
    on negatives; exactly 0 (and zero gradient) when a sample has no positive.

    Args:
      predictions: (B, S) probabilities, or logits when `from_logits`.
      labels: (B, S) bool; pair_valid: (B, S) bool.
      from_logits: take `log p = log_sigmoid(x)`, `log(1 - p) = log_sigmoid(-x)`,
        exact where float32 `sigmoid` saturates (|x| > ~17; the reference's
        probability form then hits its -100 log floor). Both forms clamp each log
        at -100 as torch does, so they agree wherever the probability is not
        saturated.
    Returns:
      (B,) float.
    """
    if not (predictions.shape == labels.shape == pair_valid.shape):
        raise ValueError(
            f"balanced_bce: predictions {predictions.shape}, labels {labels.shape} "
            f"and pair_valid {pair_valid.shape} must have one shape (B, S)")
    if from_logits:
        log_p = jnp.maximum(jax.nn.log_sigmoid(predictions), BCE_LOG_FLOOR)
        log_not_p = jnp.maximum(jax.nn.log_sigmoid(-predictions), BCE_LOG_FLOOR)
    else:
        log_p = _clamped_log(predictions)
        log_not_p = _clamped_log(1.0 - predictions)
    positive = labels & pair_valid
    negative = ~labels & pair_valid
    n_pos = jnp.sum(positive, axis=1).astype(predictions.dtype)
    n_neg = jnp.sum(negative, axis=1).astype(predictions.dtype)
    n_pairs = n_pos + n_neg
    pos_weight = n_neg / jnp.maximum(n_pos, 1.0)
    bce = jnp.where(positive, -log_p * pos_weight[:, None],
                    jnp.where(negative, -log_not_p, 0.0))
    loss = jnp.sum(bce, axis=1) / jnp.maximum(n_pairs, 1.0)
    return jnp.where(n_pos > 0, loss, 0.0)


def classifier_stats(pair_probs: jax.Array, labels: jax.Array, pair_valid: jax.Array,
                     threshold: float = 0.5) -> dict[str, jax.Array]:
    """Precision and recall of `pair_probs > threshold` against `labels`, per sample.

    As the reference's `io_metric`: recall = tp / #positive labels, precision =
    tp / #predicted positive, each 0 when its denominator is 0.

    Args:
      pair_probs, labels, pair_valid: (B, S).
    Returns:
      {"precision": (B,), "recall": (B,)} float32.
    """
    predicted = (pair_probs > threshold) & pair_valid
    actual = labels & pair_valid
    true_pos = jnp.sum(predicted & actual, axis=1).astype(jnp.float32)
    n_actual = jnp.sum(actual, axis=1).astype(jnp.float32)
    n_predicted = jnp.sum(predicted, axis=1).astype(jnp.float32)
    recall = jnp.where(n_actual > 0, true_pos / jnp.maximum(n_actual, 1.0), 0.0)
    precision = jnp.where(n_predicted > 0, true_pos / jnp.maximum(n_predicted, 1.0), 0.0)
    return {"precision": precision, "recall": recall}


_OUTPUT_KEYS = ("log_scores", "pair_i3d", "pair_i2d", "pair_valid", "pair_logits",
                "pair_probs")
_BATCH_KEYS = ("pts2d", "pts3d_world", "R", "t", "matches_bin", "sample_valid")


def _require(mapping: Mapping, keys, what: str) -> None:
    missing = [key for key in keys if key not in mapping]
    if missing:
        raise KeyError(f"total_loss: {what} lacks {missing} (has {sorted(mapping)})")


def total_loss(outputs: Mapping[str, jax.Array], batch: Mapping[str, jax.Array],
               rpthres: float, log_eps: float) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Batch training loss: mean of `loss_log + loss_cls` over the usable samples.

    A sample is usable when `sample_valid` and its loss is finite. The classifier
    term is taken from `pair_logits` (exact BCE, see `balanced_bce`); precision
    and recall from `pair_probs > 0.5`, as the reference.

    Args:
      outputs: model outputs with `log_scores` (B, N+1, M+1), `pair_i3d`,
        `pair_i2d`, `pair_valid`, `pair_logits`, `pair_probs` (B, S).
      batch: padded batch with `pts2d` (B, M, 2), `pts3d_world` (B, N, 3),
        `R` (B, 3, 3), `t` (B, 3), `matches_bin` (B, N+1, M+1), `sample_valid` (B,).
      rpthres: reprojection threshold of a positive pair (0.01 in training).
      log_eps: added to `-log P` (A2-GNN 1e-6, GoMatch 0).
    Returns:
      (scalar loss, dict of (B,) pieces: loss, loss_log, loss_cls, cls_precision,
      cls_recall, matched_reproj_err, n_pairs, n_positive, finite).
    """
    _require(outputs, _OUTPUT_KEYS, "outputs")
    _require(batch, _BATCH_KEYS, "batch")
    pair_valid = outputs["pair_valid"]
    loss_log = matching_nll(outputs["log_scores"], batch["matches_bin"], log_eps)
    errors = jax.lax.stop_gradient(pair_reprojection_errors(
        batch["pts2d"], batch["pts3d_world"], batch["R"], batch["t"],
        outputs["pair_i3d"], outputs["pair_i2d"]))
    labels = errors < rpthres
    loss_cls = balanced_bce(outputs["pair_logits"], labels, pair_valid, from_logits=True)
    stats = classifier_stats(outputs["pair_probs"], labels, pair_valid)

    loss = loss_log + loss_cls
    finite = jnp.asarray(batch["sample_valid"], bool) & jnp.isfinite(loss)
    n_finite = jnp.sum(finite)
    mean_loss = jnp.sum(jnp.where(finite, loss, 0.0)) / jnp.maximum(n_finite, 1)
    n_pairs = jnp.sum(pair_valid, axis=1)
    pieces = {
        "loss": loss,
        "loss_log": loss_log,
        "loss_cls": loss_cls,
        "cls_precision": stats["precision"],
        "cls_recall": stats["recall"],
        "matched_reproj_err": jnp.sum(jnp.where(pair_valid, errors, 0.0), axis=1)
        / jnp.maximum(n_pairs, 1),
        "n_pairs": n_pairs,
        "n_positive": jnp.sum(labels & pair_valid, axis=1),
        "finite": finite,
    }
    return mean_loss, pieces
