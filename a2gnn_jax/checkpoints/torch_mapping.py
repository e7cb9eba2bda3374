"""Reference (PyTorch) state_dict <-> our Flax parameter tree.

The reference names (after a prefix such as `matcher.`) and their Flax paths:

  raw_matcher.bin_score                      bin_score
  raw_matcher.kp2d_enc.conv_in.0.*           kp_encoder/conv_in/*
  raw_matcher.kp2d_enc.conv_<i>.<c>.0.*      kp_encoder/block_<i>/<c>/*   c in preconv, conv1, conv2
  raw_matcher.kp3d_enc.*                     alias of kp2d_enc (the shared encoder; must be equal)
  raw_matcher.color_enc.*                    color_encoder/* (same layout)
  raw_matcher.attention.att.layers.<l>.      layer_<l>/
    self:  conv1, conv2                      edge_conv1, edge_conv2
           conv3_old (A2-GNN) / conv3 (GoMatch)   maxpool_merge
           conv3 (A2-GNN)                    annular_merge
           annuconv1.0 / .3                  annular1/ring_conv, annular1/ring_merge
           annuconv2.0 / .3                  annular2/...
           angle_enc1.0 / .3                 angle_encoder/...
    cross: attn.proj.0, .1, .2, attn.merge   query, key, value, merge
           mlp.0, mlp.3                      mlp_hidden, mlp_out
  classifier.encoder.*                       classifier/encoder/* (PointResNet layout)
  classifier.conv_out.*                      classifier/conv_out/*

`weight` -> `kernel`, `bias` -> `bias`. Conv1d weights (out, in, 1) become (in, out);
Conv2d weights (out, in, 1, kw) become (kw * in, out) laid out as (position, channel),
the layout of `layers.EdgeConv` / `graph.group_rings`.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
import re
from typing import Iterable, Mapping

import jax
import numpy as np

from a2gnn_jax.config import ModelConfig

ENCODER_PREFIXES = {"kp_encoder": "raw_matcher.kp2d_enc", "color_encoder": "raw_matcher.color_enc"}
SHARED_ENCODER_ALIAS = ("raw_matcher.kp2d_enc.", "raw_matcher.kp3d_enc.")
CROSS_NAMES = {"query": "attn.proj.0", "key": "attn.proj.1", "value": "attn.proj.2",
               "merge": "attn.merge", "mlp_hidden": "mlp.0", "mlp_out": "mlp.3"}
RING_MODULES = {"annular1": "annuconv1", "annular2": "annuconv2", "angle_encoder": "angle_enc1"}
RING_STAGES = {"ring_conv": "0", "ring_merge": "3"}
LEAF_NAMES = {"kernel": "weight", "bias": "bias"}
BIN_SCORE = "raw_matcher.bin_score"


class CheckpointMappingError(ValueError):
    """A state_dict does not fit the configured architecture (lists every offending key)."""


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One reference tensor: its name (no prefix), Flax path, and both layouts."""
    torch_name: str
    flax_path: tuple[str, ...]
    flax_shape: tuple[int, ...]
    torch_shape: tuple[int, ...]
    kernel_width: int | None     # None: not a conv weight; else the conv's kw (Conv1d: 0)


def detect_architecture(keys: Iterable[str]) -> str:
    """'a2gnn' (colour encoder / annular convolutions present) or 'gomatch' from state_dict keys."""
    keys = list(keys)
    if any(".color_enc." in k or ".annuconv" in k or ".angle_enc1." in k for k in keys):
        return "a2gnn"
    if any("raw_matcher.kp2d_enc." in k for k in keys):
        return "gomatch"
    raise CheckpointMappingError(
        f"cannot recognise the architecture: none of the {len(keys)} keys holds "
        f"'raw_matcher.kp2d_enc.' (first keys: {keys[:5]})")


@functools.lru_cache(maxsize=8)
def param_shapes(config: ModelConfig) -> dict:
    """The Flax parameter tree of the configured network, each leaf its shape tuple
    (traced once per config: no arrays are created)."""
    from a2gnn_jax.network import model as model_lib  # deferred: model imports the whole network
    net = model_lib.A2GNN(config)
    batch = model_lib.dummy_batch(config)
    shapes = jax.eval_shape(lambda: net.init(jax.random.PRNGKey(0), batch)["params"])
    return jax.tree_util.tree_map(lambda s: tuple(s.shape), shapes)


