"""Training: the train state, the jitted train / eval steps, validation, and the loop.

* `TrainState`: step, parameters, Adam state, two counters (samples whose loss was
  not finite, steps skipped for a non-finite gradient) and, with `train.ema_decay`, a
  moving average of the parameters (what validation ranks and the export ships); a
  pytree of arrays only, checkpointed as the dict `checkpoint_tree` makes of it.
* `make_train_step(model_config, optimizer, rpthres)`: the pure
  `train_step(state, batch) -> (state, metrics)` with the reference losses
  (`losses.total_loss`); `compile_train_step` jits it over a `data` mesh (data
  parallelism: the batch is split along its first axis, the state replicated; the loss
  is the mean over the global batch, so any device count gives the same step).
* `validate`: validation loss, classifier precision / recall, and PnP on the predicted
  matches (the reference's `match_probs > 0.5` cells) -> reprojection AUC and pose-error
  quantiles (`metrics.summarize`).
* `train(config, workdir)`: the loop behind `train.py`, resumable bit for bit from the
  latest checkpoint (train state + the loader's position).

Work directory layout:
  config.yaml      the resolved experiment config (a rerun must match it except train.steps)
  checkpoints/     orbax training checkpoints: the latest and the best by train.best_metric
  metrics.jsonl    one JSON object per logged step (appended, never rewritten)
  params/          the best step's parameters, or their moving average with
                   train.ema_decay (`orbax_io.save_params`), for evaluate.py

Its length is the training program of one `train()` call, in the order it runs
(state, steps, validation, checkpoints, the loop); each part is a pure function the
tests call on its own.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import pathlib
import re
import socket
import sys
import time
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Optional, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import yaml
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from a2gnn_jax.network import losses
from a2gnn_jax import metrics as metrics_lib
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ConfigError, ModelConfig, to_dict
from a2gnn_jax.data.batching import SampleLoader
from a2gnn_jax.data.pipeline import TrainPipeline, process_sum
from a2gnn_jax.data.gomatch_format import SkipCounter
from a2gnn_jax.data.sources import build_source
from a2gnn_jax.experiment import ExperimentConfig, load_experiment
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import RECIPES, InferenceRecipe
from a2gnn_jax.network.model import A2GNN, init_params, required_keys

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
PARAMS_DIR = "params"
DATA_AXIS = "data"
# What the jitted steps read of a padded batch (the rest stays on the host).
DEVICE_KEYS = ("pts2d", "color2d", "mask2d", "pts3d", "color3d", "mask3d", "pts3d_world",
               "R", "t", "matches_bin", "sample_valid")


class ConfigMismatchError(ConfigError):
    """A work directory holds a run with a different configuration."""


class TrainingError(ValueError):
    """The run's settings or data made training fail: its parameters stopped being finite,
    or no step of it trained. Nothing of it is checkpointed or exported (a ValueError, so
    train.py shows it as one line)."""


class DistributedStartError(ValueError):
    """The processes of a multi-process run could not be joined (bad, unresolvable or
    unanswering coordinator)."""


# --------------------------------------------------------------------------- state
@flax.struct.dataclass
class TrainState:
    """Everything a step changes. All leaves are arrays (checkpoints: `checkpoint_tree`)."""

    step: jax.Array                # () int32, steps taken (skipped ones included)
    params: Any
    opt_state: Any
    nonfinite_samples: jax.Array   # () int32, samples left out for a non-finite loss
    skipped_steps: jax.Array       # () int32, steps not applied (non-finite gradient)
    ema_params: Any = None         # moving average of params (train.ema_decay > 0), else None


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The optimizer part of `TrainConfig` (hashable: it keys the compiled steps)."""

    optimizer: str = "adam"
    lr: float = 1e-3
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    decay_steps: int = 0
    final_lr_fraction: float = 0.0
    clip_grad_norm: float = 0.0
    anchor_weight: float = 0.0

    @classmethod
    def of(cls, train_config) -> "OptimizerSettings":
        return cls(**{field.name: getattr(train_config, field.name)
                      for field in dataclasses.fields(cls)})


def learning_rate_schedule(settings: OptimizerSettings) -> optax.Schedule:
    """Step -> learning rate: optional linear warm-up, then constant or cosine decay."""
    if settings.lr_schedule == "warmup_cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0, peak_value=settings.lr, warmup_steps=settings.warmup_steps,
            decay_steps=settings.decay_steps,
            end_value=settings.lr * settings.final_lr_fraction)
    if settings.warmup_steps:
        return optax.join_schedules(
            [optax.linear_schedule(0.0, settings.lr, settings.warmup_steps),
             optax.constant_schedule(settings.lr)], [settings.warmup_steps])
    return optax.constant_schedule(settings.lr)


class StartAnchorState(NamedTuple):
    """The parameters a run started from (`pull_toward_start`)."""

    start_params: Any


def pull_toward_start(weight: float) -> optax.GradientTransformation:
    """Adds weight * (params - start) to the updates, start being the parameters the
    state was initialised on: placed before the learning-rate scaling, as AdamW places its
    decay toward zero, it pulls fine-tuned weights back to their warm start (L2-SP, Li et
    al. 2018) by lr * weight of their distance a step, whatever Adam's scaling. The start
    lives in the optimizer state, so checkpoints carry it and a resumed run keeps it."""

    def init(params):
        return StartAnchorState(start_params=jax.tree.map(jnp.array, params))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("pull_toward_start: the update needs the current params")
        pulled = jax.tree.map(lambda u, p, s: u + weight * (p - s),
                              updates, params, state.start_params)
        return pulled, state

    return optax.GradientTransformation(init, update)


