"""The work directory of a run: readied for a fresh or a resumed run (`prepare_workdir`),
and its metrics log (`append_metrics`).

Layout:
  config.yaml      the resolved experiment config (a rerun must match it except train.steps)
  checkpoints/     orbax training checkpoints: the latest and the best by train.best_metric
  metrics.jsonl    one JSON object per logged step (appended, never rewritten)
  params/          the best step's parameters, or their moving average with
                   train.ema_decay (`orbax_io.save_params`), for evaluate.py
"""
from __future__ import annotations

import json
import math
import os
import pathlib
from typing import Any, Iterable

import jax
import numpy as np
import yaml

from a2gnn_jax.config import ConfigError, to_dict
from a2gnn_jax.experiment import ExperimentConfig, load_experiment

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
PARAMS_DIR = "params"


class ConfigMismatchError(ConfigError):
    """A work directory holds a run with a different configuration."""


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
