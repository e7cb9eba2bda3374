"""The compiled steps: `make_train_step(model_config, optimizer, rpthres)`, the pure
`train_step(state, batch) -> (state, metrics)` with the reference losses
(`losses.total_loss`); `compile_train_step` jits it over the `data` mesh (the loss is the
mean over the global batch, so any device count gives the same step); the eval step of
validation; `compiled_steps`, the three that the `train` calls of one process share."""
from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from a2gnn_jax.network import losses
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.network.model import A2GNN
from a2gnn_jax.training.optimizer import OptimizerSettings, make_optimizer
from a2gnn_jax.training.sharding import DEVICE_KEYS, batch_sharding, replicated
from a2gnn_jax.training.state import TrainState


def _usable_mean(values: jax.Array, usable: jax.Array) -> jax.Array:
    """Mean of (B,) values over the usable samples (0 when none)."""
    total = jnp.sum(jnp.where(usable, values, 0.0))
    return total / jnp.maximum(jnp.sum(usable), 1).astype(total.dtype)


def _batch_metrics(pieces: Mapping[str, jax.Array], sample_valid: jax.Array) -> dict:
    usable = pieces["finite"]
    return {
        "loss": _usable_mean(pieces["loss"], usable),
        "loss_m": _usable_mean(pieces["loss_log"], usable),
        "loss_or": _usable_mean(pieces["loss_cls"], usable),
        "cls_precision": _usable_mean(pieces["cls_precision"], usable),
        "cls_recall": _usable_mean(pieces["cls_recall"], usable),
        "n_usable": jnp.sum(usable).astype(jnp.int32),
        "n_nonfinite": jnp.sum(sample_valid & ~usable).astype(jnp.int32),
    }


def _device_view(batch: Mapping[str, Any]) -> dict:
    missing = [key for key in DEVICE_KEYS if key not in batch]
    if missing:
        raise KeyError(f"batch lacks {missing} (has {sorted(batch)})")
    return {key: batch[key] for key in DEVICE_KEYS}