def make_optimizer(settings: float | OptimizerSettings) -> optax.GradientTransformation:
    """Adam as the reference (torch defaults: b1 0.9, b2 0.999, eps 1e-8), or plain SGD,
    on the schedule of `settings`, after global-norm clipping when `clip_grad_norm` > 0,
    and with the pull toward the starting weights of `pull_toward_start` when
    `anchor_weight` > 0.

    A bare float is a constant learning rate with Adam (the reference's optimizer exactly).
    """
    if not isinstance(settings, OptimizerSettings):
        return optax.adam(float(settings))
    if settings.lr_schedule == "constant" and not settings.warmup_steps:
        learning_rate = settings.lr
    else:
        learning_rate = learning_rate_schedule(settings)
    if settings.anchor_weight > 0:
        # optax.adam / optax.sgd with the pull between the scaling and the learning rate.
        scaling = [optax.scale_by_adam()] if settings.optimizer == "adam" else []
        step = optax.chain(*scaling, pull_toward_start(settings.anchor_weight),
                           optax.scale_by_learning_rate(learning_rate))
    elif settings.optimizer == "sgd":
        step = optax.sgd(learning_rate)
    else:
        step = optax.adam(learning_rate)
    if settings.clip_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(settings.clip_grad_norm), step)
    return step


def create_train_state(params: Any, optimizer: optax.GradientTransformation,
                       ema: bool = False) -> TrainState:
    """Step 0 at `params`; with `ema` the moving average starts at `params` too (a warm
    start's weights: no bias correction needed)."""
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    zero = jnp.zeros((), jnp.int32)
    return TrainState(step=zero, params=params, opt_state=optimizer.init(params),
                      nonfinite_samples=zero, skipped_steps=zero,
                      ema_params=jax.tree.map(jnp.copy, params) if ema else None)


def checkpoint_tree(state: TrainState) -> dict:
    """The state as checkpoints hold it: a dict of its fields, without `ema_params` when
    the run keeps no average (so checkpoints of such runs keep the layout they had before
    averaging existed, and runs of either kind resume). `TrainState(**tree)` inverts it."""
    return {field.name: getattr(state, field.name) for field in dataclasses.fields(state)
            if getattr(state, field.name) is not None}


def evaluated_params(state: TrainState) -> Any:
    """The parameters that validation ranks and the export ships: the moving average
    when the run keeps one, else the trained parameters."""
    return state.params if state.ema_params is None else state.ema_params


def _tree_all_finite(tree: Any) -> jax.Array:
    """() bool: every entry of every leaf is finite."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves])) if leaves \
        else jnp.asarray(True)


@functools.lru_cache(maxsize=8)
def finite_check(mesh: Mesh) -> Callable[[TrainState], jax.Array]:
    """`check(state) -> () bool`: the parameters (and their moving average) are all
    finite. Jitted, one reduction over the parameters, dispatched after every step and
    read only at log points (no wait on the device in between)."""
    return jax.jit(lambda state: _tree_all_finite((state.params, state.ema_params)),
                   out_shardings=replicated(mesh))


# ---------------------------------------------------------------------------- steps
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


# ----------------------------------------------------------------- data parallelism
def data_mesh(devices: Optional[Iterable] = None) -> Mesh:
    """A 1-D mesh (axis `data`) over `devices` (default: every device of every process,
    process by process, so that each process's devices hold one block of the batch)."""
    if devices is None:
        devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return Mesh(np.asarray(list(devices)), (DATA_AXIS,))


def process_share(mesh: Mesh) -> tuple[int, int]:
    """(share, num_shares): which consecutive block of the batch axis this process's
    devices hold, out of how many equal blocks."""
    devices = list(mesh.devices.flat)
    mine = [position for position, device in enumerate(devices)
            if device.process_index == jax.process_index()]
    if not mine or mine != list(range(mine[0], mine[0] + len(mine))) or \
            len(devices) % len(mine) or mine[0] % len(mine):
        raise ValueError(f"data mesh: this process's devices sit at positions {mine} of "
                         f"{len(devices)}; expected one aligned consecutive block")
    return mine[0] // len(mine), len(devices) // len(mine)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh,
                keys: Iterable[str] = DEVICE_KEYS, *, process_local: bool = False) -> dict:
    """Global arrays split along the batch axis over the mesh.

    process_local=False: `batch` is the whole global batch (every process holds it) and
    each process contributes the slices its own devices hold. True: `batch` is this
    process's block only (`process_share`; the training pipeline's share), assembled
    with the other processes' blocks into the global array.
    """
    sharding = batch_sharding(mesh)
    num_shares = process_share(mesh)[1] if process_local else 1
    out = {}
    for key in keys:
        array = np.asarray(batch[key])
        global_shape = (array.shape[0] * num_shares,) + array.shape[1:]
        if global_shape[0] % mesh.size:
            raise ValueError(f"batch of {global_shape[0]} samples cannot be split over "
                             f"{mesh.size} devices; choose a batch size divisible by it")
        if process_local:
            out[key] = jax.make_array_from_process_local_data(sharding, array, global_shape)
        else:
            out[key] = jax.make_array_from_callback(array.shape, sharding,
                                                    lambda index, a=array: a[index])
    return out


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, replicated(mesh))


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