def _self_layer_name(name: str, config: ModelConfig) -> tuple[str, int]:
    """Reference module name and kernel width of a direct conv of a self layer."""
    if name in ("edge_conv1", "edge_conv2"):
        return {"edge_conv1": "conv1", "edge_conv2": "conv2"}[name], 1
    if name == "annular_merge":
        return "conv3", 1
    if name == "maxpool_merge":
        # GoMatch's only merge is conv3; A2-GNN renamed it conv3_old beside the annular conv3.
        return ("conv3_old" if config.use_annular_branch else "conv3"), 1
    raise KeyError(name)


def _torch_module(path: tuple[str, ...], config: ModelConfig) -> tuple[str, int | None]:
    """Reference module name (no leaf) of a Flax path without its leaf; conv kernel width."""
    head = path[0]
    if head in ENCODER_PREFIXES or head == "classifier":
        prefix = ENCODER_PREFIXES.get(head, "classifier.encoder")
        rest = path[1:] if head != "classifier" else path[2:]
        if head == "classifier" and path[1] == "conv_out":
            return "classifier.conv_out", 0
        if head == "classifier" and path[1] != "encoder":
            raise KeyError(path)
        if rest == ("conv_in",):
            return f"{prefix}.conv_in.0", 0
        block = re.fullmatch(r"block_(\d+)", rest[0])
        if block and len(rest) == 2:
            return f"{prefix}.conv_{block.group(1)}.{rest[1]}.0", 0
        raise KeyError(path)
    layer = re.fullmatch(r"layer_(\d+)", head)
    if layer:
        prefix = f"raw_matcher.attention.att.layers.{layer.group(1)}"
        if config.layers[int(layer.group(1))] == "cross":
            return f"{prefix}.{CROSS_NAMES[path[1]]}", 0
        if len(path) == 2:
            name, width = _self_layer_name(path[1], config)
            return f"{prefix}.{name}", width
        ring_size = config.num_neighbors // config.num_groups
        width = ring_size if path[2] == "ring_conv" else config.num_groups
        return f"{prefix}.{RING_MODULES[path[1]]}.{RING_STAGES[path[2]]}", width
    raise KeyError(path)