def make_train_step(model_config: ModelConfig, optimizer: optax.GradientTransformation,
                    rpthres: float, microbatches: int = 1, ema_decay: float = 0.0
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """The pure `train_step(state, batch) -> (state, metrics)` (jit it yourself or with
    `compile_train_step`).

    batch: the padded arrays of `DEVICE_KEYS` (see the shared array interface).
    Samples whose loss is not finite are left out of the mean (and counted); when the
    gradient is not finite, or no sample is usable, parameters and Adam state stay as
    they were (the step is counted in `skipped_steps`).
    microbatches: the batch's gradient is accumulated over this many chunks run one
    after another (`lax.scan`), so only one chunk's activations are alive at a time:
    the same update (up to float32 summation order), a fraction of the memory, and
    on a CPU faster, as a chunk's working set stays in cache. It must divide the
    batch size (per device under data parallelism).
    ema_decay: > 0 (the state must hold `ema_params`): after each applied step
    ema = ema_decay * ema + (1 - ema_decay) * params (Polyak averaging: at batch 4 the
    weights of consecutive checkpoints scatter widely); a skipped step leaves it.
    metrics: scalars loss, loss_m, loss_or, cls_precision, cls_recall (means over the
    usable samples), n_usable, n_nonfinite, grad_norm, skipped (0 / 1).
    """
    if microbatches < 1:
        raise ValueError(f"make_train_step: microbatches={microbatches}: expected >= 1")
    if not 0 <= ema_decay < 1:
        raise ValueError(f"make_train_step: ema_decay={ema_decay}: expected 0 <= ema_decay < 1")
    model = A2GNN(model_config)
    log_eps = model_config.loss_log_eps

    def summed_loss(params, chunk):
        """Sum of the usable samples' losses of a chunk, and its (b,) loss pieces."""
        outputs = model.apply({"params": params}, chunk)
        _, pieces = losses.total_loss(outputs, chunk, rpthres, log_eps)
        return jnp.sum(jnp.where(pieces["finite"], pieces["loss"], 0.0)), pieces

    def loss_gradient(params, batch):
        """(gradient of the mean loss over the usable samples, (B,) loss pieces)."""
        size = batch["sample_valid"].shape[0]
        if size % microbatches:
            raise ValueError(f"train step: batch of {size} samples does not split into "
                             f"microbatches={microbatches} chunks")
        # Chunk c holds samples c, c + m, c + 2m, ...: the leading (sharded) axis stays
        # the batch's own, so each device's shard splits the same way.
        chunks = jax.tree.map(lambda x: jnp.swapaxes(
            x.reshape((size // microbatches, microbatches) + x.shape[1:]), 0, 1), batch)

        def add_chunk(grad_sum, chunk):
            (_, pieces), grads = jax.value_and_grad(summed_loss, has_aux=True)(params, chunk)
            return jax.tree.map(jnp.add, grad_sum, grads), pieces

        grad_sum, pieces = jax.lax.scan(add_chunk, jax.tree.map(jnp.zeros_like, params), chunks)
        pieces = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1).reshape((size,) + x.shape[2:]),
                              pieces)
        n_usable = jnp.maximum(jnp.sum(pieces["finite"]), 1).astype(jnp.float32)
        return jax.tree.map(lambda g: g / n_usable, grad_sum), pieces

    def train_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        if ema_decay > 0 and state.ema_params is None:
            raise ValueError("train step with ema_decay > 0 on a state without "
                             "ema_params (create_train_state(..., ema=True))")
        batch = _device_view(batch)
        grads, pieces = loss_gradient(state.params, batch)
        metrics = _batch_metrics(pieces, jnp.asarray(batch["sample_valid"], bool))
        grad_norm = optax.tree.norm(grads)
        apply = jnp.isfinite(grad_norm) & (metrics["n_usable"] > 0)
        # Zeros instead of a non-finite gradient: the update is discarded below, and
        # Adam's arithmetic stays free of NaN on the branch that is not taken.
        safe_grads = jax.tree.map(lambda g: jnp.where(apply, g, 0.0), grads)
        updates, new_opt_state = optimizer.update(safe_grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(apply, a, b), new, old)
        ema_params = state.ema_params
        if ema_decay > 0:
            averaged = jax.tree.map(lambda e, p: ema_decay * e + (1 - ema_decay) * p,
                                    ema_params, new_params)
            ema_params = keep(averaged, ema_params)
        state = TrainState(
            step=state.step + 1,
            params=keep(new_params, state.params),
            opt_state=keep(new_opt_state, state.opt_state),
            nonfinite_samples=state.nonfinite_samples + metrics["n_nonfinite"],
            skipped_steps=state.skipped_steps + (~apply).astype(jnp.int32),
            ema_params=ema_params,
        )
        metrics.update(grad_norm=grad_norm, skipped=(~apply).astype(jnp.int32))
        return state, metrics

    return train_step


def make_eval_step(model_config: ModelConfig, rpthres: float) -> Callable[[Any, dict], dict]:
    """The pure `eval_step(params, batch) -> per-sample outputs` of validation.

    Returns (B,) loss, loss_m, loss_or, cls_precision, cls_recall, finite and the
    selected pairs `pair_i3d`, `pair_i2d` (B, S) with `accepted` (B, S): the pairs whose
    classifier probability is above `match_threshold` (the reference's
    `match_probs > sc_thres` cells).
    """
    model = A2GNN(model_config)

    def eval_step(params, batch: dict) -> dict:
        batch = _device_view(batch)
        outputs = model.apply({"params": params}, batch)
        _, pieces = losses.total_loss(outputs, batch, rpthres, model_config.loss_log_eps)
        accepted = outputs["pair_valid"] & (outputs["pair_probs"] > model_config.match_threshold)
        return {"loss": pieces["loss"], "loss_m": pieces["loss_log"],
                "loss_or": pieces["loss_cls"], "cls_precision": pieces["cls_precision"],
                "cls_recall": pieces["cls_recall"], "finite": pieces["finite"],
                "pair_i3d": outputs["pair_i3d"], "pair_i2d": outputs["pair_i2d"],
                "accepted": accepted}

    return eval_step


def compile_train_step(train_step: Callable, mesh: Mesh) -> Callable:
    """`train_step` jitted with the state replicated and the batch split on `data`."""
    return jax.jit(train_step, in_shardings=(replicated(mesh), batch_sharding(mesh)),
                   out_shardings=(replicated(mesh), replicated(mesh)))


def compile_eval_step(eval_step: Callable, mesh: Mesh) -> Callable:
    return jax.jit(eval_step, in_shardings=(replicated(mesh), batch_sharding(mesh)),
                   out_shardings=replicated(mesh))


@functools.lru_cache(maxsize=8)
def compiled_steps(model_config: ModelConfig, optimizer_settings: float | OptimizerSettings,
                   rpthres: float, mesh: Mesh, microbatches: int = 1, ema_decay: float = 0.0
                   ) -> tuple[optax.GradientTransformation, Callable, Callable]:
    """(optimizer, jitted train step, jitted eval step), shared by the `train` calls of
    one process (compiling the network takes tens of seconds on a CPU).

    optimizer_settings: `OptimizerSettings`, or a float: constant-rate Adam."""
    optimizer = make_optimizer(optimizer_settings)
    return (optimizer,
            compile_train_step(make_train_step(model_config, optimizer, rpthres, microbatches,
                                               ema_decay), mesh),
            compile_eval_step(make_eval_step(model_config, rpthres), mesh))
