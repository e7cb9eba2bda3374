"""Configuration as data: frozen dataclasses loaded from YAML, with dotted overrides.

`load_yaml(path, overrides)` reads a YAML file into a plain dict and applies
`key.sub=value` overrides (values parsed as YAML scalars); `from_dict(cls, d)`
builds a (nested) frozen dataclass from it and rejects unknown keys by name, so a
typo in a config file is an error, not a silently ignored setting.
"""
from __future__ import annotations

import dataclasses
import pathlib
import types
import typing
from typing import Any, Sequence

import yaml


class ConfigError(ValueError):
    """A config file or override names an unknown field or holds a bad value."""


COMPUTE_DTYPES = ("float32", "bfloat16")


# The smallest value each integer field of ModelConfig may take.
_MODEL_MINIMA = {"feature_dim": 1, "encoder_blocks": 0, "classifier_blocks": 0,
                 "num_neighbors": 1, "num_groups": 1, "num_heads": 1, "sinkhorn_iters": 1,
                 "mutual_fallback_max": 0}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The network. Defaults are the released A2-GNN model (configs/a2gnn.yaml)."""

    feature_dim: int = 128
    encoder_blocks: int = 12          # residual blocks of the bearing-vector / colour encoders
    classifier_blocks: int = 4        # residual blocks of the outlier classifier
    layers: tuple[str, ...] = ("self", "cross", "self")
    num_neighbors: int = 9            # k of the self layer's kNN graph
    num_groups: int = 3               # annular rings; k must be divisible by it
    num_heads: int = 4                # cross attention heads
    # Ablation switches of the paper's Table 3 (GoMatch = max-pool only, no colour).
    use_maxpool_branch: bool = True
    use_annular_branch: bool = True
    use_angle_embedding: bool = True
    use_color_encoder: bool = True
    classifier_input: str = "bearing_vectors"   # or "features" (GoMatch: cat[f2d, f3d])
    # Optimal transport and matching.
    sinkhorn_iters: int = 20
    sinkhorn_eps: float = 0.1
    bin_score_init: float = 1.0
    mutual_fallback_max: int = 12     # <= this many mutual matches: keep the union instead
    match_threshold: float = 0.5      # classifier probability above which a match is kept
    loss_log_eps: float = 1e-6        # the reference adds it to -log P (GoMatch: 0)
    # Execution, not architecture: the dtype of the network's matmul inputs ("float32",
    # the parity path, or "bfloat16"; parameters, accumulation, norms, softmax, Sinkhorn
    # and losses stay float32). Checkpoints of either run in either (`architecture()`).
    compute_dtype: str = "float32"

    def architecture(self) -> "ModelConfig":
        """This config without its execution settings: what two checkpoints must share
        for one's parameters to serve the other."""
        return dataclasses.replace(self, compute_dtype="float32")

    def __post_init__(self):
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ConfigError(f"model.compute_dtype={self.compute_dtype!r}: expected one of "
                              f"{list(COMPUTE_DTYPES)}")
        # Ranges first: the divisibility checks below divide by these.
        for name, low in _MODEL_MINIMA.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"model.{name}={value!r}: expected an integer >= {low}")
        if not self.sinkhorn_eps > 0:
            raise ConfigError(f"model.sinkhorn_eps={self.sinkhorn_eps!r}: expected > 0")
        if self.num_neighbors % self.num_groups:
            raise ConfigError(
                f"model.num_neighbors={self.num_neighbors} must be divisible by "
                f"model.num_groups={self.num_groups}")
        if self.feature_dim % self.num_heads:
            raise ConfigError(
                f"model.feature_dim={self.feature_dim} must be divisible by "
                f"model.num_heads={self.num_heads}")
        if self.classifier_input not in ("bearing_vectors", "features"):
            raise ConfigError(
                f"model.classifier_input={self.classifier_input!r}: expected "
                "'bearing_vectors' or 'features'")
        bad = [name for name in self.layers if name not in ("self", "cross")]
        if bad:
            raise ConfigError(f"model.layers: unknown layer type(s) {bad}; use 'self' or 'cross'")
        if not (self.use_maxpool_branch or self.use_annular_branch):
            raise ConfigError("model: at least one of use_maxpool_branch / use_annular_branch")


def load_yaml(path: str | pathlib.Path, overrides: Sequence[str] = ()) -> dict:
    """Reads a YAML mapping and applies dotted `key.sub=value` overrides."""
    path = pathlib.Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot read config: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    for item in overrides:
        apply_override(data, item)
    return data


def apply_override(data: dict, item: str) -> None:
    """Sets `a.b.c=value` in a nested dict in place (value parsed as YAML).

    A numeric part indexes a list: `data.train.0.root=DIR` sets the root of the first
    training source.
    """
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected key=value")
    key, raw = item.split("=", 1)
    parts = key.strip().split(".")
    node = data
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(f"override {item!r}: {part!r} is not an index of a "
                                  f"list of {len(node)}")
            slot = int(part)
        elif isinstance(node, dict):
            slot = part
        else:
            raise ConfigError(f"override {item!r}: {parts[depth - 1]!r} is not a section")
        if last:
            node[slot] = yaml.safe_load(raw)
        elif isinstance(node, dict):
            node = node.setdefault(slot, {})
        else:
            node = node[slot]


def from_dict(cls, data: dict | None, where: str = ""):
    """Builds dataclass `cls` from a dict, recursing into dataclass-typed fields."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown field(s) {unknown}; "
                          f"known: {sorted(names)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as error:
        # A nested settings class (pose.RansacSettings) checks its values without knowing
        # where in the config it sits.
        raise ConfigError(f"{where or cls.__name__}: {error}") from error


def _coerce(hint, value, where: str):
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(hint, value, where)
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        inner = args[0] if args else Any
        return tuple(_coerce(inner, v, where) for v in value)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        return _coerce(inner[0], value, where) if len(inner) == 1 else value
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is float and isinstance(value, str):
        # YAML 1.1 (PyYAML) reads `5e-4` without a dot as a string.
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected float, got {value!r}") from None
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


def to_dict(config) -> dict:
    """The inverse of `from_dict` (tuples become lists, so it round-trips through YAML)."""
    def plain(x):
        if isinstance(x, tuple):
            return [plain(v) for v in x]
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        return x
    return plain(dataclasses.asdict(config))


def load_model_config(path: str | pathlib.Path, overrides: Sequence[str] = ()) -> ModelConfig:
    """Reads a model YAML (`configs/a2gnn.yaml`, `configs/gomatch.yaml`)."""
    return from_dict(ModelConfig, load_yaml(path, overrides), where=str(path))
