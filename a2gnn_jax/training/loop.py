"""The loop: `train(config, workdir)`, behind `train.py`, resumable bit for bit from the
latest checkpoint (train state + the loader's position); the parameters it starts from
and its data loaders."""
from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Any, Iterable, Optional, Sequence

import jax
import numpy as np

from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ConfigError, ModelConfig, to_dict
from a2gnn_jax.data.batching import SampleLoader
from a2gnn_jax.data.pipeline import TrainPipeline, process_sum
from a2gnn_jax.data.gomatch_format import SkipCounter
from a2gnn_jax.data.sources import build_source
from a2gnn_jax.experiment import ExperimentConfig, load_experiment
from a2gnn_jax.network.model import init_params
from a2gnn_jax.training.optimizer import OptimizerSettings, learning_rate_schedule
from a2gnn_jax.training.sharding import data_mesh, process_share, replicate, shard_batch
from a2gnn_jax.training.state import (TrainState, checkpoint_tree, create_train_state,
                                      evaluated_params, finite_check)
from a2gnn_jax.training.steps import compiled_steps
from a2gnn_jax.training.validation import (validate, validation_matcher, validation_ranks,
                                           validation_scene_names)
from a2gnn_jax.training.workdir import (CHECKPOINT_DIR, METRICS_FILE, PARAMS_DIR,
                                        ConfigMismatchError, _json_number, append_metrics,
                                        config_differences, prepare_workdir)
from a2gnn_jax.training.distributed import initialize_distributed


class TrainingError(ValueError):
    """The run's settings or data made training fail: its parameters stopped being finite,
    or no step of it trained. Nothing of it is checkpointed or exported (a ValueError, so
    train.py shows it as one line)."""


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


def train(config: ExperimentConfig, workdir: str | pathlib.Path, *, progress: bool = True,
          stop_after: Optional[int] = None, devices: Optional[Iterable] = None,
          deadline: Optional[float] = None, patience: Optional[int] = None,
          validate_start: bool = False) -> TrainResult:
    """Runs (or continues) training in `workdir` up to `config.train.steps`.

    Args:
      config: the resolved experiment config.
      workdir: the work directory (created; see `workdir`'s module doc for its layout).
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