def parameter_spec(config: ModelConfig) -> list[ParamSpec]:
    """Every reference tensor the configured network needs (aliases excluded), in tree order."""
    specs = []
    flat = jax.tree_util.tree_flatten_with_path(param_shapes(config),
                                                is_leaf=lambda x: isinstance(x, tuple))[0]
    for key_path, shape in flat:
        path = tuple(k.key for k in key_path)
        if path == ("bin_score",):
            specs.append(ParamSpec(BIN_SCORE, path, shape, shape, None))
            continue
        module, width = _torch_module(path[:-1], config)
        name = f"{module}.{LEAF_NAMES[path[-1]]}"
        if path[-1] == "bias":
            specs.append(ParamSpec(name, path, shape, shape, None))
        elif width == 0:     # Conv1d
            specs.append(ParamSpec(name, path, shape, (shape[1], shape[0], 1), 0))
        else:                # Conv2d with a (1, width) kernel
            specs.append(ParamSpec(name, path, shape,
                                   (shape[1], shape[0] // width, 1, width), width))
    return specs


def torch_weight_to_kernel(weight: np.ndarray) -> np.ndarray:
    """Conv1d (out, in, 1) -> (in, out); Conv2d (out, in, 1, kw) -> (kw * in, out), (position, channel)."""
    weight = np.asarray(weight, np.float32)
    if weight.ndim == 3:
        return np.ascontiguousarray(weight[:, :, 0].T)
    if weight.ndim == 4 and weight.shape[2] == 1:
        out, inp, _, width = weight.shape
        return np.ascontiguousarray(weight[:, :, 0, :].transpose(2, 1, 0).reshape(width * inp, out))
    raise CheckpointMappingError(f"not a 1-D or (1, kw) conv weight: shape {weight.shape}")


def kernel_to_torch_weight(kernel: np.ndarray, kernel_width: int) -> np.ndarray:
    """Inverse of `torch_weight_to_kernel`; kernel_width 0 gives a Conv1d weight."""
    kernel = np.asarray(kernel, np.float32)
    if kernel_width == 0:
        return np.ascontiguousarray(kernel.T[:, :, None])
    fan_in, out = kernel.shape
    inp = fan_in // kernel_width
    return np.ascontiguousarray(
        kernel.reshape(kernel_width, inp, out).transpose(2, 1, 0)[:, :, None, :])


def _to_flax(value: np.ndarray, spec: ParamSpec) -> np.ndarray:
    if spec.kernel_width is None:
        return np.asarray(value, np.float32).reshape(spec.flax_shape)
    return torch_weight_to_kernel(value)


def _to_torch(value: np.ndarray, spec: ParamSpec) -> np.ndarray:
    if spec.kernel_width is None:
        return np.asarray(value, np.float32).reshape(spec.torch_shape)
    return kernel_to_torch_weight(value, spec.kernel_width)


def _prefix_of(keys: Iterable[str]) -> str:
    """The text before `raw_matcher.` in the keys (e.g. 'matcher.'), found from bin_score."""
    for key in keys:
        if key.endswith(BIN_SCORE):
            return key[: -len(BIN_SCORE)]
    return "matcher."


def _alias_of(name: str) -> str | None:
    source, alias = SHARED_ENCODER_ALIAS
    return alias + name[len(source):] if name.startswith(source) else None


def state_dict_to_params(state_dict: Mapping[str, np.ndarray], config: ModelConfig) -> dict:
    """Maps a reference state_dict (name -> array) onto the Flax parameter tree.

    Every key must be used: missing, unexpected and mis-shaped keys, and a shared
    encoder alias (`kp3d_enc`) that differs from `kp2d_enc`, are all reported by name
    in one CheckpointMappingError.

    Returns:
      the inner parameter tree (`model.apply({"params": tree}, batch)`), float32 numpy.
    """
    prefix = _prefix_of(state_dict)
    specs = parameter_spec(config)
    expected = {prefix + s.torch_name: s for s in specs}
    aliases = {prefix + _alias_of(s.torch_name): prefix + s.torch_name
               for s in specs if _alias_of(s.torch_name)}
    present = set(state_dict)
    missing = sorted(set(expected) - present)
    unexpected = sorted(present - set(expected) - set(aliases))
    misshaped, unequal = [], []
    for name, spec in expected.items():
        if name in state_dict and tuple(np.shape(state_dict[name])) != spec.torch_shape:
            misshaped.append(f"{name}: {tuple(np.shape(state_dict[name]))}, "
                             f"expected {spec.torch_shape}")
    for alias, source in aliases.items():
        if alias not in state_dict or source not in state_dict:
            continue    # a missing alias is harmless (grads files omit it); a missing source is reported
        if np.shape(state_dict[alias]) != np.shape(state_dict[source]):
            misshaped.append(f"{alias}: {tuple(np.shape(state_dict[alias]))}, expected "
                             f"{tuple(np.shape(state_dict[source]))} like {source}")
        elif not np.array_equal(state_dict[alias], state_dict[source]):
            unequal.append(alias)
    problems = []
    if missing:
        problems.append(f"missing keys ({len(missing)}): {missing}")
    if unexpected:
        problems.append(f"unexpected keys ({len(unexpected)}): {unexpected}")
    if misshaped:
        problems.append(f"mis-shaped keys ({len(misshaped)}): {misshaped}")
    if unequal:
        problems.append(f"shared-encoder aliases differing from kp2d_enc ({len(unequal)}): {unequal}")
    if problems:
        raise CheckpointMappingError(
            f"state_dict does not fit the configured network ({len(config.layers)} layers "
            f"{list(config.layers)}, colour encoder {config.use_color_encoder}, annular "
            f"{config.use_annular_branch}):\n  " + "\n  ".join(problems))

    params: dict = {}
    for name, spec in expected.items():
        node = params
        for part in spec.flax_path[:-1]:
            node = node.setdefault(part, {})
        node[spec.flax_path[-1]] = _to_flax(state_dict[name], spec)
    return params


def params_to_state_dict(params: Mapping, config: ModelConfig, prefix: str = "matcher.",
                         include_aliases: bool = True) -> "collections.OrderedDict[str, np.ndarray]":
    """The inverse of `state_dict_to_params`, in the reference layout.

    With `include_aliases` the shared encoder is also written under `kp3d_enc` (a full
    state_dict); without, as in the reference gradient files.
    """
    out = collections.OrderedDict()
    for spec in parameter_spec(config):
        node = params
        for part in spec.flax_path:
            node = node[part]
        value = _to_torch(np.asarray(node), spec)
        out[prefix + spec.torch_name] = value
        alias = _alias_of(spec.torch_name)
        if include_aliases and alias:
            out[prefix + alias] = value
    return out
