"""Training: the train state, the jitted train / eval steps, validation, and the loop.

One module per part of the training program of one `train()` call, in the order it runs
(imports run one way, down this list: a module imports only modules above it):

- `optimizer`: `OptimizerSettings` (the optimizer part of `TrainConfig`),
  `learning_rate_schedule`, `pull_toward_start` (the pull toward the starting weights)
  and `make_optimizer`;
- `sharding`: data parallelism over a 1-D `data` mesh (`data_mesh`, `process_share`,
  `shard_batch`, `replicate`) and `DEVICE_KEYS`, what the jitted steps read of a batch;
- `state`: `TrainState`: step, parameters, Adam state, two counters (samples whose loss
  was not finite, steps skipped for a non-finite gradient) and, with `train.ema_decay`, a
  moving average of the parameters (what validation ranks and the export ships); a
  pytree of arrays only, checkpointed as the dict `checkpoint_tree` makes of it;
  `create_train_state`, `evaluated_params` and the finiteness check `finite_check`;
- `steps`: `make_train_step(model_config, optimizer, rpthres)`: the pure
  `train_step(state, batch) -> (state, metrics)` with the reference losses
  (`losses.total_loss`); `compile_train_step` jits it over a `data` mesh (data
  parallelism: the batch is split along its first axis, the state replicated; the loss
  is the mean over the global batch, so any device count gives the same step);
  `make_eval_step`, `compile_eval_step` and `compiled_steps`;
- `validation`: `validate`: validation loss, classifier precision / recall, and PnP on
  the predicted matches (the reference's `match_probs > 0.5` cells) -> reprojection AUC
  and pose-error quantiles (`metrics.summarize`); `validation_matcher`,
  `validation_scene_names`, `validation_ranks`;
- `workdir`: the work directory (its module doc gives the layout: config.yaml,
  checkpoints/, metrics.jsonl, params/): `prepare_workdir`, `config_differences`,
  `ConfigMismatchError` and the metrics log (`append_metrics`);
- `distributed`: multi-process start-up (`parse_coordinator`, `initialize_distributed`,
  `DistributedStartError`);
- `loop`: `train(config, workdir)`: the loop behind `train.py`, resumable bit for bit
  from the latest checkpoint (train state + the loader's position); `train_from_files`,
  `TrainResult`, `TrainingError`, its parameters (`initial_params`, `fresh_params`) and
  loaders (`make_loaders`).

Each part is a pure function the tests call on its own. The public names of the eight are
re-exported here, so `training.train` and `from a2gnn_jax.training import TrainState`
work; private helpers stay in their module (`training.workdir._json_number`). A re-export
is a second reference: to monkeypatch a name, patch the module that reads it
(`training.loop.compiled_steps`, which `train` calls), not this package.
"""
from a2gnn_jax.training.optimizer import (OptimizerSettings, StartAnchorState,
                                          learning_rate_schedule, make_optimizer,
                                          pull_toward_start)
from a2gnn_jax.training.sharding import (DATA_AXIS, DEVICE_KEYS, batch_sharding, data_mesh,
                                         process_share, replicate, replicated, shard_batch)
from a2gnn_jax.training.state import (TrainState, checkpoint_tree, create_train_state,
                                      evaluated_params, finite_check)
from a2gnn_jax.training.steps import (compile_eval_step, compile_train_step, compiled_steps,
                                      make_eval_step, make_train_step)
from a2gnn_jax.training.validation import (validate, validation_matcher, validation_ranks,
                                           validation_scene_names)
from a2gnn_jax.training.workdir import (CHECKPOINT_DIR, CONFIG_FILE, METRICS_FILE, PARAMS_DIR,
                                        ConfigMismatchError, append_metrics,
                                        config_differences, prepare_workdir)
from a2gnn_jax.training.distributed import (DEFAULT_DISTRIBUTED_TIMEOUT_S,
                                            DistributedStartError, initialize_distributed,
                                            parse_coordinator)
from a2gnn_jax.training.loop import (TrainingError, TrainResult, fresh_params, initial_params,
                                     make_loaders, train, train_from_files)

__all__ = [
    # optimizer
    "OptimizerSettings", "StartAnchorState", "learning_rate_schedule", "make_optimizer",
    "pull_toward_start",
    # sharding
    "DATA_AXIS", "DEVICE_KEYS", "batch_sharding", "data_mesh", "process_share", "replicate",
    "replicated", "shard_batch",
    # state
    "TrainState", "checkpoint_tree", "create_train_state", "evaluated_params", "finite_check",
    # steps
    "compile_eval_step", "compile_train_step", "compiled_steps", "make_eval_step",
    "make_train_step",
    # validation
    "validate", "validation_matcher", "validation_ranks", "validation_scene_names",
    # workdir
    "CHECKPOINT_DIR", "CONFIG_FILE", "METRICS_FILE", "PARAMS_DIR", "ConfigMismatchError",
    "append_metrics", "config_differences", "prepare_workdir",
    # distributed
    "DEFAULT_DISTRIBUTED_TIMEOUT_S", "DistributedStartError", "initialize_distributed",
    "parse_coordinator",
    # loop
    "TrainingError", "TrainResult", "fresh_params", "initial_params", "make_loaders", "train",
    "train_from_files",
]