# ----------------------------------------------------------------------- validation
def _sample_record(batch: Mapping[str, np.ndarray], out: Mapping[str, np.ndarray], b: int,
                   solution: solve.Solution, n_matches: int, scene: str = "val") -> dict:
    n, m = int(batch["mask3d"][b].sum()), int(batch["mask2d"][b].sum())
    gt_i3d, gt_i2d = np.nonzero(batch["matches_bin"][b, :n, :m])
    record = {"name": str(int(batch["index"][b])), "scene": scene, "success": solution.success,
              "R_err": None, "t_err": None, "reproj_err_px": math.inf, "n2d": m, "n3d": n,
              "n_gt": len(gt_i3d), "n_matches": n_matches}
    if solution.success:
        R_gt, t_gt = batch["R"][b], batch["t"][b]
        record["R_err"] = float(metrics_lib.rotation_error_deg(R_gt, solution.R))
        record["t_err"] = float(metrics_lib.translation_error(t_gt, solution.t))
        if len(gt_i3d):
            record["reproj_err_px"] = metrics_lib.mean_reprojection_error_px(
                batch["pts2d_pix"][b, gt_i2d], batch["pts3d_world"][b, gt_i3d],
                batch["K"][b], solution.R, solution.t)
    return record


def _accepted_matches(out: Mapping[str, np.ndarray], b: int) -> tuple[np.ndarray, np.ndarray]:
    """(i3d, i2d) of the accepted pairs, row-major over (3D, 2D) as the reference's
    `torch.where` (RANSAC's sampling depends on the order)."""
    keep = out["accepted"][b]
    i3d, i2d = out["pair_i3d"][b][keep], out["pair_i2d"][b][keep]
    order = np.lexsort((i2d, i3d))
    return i3d[order], i2d[order]


def validation_matcher(model_config: ModelConfig, rolls_deg: Sequence[float] = (),
                       prune_query: int = 0) -> Optional[Callable[[Any, Mapping], np.ndarray]]:
    """Validation's test-time passes as evaluate.py runs them (`evaluation.match_with_rolls`:
    one pass per roll angle, each followed by one on the query pruned to `prune_query`
    keypoints, the accepted cells united): `(params, host batch) -> (B, N, M)` accepted
    cells. None when neither is asked for: validation then takes the eval step's pairs."""
    if not rolls_deg and not prune_query:
        return None
    # Deferred: the evaluation package (tables, plots) loads only when validation needs it.
    from a2gnn_jax.evaluation.matchers import match_with_rolls
    module = A2GNN(model_config)
    keys = required_keys(model_config)
    forward = jax.jit(lambda params, inputs: match_with_rolls(
        module, params, inputs, None, tuple(rolls_deg), model_config.match_threshold,
        prune_query)[0])

    def accepted_cells(params, batch: Mapping) -> np.ndarray:
        return np.asarray(forward(params, {key: np.asarray(batch[key]) for key in keys}))

    return accepted_cells


