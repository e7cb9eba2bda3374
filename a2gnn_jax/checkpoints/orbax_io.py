"""Our own checkpoints, written with orbax. The only module that calls orbax's API.

Two kinds:

* A parameter checkpoint (`save_params` / `restore_params`): one directory holding
      params/             the parameter pytree (orbax StandardCheckpointer)
      params.sha256.json  a sha256 digest of every parameter array (its dtype, shape
                          and bytes), checked on every restore
      model.yaml          the ModelConfig, readable by `config.load_model_config`
      extra.json          free JSON metadata (source file, hyper-parameters, ...)
  The bundle is built in a hidden sibling directory and renamed into place, so a
  reader sees either the whole previous checkpoint or the whole new one, never a mix.
  Non-finite parameters are refused on save and on restore; a restore whose arrays
  differ from their digests names the checkpoint and the first differing parameter.
  A checkpoint written before digests existed (no params.sha256.json) still restores,
  with a one-line notice on stderr.
* Training checkpoints (`make_checkpoint_manager`, `save_train_state`,
  `restore_latest`): numbered steps under one directory, each holding the train state
  pytree and the JSON state of the data iterator, kept as "the latest + the best
  `max_to_keep` by one metric"; orbax writes each step atomically.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import sys
import tempfile
import uuid
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
import yaml

from a2gnn_jax.checkpoints.torch_reader import CheckpointError
from a2gnn_jax.config import ModelConfig, load_model_config, to_dict

__all__ = [
    "MODEL_FILE",
    "PARAMS_DIR",
    "EXTRA_FILE",
    "DIGEST_FILE",
    "CheckpointError",
    "leaf_digests",
    "check_finite",
    "is_params_checkpoint",
    "save_params",
    "restore_params",
    "TrainCheckpointManager",
    "make_checkpoint_manager",
    "save_train_state",
    "restore_latest",
    "restore_step",
]

PARAMS_DIR = "params"
MODEL_FILE = "model.yaml"
EXTRA_FILE = "extra.json"
DIGEST_FILE = "params.sha256.json"
_STATE_DIGESTS = "_state_sha256"   # key of a training step's data state: its arrays' digests
DIGEST_FORMAT = "a2gnn-jax parameter digests v1"
_STATE_ITEM = "state"
_DATA_STATE_ITEM = "data_state"


def _json_text(value, what: str) -> str:
    try:
        return json.dumps(value, indent=2, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{what} must be JSON-serialisable: {err}") from err


def _is_non_empty_dir(path: pathlib.Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def _check_array_tree(tree, what: str) -> None:
    """Every leaf an array or number: orbax fails on others only after it started writing."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    if not leaves:
        raise ValueError(f"{what} holds no arrays")
    for key_path, leaf in leaves:
        if not isinstance(leaf, (np.ndarray, np.generic, jax.Array, int, float)):
            raise TypeError(f"{what}{jax.tree_util.keystr(key_path)} is a "
                            f"{type(leaf).__name__}, not an array or number")


def _leaf_name(key_path) -> str:
    """'encoder/conv_in/kernel' for a leaf's key path (dict keys, sequence indices and
    attribute names alike, so a tree and its orbax restore name their leaves the same)."""
    parts = []
    for key in key_path:
        for attribute in ("key", "idx", "name"):
            if hasattr(key, attribute):
                parts.append(str(getattr(key, attribute)))
                break
        else:
            parts.append(str(key))
    return "/".join(parts)


def _host_array(leaf) -> np.ndarray:
    """A leaf as a C-contiguous host array of its own shape (0-d stays 0-d)."""
    array = np.asarray(jax.device_get(leaf))
    return array if array.flags.c_contiguous else array.copy(order="C")


