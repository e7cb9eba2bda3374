"""Converts a reference PyTorch checkpoint into our orbax parameter checkpoint.

    python -m a2gnn_jax.convert SRC.ckpt DST_DIR [--arch auto|a2gnn|gomatch]
                                [--config MODEL.yaml] [--overwrite]

Reads SRC without torch (`checkpoints.torch_reader`), recognises the architecture from
its keys (or takes --arch), loads that architecture's model config (`configs/<arch>.yaml`,
or --config), maps the state dict onto our Flax parameter tree
(`checkpoints.torch_mapping`) and writes DST_DIR with `checkpoints.orbax_io`.

`load_any_checkpoint(path)` gives (params, ModelConfig) for either kind of checkpoint.
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any, Sequence

import jax
import numpy as np

from a2gnn_jax import cli, outputs
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.checkpoints.torch_reader import TorchCheckpoint, read_checkpoint
from a2gnn_jax.config import ConfigError, ModelConfig, load_model_config

ARCHITECTURES = ("a2gnn", "gomatch")
# configs/ sits beside the package in the source tree (editable installs see it there).
CONFIG_DIR = pathlib.Path(__file__).resolve().parent.parent / "configs"
TOOL = "convert"
# A parameter checkpoint (`orbax_io.save_params`), to recognise one made before the
# ownership marker existed.
CHECKPOINT_LAYOUT = outputs.Layout(
    entries={orbax_io.PARAMS_DIR: outputs.ANY, orbax_io.MODEL_FILE: outputs.FILE,
             orbax_io.EXTRA_FILE: outputs.FILE,
             # the parameter digests of newer checkpoints
             getattr(orbax_io, "DIGEST_FILE", "params.sha256.json"): outputs.FILE},
    required=(orbax_io.PARAMS_DIR, orbax_io.MODEL_FILE))


def model_config_path(architecture: str) -> pathlib.Path:
    """`configs/<architecture>.yaml` of the source tree."""
    if architecture not in ARCHITECTURES:
        raise ConfigError(f"architecture {architecture!r}: expected one of {ARCHITECTURES}")
    path = CONFIG_DIR / f"{architecture}.yaml"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: model config of architecture {architecture!r} not found (it is looked "
            "up in configs/ beside the a2gnn_jax package, as in a source checkout or an "
            "editable install); pass the YAML file explicitly (--config)")
    return path


def convert_checkpoint(checkpoint: TorchCheckpoint, architecture: str = "auto",
                       config_path: str | pathlib.Path | None = None
                       ) -> tuple[str, Any, ModelConfig]:
    """(architecture, Flax params, ModelConfig) of a reference checkpoint read by torch_reader."""
    from a2gnn_jax.checkpoints import torch_mapping   # deferred: it imports the network

    if architecture == "auto":
        architecture = torch_mapping.detect_architecture(checkpoint.state_dict)
    elif architecture not in ARCHITECTURES:
        raise ConfigError(f"--arch {architecture!r}: expected auto or one of {ARCHITECTURES}")
    model_config = load_model_config(config_path or model_config_path(architecture))
    params = torch_mapping.state_dict_to_params(checkpoint.state_dict, model_config)
    return architecture, params, model_config


def _leaf_shapes(tree) -> dict[str, tuple[int, ...]]:
    """'a/b/kernel' -> shape of each leaf (an array, or a shape tuple as `param_shapes` gives)."""
    flat = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: isinstance(x, tuple))[0]
    return {"/".join(str(getattr(k, "key", k)) for k in key_path):
            leaf if isinstance(leaf, tuple) else tuple(np.shape(leaf)) for key_path, leaf in flat}


def check_params_fit(params: Any, model_config: ModelConfig, directory) -> None:
    """Refuses an orbax checkpoint whose model.yaml does not describe its parameters.

    A config that leaves stored parameters unused (e.g. `use_color_encoder: false` on
    A2-GNN weights) or needs ones the checkpoint lacks would silently run another
    network; every such parameter is named.
    """
    from a2gnn_jax.checkpoints import torch_mapping   # deferred: it imports the network

    expected = _leaf_shapes(torch_mapping.param_shapes(model_config))
    stored = _leaf_shapes(params)
    missing = sorted(set(expected) - set(stored))
    unused = sorted(set(stored) - set(expected))
    misshaped = [f"{name} {stored[name]} (the config needs {expected[name]})"
                 for name in sorted(set(expected) & set(stored)) if stored[name] != expected[name]]
    problems = []
    if unused:
        problems.append(f"stored parameters the config does not use ({len(unused)}): "
                        f"{_listed(unused)}")
    if missing:
        problems.append(f"parameters the config needs that are not stored ({len(missing)}): "
                        f"{_listed(missing)}")
    if misshaped:
        problems.append(f"mis-shaped parameters ({len(misshaped)}): {_listed(misshaped)}")
    if problems:
        raise torch_mapping.CheckpointMappingError(
            f"{pathlib.Path(directory) / orbax_io.MODEL_FILE} does not match the parameters in "
            f"{orbax_io.PARAMS_DIR}/: " + "; ".join(problems))


def _listed(names: Sequence[str], shown: int = 8) -> str:
    return ", ".join(names[:shown]) + (f", ... ({len(names) - shown} more)"
                                       if len(names) > shown else "")


def load_any_checkpoint(path: str | pathlib.Path, architecture: str = "auto",
                        config_path: str | pathlib.Path | None = None) -> tuple[Any, ModelConfig]:
    """(params, ModelConfig) from our orbax directory or a reference `.ckpt` / `.pth` file.

    `architecture` and `config_path` only apply to reference files (an orbax
    directory carries its own model.yaml).
    """
    path = pathlib.Path(path)
    if path.is_dir():
        params, model_config, _ = orbax_io.restore_params(path)
        check_params_fit(params, model_config, path)
        return params, model_config
    if path.is_file():
        _, params, model_config = convert_checkpoint(read_checkpoint(path), architecture,
                                                     config_path)
        orbax_io.check_finite(params, str(path))     # as a restored orbax directory is
        return params, model_config
    raise FileNotFoundError(f"{path}: no such checkpoint (an orbax directory or a torch file)")


def _jsonable(value):
    """Hyper-parameters as JSON: containers as dicts / lists, numpy scalars as numbers."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= 16 else f"<array {value.dtype} {value.shape}>"
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)