def validate(eval_step: Callable, params: Any, batches: Iterable[Mapping[str, np.ndarray]],
             mesh: Mesh, pose_threads: int = 2,
             scene_of: Optional[Callable[[int], str]] = None,
             rank_of: Optional[Callable[[int], int]] = None,
             recipe: InferenceRecipe = RECIPES["reference"],
             matcher: Optional[Callable[[Any, Mapping], np.ndarray]] = None) -> dict:
    """Validation metrics over padded host batches (with `pts2d_pix`, `K`, `index`).

    Returns val_loss, val_loss_m, val_loss_or, val_cls_precision, val_cls_recall (means
    over the samples with a finite loss), val_auc_{1,5,10}px (percent), val_R_err_q{25,
    50,75} (deg), val_t_err_q{25,50,75}, val_failed, val_n_queries, val_n_nonfinite,
    val_match_precision (the share of accepted matches that are ground-truth pairs; per
    scene as val_match_precision_<scene> with two or more scenes).
    With `scene_of` (sample index -> validation scene) naming two or more scenes, also
    val_auc_5px_<scene> per scene and val_scene_mean_auc_5px, their mean (every scene
    counts the same, however many queries it has). With `rank_of` (sample index -> the
    retrieval rank of its entry) giving ranks above 1, also val_protocol_auc_5px_<scene>
    and val_protocol_scene_mean_auc_5px over the rank-1 samples alone (evaluate.py's
    top-1 protocol). `recipe`: the poses are solved by the one solve path
    (`inference.solve`) with its PnP-RANSAC (`TrainConfig.validation_inference`), every
    pose scored, unrefined unless the recipe refines. `matcher`
    (`validation_matcher`: evaluate.py's --query-rolls / --prune-query): the matches are
    its accepted cells instead of the eval step's pairs; the losses and classifier
    figures stay the plain pass's; PnP runs on the original bearing vectors.
    """
    sums = {key: 0.0 for key in ("loss", "loss_m", "loss_or", "cls_precision", "cls_recall")}
    n_finite = n_nonfinite = 0
    futures = []
    ransac, refinement = recipe.ransac(), solve.refinement_of(recipe)
    with concurrent.futures.ThreadPoolExecutor(pose_threads, thread_name_prefix="pnp") as pool:
        for batch in batches:
            out = jax.device_get(eval_step(params, shard_batch(batch, mesh)))
            cells = None if matcher is None else matcher(params, batch)
            valid = np.asarray(batch["sample_valid"], bool)
            finite = np.asarray(out["finite"], bool)
            for key in sums:
                sums[key] += float(np.sum(np.where(finite, out[key], 0.0)))
            n_finite += int(finite.sum())
            n_nonfinite += int((valid & ~finite).sum())
            for b in np.flatnonzero(valid):
                if cells is None:
                    n_pad, m_pad = np.shape(batch["matches_bin"])[1:]
                    sample_cells = np.zeros((n_pad - 1, m_pad - 1), bool)
                    sample_cells[_accepted_matches(out, b)] = True
                else:
                    sample_cells = np.asarray(cells[b], bool)
                i3d, i2d = np.nonzero(sample_cells)   # row-major: the order RANSAC sees
                n_correct = int(np.asarray(batch["matches_bin"])[b, i3d, i2d].sum())
                future = pool.submit(solve.solve, batch["pts2d"][b], batch["pts3d_world"][b],
                                     [solve.MatchSet("", (0,), sample_cells)], ransac, refinement)
                futures.append((batch, out, b, future, len(i3d), n_correct))
        records = [dict(_sample_record(batch, out, b, future.result(), n_matches,
                                       scene_of(int(batch["index"][b])) if scene_of else "val"),
                        n_correct=n_correct)
                   for batch, out, b, future, n_matches, n_correct in futures]
        ranks = [rank_of(int(batch["index"][b])) if rank_of else 1
                 for batch, _, b, *_ in futures]
    row = {f"val_{key}": value / max(n_finite, 1) for key, value in sums.items()}
    if n_finite == 0:
        row["val_loss"] = math.inf
    summary = metrics_lib.summarize(records)
    for threshold, value in summary["auc_px"].items():
        row[f"val_auc_{threshold}px"] = value
    for name, key in (("R_err", "rot_err_deg_q"), ("t_err", "trans_err_q")):
        for quantile, value in zip((25, 50, 75), summary[key]):
            row[f"val_{name}_q{quantile}"] = value
    row.update(val_failed=summary["failed"], val_n_queries=summary["n_queries"],
               val_n_nonfinite=n_nonfinite)
    scenes = sorted({record["scene"] for record in records})

    def match_precision(chosen: list) -> float:
        # Accepted matches that are ground-truth pairs: what RANSAC has to work with,
        # steadier than the AUC, which turns on a few queries.
        return (sum(r["n_correct"] for r in chosen) / max(sum(r["n_matches"] for r in chosen), 1))

    def per_scene_auc(prefix: str, chosen: list) -> None:
        aucs = [metrics_lib.summarize([r for r in chosen if r["scene"] == scene])[
            "auc_px"]["5"] for scene in scenes]
        row.update({f"{prefix}auc_5px_{scene}": value for scene, value in zip(scenes, aucs)})
        row[f"{prefix}scene_mean_auc_5px"] = float(np.mean(aucs))

    row["val_match_precision"] = match_precision(records)
    if len(scenes) > 1:
        row.update({f"val_match_precision_{scene}": match_precision(
            [r for r in records if r["scene"] == scene]) for scene in scenes})
        per_scene_auc("val_", records)
    if any(rank > 1 for rank in ranks):
        per_scene_auc("val_protocol_",
                      [record for record, rank in zip(records, ranks) if rank == 1])
    return row


def validation_scene_names(source, source_configs: Sequence) -> Callable[[int], str]:
    """Sample index of the validation source -> the name of its `data.val` entry: its
    `name` where set (entries sharing a name pool into one scene), else its dataset (or
    "synthetic") with the entry's position appended where such names repeat."""
    defaults = [config.dataset or config.kind for config in source_configs]
    unnamed = [default for config, default in zip(source_configs, defaults) if not config.name]
    names = [config.name or (f"{default}{position}" if unnamed.count(default) > 1
                             else default)
             for position, (config, default) in enumerate(zip(source_configs, defaults))]
    return _per_entry(source, names)


def validation_ranks(source, source_configs: Sequence) -> Callable[[int], int]:
    """Sample index of the validation source -> the retrieval rank of its `data.val` entry."""
    return _per_entry(source, [config.retrieval_rank for config in source_configs])


def _per_entry(source, values: Sequence) -> Callable[[int], Any]:
    """Sample index -> the value of the `data.val` entry it comes from (a single entry's
    source has no `locate`)."""
    if not hasattr(source, "locate"):
        return lambda index: values[0]
    return lambda index: values[source.locate(index)[0]]