def _named_arrays(tree) -> list[tuple[str, np.ndarray]]:
    """(name, host array) of every leaf, sorted by name."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return sorted(((_leaf_name(path), _host_array(leaf)) for path, leaf in leaves),
                  key=lambda item: item[0])


def _array_digest(array: np.ndarray) -> str:
    digest = hashlib.sha256(f"{array.dtype.name}:{tuple(array.shape)};".encode())
    digest.update(array.reshape(-1).view(np.uint8).data if array.size else b"")
    return digest.hexdigest()


def leaf_digests(tree: Any) -> dict[str, str]:
    """Leaf name -> sha256 of its dtype name, shape and bytes (what `DIGEST_FILE` holds)."""
    return {name: _array_digest(array) for name, array in _named_arrays(tree)}


def _non_finite(array: np.ndarray) -> np.ndarray | None:
    """The mask of non-finite values of a floating array (None for other dtypes)."""
    if array.dtype.kind not in "fcV":
        return None
    try:
        return ~np.isfinite(array)
    except TypeError:         # a void / ml_dtypes integer type: nothing to check
        return None


def check_finite(tree: Any, where: str) -> None:
    """Raises CheckpointError naming the first parameter with a NaN or infinite value."""
    for name, array in _named_arrays(tree):
        bad = _non_finite(array)
        if bad is not None and bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0]) if array.ndim else ()
            raise CheckpointError(
                f"{where}: parameter '{name}' {array.dtype.name} {tuple(array.shape)} holds "
                f"{int(bad.sum())} non-finite value(s), the first at {list(index)}: "
                f"{array[index]!r}; refused")


_UNVERIFIED_NOTICED: set[str] = set()


def _verify_digests(directory: pathlib.Path, params: Any) -> None:
    """Checks the restored `params` against `DIGEST_FILE` (a notice when there is none)."""
    digest_path = directory / DIGEST_FILE
    if not digest_path.is_file():
        if str(directory) not in _UNVERIFIED_NOTICED:
            _UNVERIFIED_NOTICED.add(str(directory))
            print(f"notice: {directory}: no {DIGEST_FILE} (written before parameter digests); "
                  "its parameters are loaded unverified", file=sys.stderr)
        return
    try:
        stored = json.loads(digest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{digest_path}: not a readable digest file ({err})") from err
    leaves = stored.get("leaves") if isinstance(stored, dict) else None
    if (not isinstance(stored, dict) or stored.get("format") != DIGEST_FORMAT
            or not isinstance(leaves, dict)):
        found = stored.get("format") if isinstance(stored, dict) else type(stored).__name__
        raise CheckpointError(f"{digest_path}: field 'format' is {found!r}, expected "
                              f"{DIGEST_FORMAT!r} with a 'leaves' mapping")
    actual = leaf_digests(params)
    missing = sorted(set(leaves) - set(actual))
    unlisted = sorted(set(actual) - set(leaves))
    if missing or unlisted:
        raise CheckpointError(
            f"{directory}: the parameters in {PARAMS_DIR}/ are not those {DIGEST_FILE} lists "
            f"(listed but not restored: {missing[:5]}; restored but not listed: {unlisted[:5]})")
    differing = [name for name in sorted(leaves) if leaves[name] != actual[name]]
    if differing:
        raise CheckpointError(
            f"{directory}: parameter '{differing[0]}' in {PARAMS_DIR}/ does not match its "
            f"sha256 in {DIGEST_FILE} ({len(differing)} of {len(leaves)} parameters differ); "
            "the checkpoint is corrupt or was changed after it was written")


def _short(error: BaseException, limit: int = 300) -> str:
    """The first line of an error, cut at `limit` characters (orbax's are JSON specs)."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else ""
    text = f"{type(error).__name__}: {text}" if text else type(error).__name__
    return text if len(text) <= limit else text[:limit] + " ..."


# ------------------------------------------------------------------ parameter checkpoints

def is_params_checkpoint(directory: str | pathlib.Path) -> bool:
    """Whether `directory` looks like a `save_params` checkpoint (has model.yaml)."""
    return (pathlib.Path(directory) / MODEL_FILE).is_file()


def save_params(directory: str | pathlib.Path, params: Any, model_config: ModelConfig,
                extra: dict | None = None, *, overwrite: bool = False) -> pathlib.Path:
    """Writes `params` (any pytree of arrays), the config and `extra` to `directory`,
    with the sha256 of every parameter array in `DIGEST_FILE`.

    Refuses an existing non-empty `directory` unless `overwrite`, and parameters holding
    a NaN or infinity (CheckpointError naming the first); returns its absolute path.
    """
    directory = pathlib.Path(directory).absolute()
    if not isinstance(model_config, ModelConfig):
        raise TypeError(f"model_config must be a ModelConfig, got {type(model_config).__name__}")
    extra_text = _json_text(extra or {}, f"{directory}: extra")
    _check_array_tree(params, "params")
    check_finite(params, f"{directory}: not written")
    digests = leaf_digests(params)
    if directory.exists() and not directory.is_dir():
        raise FileExistsError(f"{directory}: exists and is not a directory")
    if _is_non_empty_dir(directory) and not overwrite:
        raise FileExistsError(
            f"{directory}: already exists and is not empty; pass overwrite=True "
            "(--overwrite) to replace it")
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        os.chmod(staging, 0o755)
        # A save by this process alone (in a multi-process run only process 0 exports
        # the parameters; orbax would otherwise wait for the others at its barriers).
        this_process = ocp.options.MultiprocessingOptions(
            primary_host=jax.process_index(), active_processes={jax.process_index()})
        with ocp.StandardCheckpointer(multiprocessing_options=this_process) as checkpointer:
            checkpointer.save(staging / PARAMS_DIR, params)
        _drop_machine_paths(staging)
        (staging / MODEL_FILE).write_text(yaml.safe_dump(to_dict(model_config), sort_keys=False))
        (staging / EXTRA_FILE).write_text(extra_text + "\n")
        (staging / DIGEST_FILE).write_text(_json_text(
            {"format": DIGEST_FORMAT, "leaves": digests}, DIGEST_FILE) + "\n")
        _move_into_place(staging, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def _drop_machine_paths(directory: pathlib.Path) -> None:
    """Orbax's commit markers name the absolute path they were written to; exported
    parameters are shipped (committed, copied between machines), so the marker keeps only
    its message."""
    for marker in directory.rglob("commit_success.txt"):
        text = marker.read_text()
        marker.write_text(text.split(" to ", 1)[0].strip() if " to " in text else text)


def _move_into_place(staging: pathlib.Path, directory: pathlib.Path) -> None:
    """Renames the finished `staging` to `directory`, replacing what was there."""
    if not directory.exists():
        os.rename(staging, directory)
        return
    retired = directory.with_name(f".{directory.name}.old-{uuid.uuid4().hex[:8]}")
    os.rename(directory, retired)
    try:
        os.rename(staging, directory)
    except OSError:
        os.rename(retired, directory)       # put the previous checkpoint back
        raise
    shutil.rmtree(retired, ignore_errors=True)


def restore_params(directory: str | pathlib.Path) -> tuple[Any, ModelConfig, dict]:
    """Reads a `save_params` checkpoint: (params, ModelConfig, extra).

    Arrays come back as they were saved: numpy arrays as numpy, jax arrays as jax arrays.
    Raises CheckpointError (a ValueError) naming the checkpoint when orbax cannot read the
    parameters, when one differs from its digest in `DIGEST_FILE` (the first such is
    named) or when one holds a NaN or infinity. A checkpoint without `DIGEST_FILE`
    (written before digests) loads with a one-line notice on stderr.
    """
    directory = pathlib.Path(directory).absolute()
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such checkpoint directory")
    missing = [name for name in (PARAMS_DIR, MODEL_FILE, EXTRA_FILE)
               if not (directory / name).exists()]
    if missing:
        raise FileNotFoundError(
            f"{directory}: not a complete a2gnn-jax checkpoint, missing {missing} "
            f"(expected {PARAMS_DIR}/, {MODEL_FILE}, {EXTRA_FILE})")
    model_config = load_model_config(directory / MODEL_FILE)
    try:
        extra = json.loads((directory / EXTRA_FILE).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{directory / EXTRA_FILE}: not valid JSON ({err})") from err
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            params = checkpointer.restore(directory / PARAMS_DIR)
    except Exception as err:  # noqa: BLE001 - any failure of orbax / tensorstore to read
        raise CheckpointError(f"{directory / PARAMS_DIR}: cannot restore the parameters "
                              f"({_short(err)})") from err
    _verify_digests(directory, params)
    check_finite(params, str(directory / PARAMS_DIR))
    return params, model_config, extra


# ------------------------------------------------------------------- training checkpoints

@dataclasses.dataclass(frozen=True)
class _RankBy:
    """Orbax's ranking function: the named metric, with an error naming what is there."""

    metric: str

    def __call__(self, metrics: dict) -> float:
        if self.metric not in metrics:
            raise KeyError(f"checkpoint metrics {sorted(metrics)} lack {self.metric!r}, "
                           "the metric checkpoints are ranked by")
        return float(metrics[self.metric])


class TrainCheckpointManager:
    """Numbered training checkpoints under one directory (see `make_checkpoint_manager`)."""

    def __init__(self, manager: ocp.CheckpointManager, keep_best_metric: str | None):
        self._manager = manager
        self.keep_best_metric = keep_best_metric

    @property
    def directory(self) -> pathlib.Path:
        return pathlib.Path(str(self._manager.directory))

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def best_step(self) -> int | None:
        """The step with the best metric (the latest step without a metric to rank by)."""
        return self._manager.best_step()

    def wait_until_finished(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


def make_checkpoint_manager(directory: str | pathlib.Path, *, keep_best_metric: str | None = None,
                            best_mode: str = "min", max_to_keep: int = 1,
                            async_save: bool = True) -> TrainCheckpointManager:
    """Opens (creating) a training checkpoint directory.

    Keeps the latest step plus, with `keep_best_metric`, the `max_to_keep` best steps by
    that metric (`best_mode` "min" or "max"); without it, the `max_to_keep` latest steps.
    With `async_save` the writes run in the background: call `close()` (or use it as a
    context manager) before the process exits.
    """
    if best_mode not in ("min", "max"):
        raise ValueError(f"best_mode={best_mode!r}: expected 'min' or 'max'")
    if max_to_keep < 1:
        raise ValueError(f"max_to_keep={max_to_keep}: must be >= 1")
    policies = ocp.checkpoint_managers
    if keep_best_metric is None:
        preservation = policies.LatestN(n=max_to_keep)
        rank_by = None
    else:
        rank_by = _RankBy(keep_best_metric)
        preservation = policies.AnyPreservationPolicy(policies=[
            policies.LatestN(n=1),
            policies.BestN(get_metric_fn=rank_by, reverse=(best_mode == "min"), n=max_to_keep,
                           keep_checkpoints_without_metrics=False),
        ])
    options = ocp.CheckpointManagerOptions(
        best_fn=rank_by, best_mode=best_mode, preservation_policy=preservation,
        enable_async_checkpointing=async_save, create=True)
    manager = ocp.CheckpointManager(
        pathlib.Path(directory).absolute(), options=options,
        item_handlers={_STATE_ITEM: ocp.StandardCheckpointHandler(),
                       _DATA_STATE_ITEM: ocp.JsonCheckpointHandler()})
    return TrainCheckpointManager(manager, keep_best_metric)


def save_train_state(manager: TrainCheckpointManager, step: int, state: Any, data_state: dict,
                     metrics: dict | None = None) -> bool:
    """Saves the train state pytree and the data iterator's JSON state at `step`.

    `metrics` (name -> number) rank the step when the manager keeps the best; returns
    whether a checkpoint was written.
    """
    if not isinstance(data_state, dict):
        raise TypeError(f"data_state must be a dict, got {type(data_state).__name__}")
    _json_text(data_state, "data_state")
    _check_array_tree(state, "state")
    metrics = {name: float(value) for name, value in (metrics or {}).items()}
    if manager.keep_best_metric is not None and manager.keep_best_metric not in metrics:
        raise KeyError(f"step {step}: metrics {sorted(metrics)} lack {manager.keep_best_metric!r}, "
                       "the metric checkpoints are ranked by")
    if _STATE_DIGESTS in data_state:
        raise ValueError(f"data_state: {_STATE_DIGESTS!r} is reserved for the state's digests")
    if all(getattr(leaf, "is_fully_addressable", True) for leaf in jax.tree.leaves(state)):
        # Written in the same step as the state, checked by `restore_step`.
        data_state = {**data_state, _STATE_DIGESTS: leaf_digests(state)}
    args = ocp.args.Composite(**{_STATE_ITEM: ocp.args.StandardSave(state),
                                 _DATA_STATE_ITEM: ocp.args.JsonSave(data_state)})
    return manager._manager.save(int(step), args=args, metrics=metrics or None)


def restore_step(manager: TrainCheckpointManager, step: int,
                 template_state: Any) -> tuple[Any, dict]:
    """(state, data_state) of `step`; `template_state` gives the pytree structure and dtypes."""
    manager.wait_until_finished()
    if step not in manager.all_steps():
        raise FileNotFoundError(f"{manager.directory}: no checkpoint for step {step}; "
                                f"have {manager.all_steps()}")
    args = ocp.args.Composite(**{_STATE_ITEM: ocp.args.StandardRestore(template_state),
                                 _DATA_STATE_ITEM: ocp.args.JsonRestore()})
    where = manager.directory / str(int(step))
    try:
        restored = manager._manager.restore(int(step), args=args)
    except Exception as err:  # noqa: BLE001 - any failure of orbax / tensorstore to read
        raise CheckpointError(f"{where}: cannot restore the training state ({_short(err)})") \
            from err
    state, data_state = restored[_STATE_ITEM], dict(restored[_DATA_STATE_ITEM])
    stored = data_state.pop(_STATE_DIGESTS, None)
    if stored is not None:
        found = leaf_digests(state)
        differing = sorted(name for name in set(stored) | set(found)
                           if stored.get(name) != found.get(name))
        if differing:
            raise CheckpointError(f"{where}: the training state's {differing[0]!r} does not "
                                  f"match the sha256 saved with it ({len(differing)} of "
                                  f"{len(stored)} arrays differ); the checkpoint is damaged")
    return state, data_state


def restore_latest(manager: TrainCheckpointManager,
                   template_state: Any) -> tuple[int, Any, dict] | None:
    """(step, state, data_state) of the latest checkpoint, or None if there is none."""
    manager.wait_until_finished()
    step = manager.latest_step()
    if step is None:
        return None
    state, data_state = restore_step(manager, step, template_state)
    return step, state, data_state