def _count_values(tree) -> tuple[int, int]:
    leaves = jax.tree.leaves(tree)
    return len(leaves), sum(math.prod(np.shape(leaf)) for leaf in leaves)


def convert_file(source: str | pathlib.Path, destination: str | pathlib.Path,
                 architecture: str = "auto", config_path: str | pathlib.Path | None = None,
                 overwrite: bool = False) -> dict:
    """Converts `source` into an orbax directory `destination`; returns a summary dict.

    An existing `destination` is replaced only with `overwrite` and only when it is an
    earlier parameter checkpoint (`outputs.OutputFolder`); it is never the source's folder.
    """
    source = pathlib.Path(source).resolve()
    target = outputs.OutputFolder(
        destination, TOOL, flag="DST_DIR", overwrite=overwrite, layout=CHECKPOINT_LAYOUT,
        inputs=[("SRC", source), ("--config", config_path)])
    for note in target.check():
        print(note, file=sys.stderr)
    checkpoint = read_checkpoint(source)
    detected = architecture == "auto"
    architecture, params, model_config = convert_checkpoint(checkpoint, architecture, config_path)
    training = {k: checkpoint.extra[k] for k in ("epoch", "global_step") if k in checkpoint.extra}
    extra = {
        "source": str(source),
        "architecture": architecture,
        "hyper_parameters": _jsonable(checkpoint.hyper_parameters),
        **_jsonable(training),
    }
    with target.staged() as staging:
        orbax_io.save_params(staging, params, model_config, extra)
    written = target.path.absolute()
    n_tensors, n_state_values = _count_values(checkpoint.state_dict)
    n_arrays, n_params = _count_values(params)
    return {
        "source": str(source),
        "architecture": architecture,
        "architecture_from": "keys" if detected else "--arch",
        "model_config": str(config_path or model_config_path(architecture)),
        "state_dict_tensors": n_tensors,
        "state_dict_values": n_state_values,
        "param_arrays": n_arrays,
        "parameters": n_params,
        "hyper_parameters": checkpoint.hyper_parameters,
        **training,
        "destination": str(written),
    }


def _print_summary(summary: dict) -> None:
    print(f"source:           {summary['source']}")
    print(f"architecture:     {summary['architecture']} (from {summary['architecture_from']}; "
          f"model config {summary['model_config']})")
    print(f"state_dict:       {summary['state_dict_tensors']} tensors, "
          f"{summary['state_dict_values']:,} values (shared encoder counted twice)")
    print(f"parameters:       {summary['param_arrays']} arrays, {summary['parameters']:,} values")
    if "epoch" in summary or "global_step" in summary:
        print(f"trained:          epoch {summary.get('epoch')}, global_step {summary.get('global_step')}")
    print(f"hyper_parameters: {summary['hyper_parameters']}")
    print(f"destination:      {summary['destination']}")


@cli.tool
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m a2gnn_jax.convert",
        description="Convert a reference A2-GNN / GoMatch PyTorch checkpoint (read without "
                    "torch) into an a2gnn-jax orbax checkpoint directory.")
    parser.add_argument("source", help="reference checkpoint: Lightning .ckpt or a .pth state dict")
    parser.add_argument("destination", help="directory to write (params/, model.yaml, extra.json)")
    parser.add_argument("--arch", default="auto", choices=("auto",) + ARCHITECTURES,
                        help="architecture; auto recognises it from the state_dict keys")
    parser.add_argument("--config", default=None,
                        help="model YAML to use instead of configs/<arch>.yaml")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing destination that holds an earlier converted "
                             "checkpoint (never a folder with other files)")
    args = parser.parse_args(argv)
    summary = convert_file(args.source, args.destination, args.arch, args.config,
                           args.overwrite)
    _print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