# ---------------------------------------------------------------------- work directory
def _flatten(tree: Any, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        flat = {}
        for key, value in tree.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat
    return {prefix[:-1]: tree}


def config_differences(saved: dict, current: dict, ignore: Iterable[str] = ("train.steps",)
                       ) -> list[str]:
    """'key: saved X, now Y' for every dotted key whose value differs."""
    saved, current = _flatten(saved), _flatten(current)
    ignored = set(ignore)
    lines = []
    for key in sorted(set(saved) | set(current)):
        if key in ignored:
            continue
        before, after = saved.get(key, "<absent>"), current.get(key, "<absent>")
        if before != after:
            lines.append(f"{key}: saved {before!r}, now {after!r}")
    return lines


def prepare_workdir(workdir: pathlib.Path, config: ExperimentConfig) -> None:
    """Readies DIR for `config`: a resumed run, or a fresh one; writes DIR/config.yaml.

    A directory with a training checkpoint resumes: its config.yaml must match `config`
    (only train.steps may differ), and a partial last line of metrics.jsonl (what a kill
    during an append leaves) is trimmed. A directory without one is fresh, whatever an
    earlier start that failed before its first checkpoint left there: its config.yaml is
    replaced and its metrics.jsonl kept aside as metrics.jsonl.stale.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / CONFIG_FILE
    current = to_dict(config)
    metrics_path = workdir / METRICS_FILE
    resuming = _has_checkpoint(workdir / CHECKPOINT_DIR)
    if resuming and path.exists():
        # Through the dataclasses, so a file from an older field set compares by value.
        saved = to_dict(load_experiment(path))
        differences = config_differences(saved, current)
        if differences:
            raise ConfigMismatchError(
                f"{path}: the work directory holds a run with another configuration; only "
                f"train.steps may change when continuing it. Differences: "
                + "; ".join(differences) + ". Use a new --workdir, or the saved settings.")
    if resuming:
        _trim_partial_last_line(metrics_path)
    elif metrics_path.exists():
        os.replace(metrics_path, metrics_path.with_name(METRICS_FILE + ".stale"))
    staging = path.with_name(f".{CONFIG_FILE}.tmp")
    staging.write_text(yaml.safe_dump(current, sort_keys=False))
    os.replace(staging, path)


def _has_checkpoint(checkpoint_dir: pathlib.Path) -> bool:
    """Whether orbax finished a step there (a step's folder is named by its number)."""
    return checkpoint_dir.is_dir() and any(
        entry.is_dir() and entry.name.isdigit() for entry in checkpoint_dir.iterdir())


def _trim_partial_last_line(path: pathlib.Path) -> None:
    """Cuts an unterminated last line off a metrics.jsonl; refuses a corrupt complete one
    now, before training, rather than at the end of the run."""
    if not path.exists():
        return
    data = path.read_bytes()
    complete = data[:data.rfind(b"\n") + 1]
    for number, line in enumerate(complete.decode("utf-8", "replace").splitlines(), 1):
        try:
            json.loads(line) if line.strip() else None
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{number}: not a JSON object ({err}); remove or fix "
                             "the line to resume") from err
    if len(complete) < len(data):
        with path.open("r+b") as handle:
            handle.truncate(len(complete))


def append_metrics(path: pathlib.Path, row: dict) -> None:
    """Appends one JSON line with a single write (O_APPEND): a kill leaves whole lines, or
    at worst an unterminated last one, which a resume trims."""
    line = (json.dumps(row, allow_nan=True) + "\n").encode()
    descriptor = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        written = 0
        while written < len(line):
            written += os.write(descriptor, line[written:])
    finally:
        os.close(descriptor)


def _json_number(value):
    value = np.asarray(value).item() if isinstance(value, (np.generic, np.ndarray, jax.Array)) \
        else value
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else value
    return value


# ------------------------------------------------------------------------------ loop
@dataclasses.dataclass
class TrainResult:
    """What `train` did: the final step, the best step and its metric, the params dir."""

    step: int
    best_step: Optional[int]
    best_metric: Optional[float]
    params_dir: Optional[pathlib.Path]
    last_row: dict
    # Why the loop ended before train.steps: "deadline" (out of time), "patience" (no
    # better validation for that many validations); "" when it ran them all.
    stopped: str = ""


# `model.init_params` jits a fresh function at every call (a recompile); this one keeps
# its compiled init per model config, so repeated or resumed `train` calls compile it once.
_compiled_init = jax.jit(init_params, static_argnums=0)


def fresh_params(model_config: ModelConfig, seed: int) -> Any:
    """`model.init_params(model_config, PRNGKey(seed))`, compiled once per model config."""
    return _compiled_init(model_config, jax.random.PRNGKey(seed))


def initial_params(config: ExperimentConfig) -> Any:
    """Fresh parameters (seed `train.seed`) or those of `train.init_from`."""
    fresh = fresh_params(config.model, config.train.seed)
    if not config.train.init_from:
        return fresh
    from a2gnn_jax.convert import load_any_checkpoint
    params, loaded_config = load_any_checkpoint(config.train.init_from)
    if loaded_config.architecture() != config.model.architecture():   # not compute_dtype
        differences = config_differences(to_dict(loaded_config), to_dict(config.model))
        raise ConfigMismatchError(f"train.init_from={config.train.init_from}: its model config "
                                  f"differs from this run's: " + "; ".join(differences))
    fresh_shapes = jax.tree.map(np.shape, fresh)
    loaded_shapes = jax.tree.map(np.shape, params)
    if fresh_shapes != loaded_shapes:
        raise ConfigMismatchError(f"train.init_from={config.train.init_from}: its parameter "
                                  "tree does not match the model's (names or shapes)")
    return params


def make_loaders(config: ExperimentConfig, mesh_size: int, share: int = 0,
                 num_shares: int = 1) -> tuple[TrainPipeline, SampleLoader]:
    """The training pipeline (endless, shuffled; this process's `share` of each global
    batch out of `num_shares`) and the validation loader (one pass, whole batches: every
    process validates on all of it)."""
    data, train_config = config.data, config.train
    for name, size in (("train.batch_size", train_config.batch_size),
                       ("train.val_batch_size", train_config.val_batch_size)):
        if size % mesh_size:
            raise ConfigError(f"{name}={size} is not divisible by the {mesh_size} devices")
    per_device = train_config.batch_size // mesh_size
    if per_device % train_config.microbatches:
        raise ConfigError(f"train.microbatches={train_config.microbatches} does not divide the "
                          f"{per_device} samples per device (train.batch_size="
                          f"{train_config.batch_size} over {mesh_size} devices)")
    train_source = build_source(data.train, data, "train", seed=train_config.seed,
                                num_samples=data.train_samples or None, where="data.train")
    val_source = build_source(data.val, data, "eval", seed=train_config.seed, where="data.val")
    train_loader = TrainPipeline(train_source, train_config.batch_size, train_config.seed,
                                 share=share, num_shares=num_shares, shuffle=True,
                                 drop_last=True, buckets=data.buckets, prefetch=data.prefetch,
                                 skipped=SkipCounter())
    val_loader = SampleLoader(val_source, train_config.val_batch_size or train_config.batch_size,
                              train_config.seed + 1, shuffle=False, drop_last=False,
                              num_epochs=1, buckets=data.val_buckets, prefetch=data.prefetch,
                              skipped=SkipCounter())
    return train_loader, val_loader


def _progress(total: int, initial: int, enabled: bool):
    import tqdm
    return tqdm.tqdm(total=total, initial=initial, disable=not enabled, unit="step",
                     dynamic_ncols=True)


DEFAULT_DISTRIBUTED_TIMEOUT_S = 60   # how long process start-up waits for the others
# HOST:PORT, HOST a name, an IPv4 address or a bracketed IPv6 address.
_COORDINATOR = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9._-]*[A-Za-z0-9])?)"
                          r":([0-9]{1,5})")


def parse_coordinator(address: str, name: str = "--coordinator") -> tuple[str, int]:
    """(host, port) of a coordinator address HOST:PORT; a ConfigError naming `name` and
    the address when it is malformed or its port is outside 1..65535."""
    match = _COORDINATOR.fullmatch(address) if isinstance(address, str) else None
    if match is None or not 1 <= int(match.group(2)) <= 65535:
        raise ConfigError(f"{name}={address!r}: expected HOST:PORT with a port in 1..65535 "
                          "(10.0.0.1:8476, node0:8476, [::1]:8476)")
    return match.group(1).strip("[]"), int(match.group(2))


def _wait_for_coordinator(host: str, port: int, address: str, timeout_s: float) -> None:
    """Returns once something accepts TCP connections at host:port (process 0's
    coordination service); DistributedStartError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, remaining))):
                return
        except OSError as error:
            if time.monotonic() + 0.25 >= deadline:
                raise DistributedStartError(
                    f"--coordinator={address}: nothing answered there within {timeout_s:g} s "
                    f"({error}); process 0 serves it: is it running, and is the address "
                    "reachable from this host? (--distributed-timeout sets the wait)") from None
            time.sleep(0.25)


def initialize_distributed(coordinator: Optional[str] = None,
                           num_processes: Optional[int] = None,
                           process_id: Optional[int] = None,
                           timeout_s: int = DEFAULT_DISTRIBUTED_TIMEOUT_S) -> None:
    """Joins JAX's multi-process runtime (call before anything touches a device).

    With all three arguments: the coordinator's HOST:PORT (process 0 serves it), the
    number of processes and this one's id; with none: what `jax.distributed.initialize`
    finds in the environment (SLURM, Open MPI, Kubernetes, Cloud TPU, or JAX_COORDINATOR_
    ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID). CPU collectives (used when the devices
    are CPUs, as in the tests) go through gloo.

    Fails fast: a malformed address is a ConfigError and an unresolvable host a
    DistributedStartError at once; a line on stderr names the coordinator waited for; a
    process other than 0 gives up with a DistributedStartError when nothing answers at
    the address within `timeout_s` seconds; and every process then waits at most
    `timeout_s` for the others to join (past it JAX ends the process with its own message).
    """
    given = [value is not None for value in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise ConfigError("--coordinator, --num-processes and --process-id go together "
                          f"(got coordinator={coordinator!r}, num_processes={num_processes!r}, "
                          f"process_id={process_id!r})")
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, int) or timeout_s < 1:
        raise ConfigError(f"--distributed-timeout={timeout_s!r}: expected an integer number of "
                          "seconds >= 1")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id={process_id}: expected 0..{num_processes - 1}")
    name, address = "--coordinator", coordinator
    if address is None and os.environ.get("JAX_COORDINATOR_ADDRESS"):
        name, address = "JAX_COORDINATOR_ADDRESS", os.environ["JAX_COORDINATOR_ADDRESS"]
    if address is not None:
        host, port = parse_coordinator(address, name)
        try:
            socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as error:
            raise DistributedStartError(f"{name}={address}: cannot resolve the host {host!r} "
                                        f"({error})") from None
    who = (f"process {process_id} of {num_processes}" if process_id is not None
           else "this process")
    where = (f"the coordinator at {address}" if address is not None
             else "the processes the cluster's environment describes")
    serving = " (served by this process)" if process_id == 0 else ""
    print(f"{who}: waiting up to {timeout_s} s for {where}{serving}", file=sys.stderr,
          flush=True)
    if coordinator is not None and process_id != 0:
        _wait_for_coordinator(host, port, coordinator, timeout_s)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, initialization_timeout=timeout_s)


def train(config: ExperimentConfig, workdir: str | pathlib.Path, *, progress: bool = True,
          stop_after: Optional[int] = None, devices: Optional[Iterable] = None,
          deadline: Optional[float] = None, patience: Optional[int] = None,
          validate_start: bool = False) -> TrainResult:
    """Runs (or continues) training in `workdir` up to `config.train.steps`.

    Args:
      config: the resolved experiment config.
      workdir: the work directory (created; see the module doc for its layout).
      progress: show a tqdm bar with loss and steps/s.
      stop_after: return after this step as if killed there (after its checkpoint
        when it is a validation step), without the final validation or params export.
      devices: the devices of the data mesh (default: all).
      deadline: a `time.monotonic()` time: the first step that ends past it is the last
        (validated, checkpointed and exported as the last step of train.steps is).
      patience: stop after this many validations in a row without a better
        train.best_metric than the best so far (early stopping).
      validate_start: a fresh run first validates the parameters it starts from and
        checkpoints them as step 0, so they compete for the best checkpoint (what a
        fine-tune that does not help ends with).
    """
    if patience is not None and patience < 1:
        raise ValueError(f"train: patience must be >= 1, got {patience}")
    train_config = config.train
    if train_config.distributed and not jax.distributed.is_initialized():
        initialize_distributed()   # from the cluster's environment variables
    workdir = pathlib.Path(workdir)
    is_main = jax.process_index() == 0
    if is_main:
        prepare_workdir(workdir, config)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("a2gnn prepare_workdir")
    mesh = data_mesh(devices)
    train_loader, val_loader = make_loaders(config, mesh.size, *process_share(mesh))
    optimizer_settings = OptimizerSettings.of(train_config)
    optimizer, train_step, eval_step = compiled_steps(config.model, optimizer_settings,
                                                      train_config.rpthres, mesh,
                                                      train_config.microbatches,
                                                      train_config.ema_decay)
    schedule = learning_rate_schedule(optimizer_settings)

    state = replicate(create_train_state(initial_params(config), optimizer,
                                         ema=train_config.ema_decay > 0), mesh)
    manager = orbax_io.make_checkpoint_manager(
        workdir / CHECKPOINT_DIR, keep_best_metric=train_config.best_metric,
        best_mode=train_config.best_mode,
        max_to_keep=train_config.keep_checkpoints)
    metrics_path = workdir / METRICS_FILE
    bad_samples = 0
    try:
        restored = orbax_io.restore_latest(manager, checkpoint_tree(state))
        if restored is not None:
            _, tree, data_state = restored
            state = TrainState(**tree)
            train_loader.restore(data_state["loader"])
            bad_samples = int(data_state.get("bad_samples", 0))
        start = int(jax.device_get(state.step))
        val_batches: Optional[list] = None
        val_recipe = train_config.validation_inference()
        val_matcher = validation_matcher(config.model, val_recipe.query_rolls,
                                         val_recipe.prune_query)

        def run_validation() -> dict:
            nonlocal val_batches
            if val_batches is None:
                val_batches = list(val_loader)   # built once, reused at every validation
            return validate(eval_step, evaluated_params(state), val_batches, mesh,
                            train_config.pose_threads,
                            validation_scene_names(val_loader.source, config.data.val),
                            validation_ranks(val_loader.source, config.data.val),
                            val_recipe, val_matcher)

        total = train_config.steps
        last_row: dict = {}
        stopped = ""
        sign = 1.0 if train_config.best_mode == "max" else -1.0
        best_rank, since_best = -math.inf, 0    # sign * rank value, validations since
        if validate_start and start == 0 and manager.latest_step() is None:
            last_row = {"step": 0, **{key: _json_number(value)
                                      for key, value in run_validation().items()}}
            best_rank = sign * _rank_value(last_row, train_config)
            orbax_io.save_train_state(manager, 0, checkpoint_tree(state),
                                      {"loader": train_loader.state(), "bad_samples": 0},
                                      metrics={train_config.best_metric:
                                               _rank_value(last_row, train_config)})
            if is_main:
                append_metrics(metrics_path, last_row)
        elif start > 0 and patience is not None:
            best_rank = _best_logged(metrics_path, train_config, start)
        bar = _progress(total, start, progress and is_main)
        batches = iter(train_loader)
        window_start, window_steps = time.perf_counter(), 0
        all_finite = finite_check(mesh)
        unchecked: list = []   # (step, the device's finite flag) since the last log point
        try:
            for step in range(start + 1, total + 1):
                host_batch = next(batches)
                state, step_metrics = train_step(
                    state, shard_batch(host_batch, mesh, process_local=True))
                unchecked.append((step, all_finite(state)))
                window_steps += 1
                bar.update(1)
                out_of_time = deadline is not None and time.monotonic() >= deadline
                is_last = step == total or out_of_time
                if out_of_time and step < total:
                    stopped = "deadline"
                evaluate = step % train_config.eval_every == 0 or is_last
                if step % train_config.log_every == 0 or is_last or evaluate:
                    # Before anything is logged, validated or checkpointed.
                    _stop_on_nonfinite(unchecked, manager)
                    unchecked = []
                    skipped_steps = int(jax.device_get(state.skipped_steps))
                    if evaluate and skipped_steps == step:
                        raise TrainingError(
                            f"train: every step so far ({step}) was skipped, no batch had "
                            "a sample with a finite loss and gradient (check data.npts, "
                            "data.outlier_rate, train.rpthres and the data); the parameters "
                            "are the untrained ones, nothing was checkpointed or exported")
                    values = {key: _json_number(value)
                              for key, value in jax.device_get(step_metrics).items()}
                    now = time.perf_counter()
                    row = {"step": step, **values, "lr": float(schedule(step - 1)),
                           "steps_per_s": window_steps / max(now - window_start, 1e-9),
                           "nonfinite_samples": int(jax.device_get(state.nonfinite_samples)),
                           "skipped_steps": skipped_steps,
                           "bad_samples": bad_samples + int(process_sum(
                               np.array([train_loader.skipped.total]))[0])}
                    window_start, window_steps = now, 0
                    bar.set_postfix(loss=f"{row['loss']:.4f}",
                                    steps_per_s=f"{row['steps_per_s']:.2f}")
                    if evaluate:
                        row.update({key: _json_number(value)
                                    for key, value in run_validation().items()})
                        data_state = {"loader": train_loader.state(),
                                      "bad_samples": row["bad_samples"]}
                        orbax_io.save_train_state(manager, step, checkpoint_tree(state),
                                                  data_state,
                                                  metrics={train_config.best_metric:
                                                           _rank_value(row, train_config)})
                        window_start = time.perf_counter()   # steps/s counts training only
                        rank = sign * _rank_value(row, train_config)
                        best_rank, since_best = ((rank, 0) if rank > best_rank
                                                 else (best_rank, since_best + 1))
                        if patience is not None and since_best >= patience and not is_last:
                            stopped, is_last = "patience", True
                    if is_main:
                        append_metrics(metrics_path, row)
                    last_row = row
                if stop_after is not None and step >= stop_after:
                    manager.wait_until_finished()
                    return TrainResult(step, None, None, None, last_row)
                if is_last:
                    break
        finally:
            bar.close()
            if hasattr(batches, "close"):
                batches.close()
        manager.wait_until_finished()
        final_step = int(jax.device_get(state.step))
        best_step = manager.best_step()
        params_dir = None
        best_value = None
        if best_step is not None:
            best_tree, _ = orbax_io.restore_step(manager, best_step, checkpoint_tree(state))
            best_state = TrainState(**best_tree)
            best_value = _logged_metric(metrics_path, best_step, train_config.best_metric)
            if is_main:
                params_dir = orbax_io.save_params(
                    workdir / PARAMS_DIR, jax.device_get(evaluated_params(best_state)),
                    config.model,
                    extra={"step": best_step, train_config.best_metric: best_value,
                           "config": to_dict(config)}, overwrite=True)
        return TrainResult(final_step, best_step, best_value, params_dir, last_row, stopped)
    finally:
        manager.close()


def _best_logged(metrics_path: pathlib.Path, train_config, before: int) -> float:
    """sign * the best train.best_metric logged up to step `before` (a resumed run's
    patience compares with it); -inf when none was."""
    from a2gnn_jax.plot import read_metrics
    sign = 1.0 if train_config.best_mode == "max" else -1.0
    values = [sign * _rank_value(row, train_config) for row in
              (read_metrics(metrics_path) if metrics_path.exists() else [])
              if row["step"] <= before and train_config.best_metric in row]
    return max(values, default=-math.inf)


def _stop_on_nonfinite(unchecked: Sequence[tuple[int, jax.Array]], manager) -> None:
    """Raises TrainingError naming the first step of `unchecked` ((step, finite flag)
    pairs) after which the parameters were not finite."""
    flags = jax.device_get([flag for _, flag in unchecked])
    for (step, _), finite in zip(unchecked, flags):
        if not bool(finite):
            manager.wait_until_finished()
            last = manager.latest_step()
            kept = (f"the last checkpoint (step {last}) holds finite parameters" if last
                    is not None else "no checkpoint was written")
            raise TrainingError(
                f"train step {step}: the parameters are no longer finite (NaN or inf); "
                f"training stopped, {kept} and nothing was exported (lower train.lr, or "
                "check train.clip_grad_norm and the data)")


def _rank_value(row: dict, train_config) -> float:
    """The checkpoint's ranking value; a missing number (no successful pose) ranks last."""
    name = train_config.best_metric
    if name not in row:
        raise ConfigError(f"train.best_metric={name!r} is not a validation metric; have "
                          f"{sorted(key for key in row if key.startswith('val_'))}")
    value = row[name]
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return math.inf if train_config.best_mode == "min" else -math.inf


def _logged_metric(metrics_path: pathlib.Path, step: int, name: str) -> Optional[float]:
    """The value of `name` logged at `step` (the last row for it), or None."""
    from a2gnn_jax.plot import read_metrics
    if not metrics_path.exists():
        return None
    for row in read_metrics(metrics_path):
        if row["step"] == step and isinstance(row.get(name), (int, float)):
            return float(row[name])
    return None


def train_from_files(config_path: str | pathlib.Path, workdir: str | pathlib.Path,
                     overrides: Iterable[str] = (), **kwargs) -> TrainResult:
    """`train` on `load_experiment(config_path, overrides)` (what train.py runs)."""
    return train(load_experiment(config_path, list(overrides)), workdir, **kwargs)
