"""Configuration as data: frozen dataclasses loaded from YAML, with dotted overrides.

`load_yaml(path, overrides)` reads a YAML file into a plain dict and applies
`key.sub=value` overrides (values parsed as YAML scalars); `from_dict(cls, d)`
builds a (nested) frozen dataclass from it and rejects unknown keys by name, so a
typo in a config file is an error, not a silently ignored setting.

Every setting declares its type (the annotation) and its range (`setting(default,
...)`, a `Spec` in the field's metadata) in one place, its dataclass. The range is
checked where a value is read: `from_dict` checks each value as it takes it from the
YAML (the error names the file, the dotted key and the value), and the class's
`__post_init__` checks the same specs again (`check_settings`) plus what ties several
fields together, so a config built in Python is held to the same ranges. Floats are
finite unless their spec says otherwise. A model YAML (a checkpoint's model.yaml,
configs/a2gnn.yaml) must name every architecture field (`ARCHITECTURE_FIELDS`): a
missing one is an error, not the released A2-GNN's value.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import pathlib
import types
import typing
from typing import Any, Optional, Sequence

import yaml


class ConfigError(ValueError):
    """A config file or override names an unknown field or holds a bad value."""


COMPUTE_DTYPES = ("float32", "bfloat16")
SPEC = "spec"   # the dataclass field metadata key of a setting's `Spec`


@dataclasses.dataclass(frozen=True)
class Spec:
    """The range of one setting (its type is the field's annotation).

    Bounds apply to the value, or to every entry of a tuple: `low` / `high` inclusive,
    `above` / `below` exclusive. `choices`: the allowed values. `finite`: floats refuse
    NaN and inf. Tuples: `length` entries exactly (with `empty_ok`: or none), at least
    `min_length`, `ordered`: non-decreasing (a [min, max] pair). `architecture`: the
    field shapes the network or its outputs, so a model YAML must name it.
    """

    low: Optional[float] = None
    high: Optional[float] = None
    above: Optional[float] = None
    below: Optional[float] = None
    choices: tuple = ()
    finite: bool = True
    length: Optional[int] = None
    empty_ok: bool = False
    min_length: int = 0
    ordered: bool = False
    architecture: bool = False

    def bounds_text(self) -> str:
        """'>= 1', '> 0', 'in [0, 1)', '' (no bound)."""
        lower = (f"[{_number(self.low)}" if self.low is not None else
                 f"({_number(self.above)}" if self.above is not None else None)
        upper = (f"{_number(self.high)}]" if self.high is not None else
                 f"{_number(self.below)})" if self.below is not None else None)
        if lower and upper:
            return f"in {lower}, {upper}"
        if lower:
            return (">= " if lower[0] == "[" else "> ") + lower[1:]
        if upper:
            return ("<= " if upper[-1] == "]" else "< ") + upper[:-1]
        return ""

    def in_bounds(self, value) -> bool:
        return not ((self.low is not None and not value >= self.low)
                    or (self.high is not None and not value <= self.high)
                    or (self.above is not None and not value > self.above)
                    or (self.below is not None and not value < self.below))


def _number(value) -> str:
    return repr(int(value)) if float(value).is_integer() else repr(value)


def setting(default, **spec) -> Any:
    """A dataclass field with default `default` and range `Spec(**spec)`."""
    return dataclasses.field(default=default, metadata={SPEC: Spec(**spec)})


@functools.lru_cache(maxsize=None)
def _field_specs(cls) -> tuple[tuple[str, Any, Spec], ...]:
    """(name, type hint, Spec) of every field of `cls` that declares a range."""
    hints = typing.get_type_hints(cls)
    return tuple((field.name, hints[field.name], field.metadata[SPEC])
                 for field in dataclasses.fields(cls) if SPEC in field.metadata)


def architecture_fields(cls) -> tuple[str, ...]:
    """The fields of `cls` whose spec marks them as architecture."""
    return tuple(name for name, _, spec in _field_specs(cls) if spec.architecture)


_KIND_NAMES = {bool: ("true or false", "booleans"), int: ("an integer", "integers"),
               str: ("a string", "strings")}


def _kind(hint, spec: Spec, plural: bool = False) -> str:
    """'an integer >= 1', 'finite numbers in [0, 1]', "one of ['adam', 'sgd']", ..."""
    if spec.choices:
        return f"{'entries from' if plural else 'one of'} {list(spec.choices)}"
    if hint is float:
        text = ("finite numbers" if plural else "a finite number") if spec.finite else \
            ("numbers" if plural else "a number")
    else:
        text = _KIND_NAMES.get(hint, ("a value", "values"))[plural]
    bounds = spec.bounds_text() if hint in (int, float) else ""
    return f"{text} {bounds}" if bounds else text


def _scalar_ok(hint, spec: Spec, value) -> bool:
    if spec.choices:
        return value in spec.choices
    if hint is bool:
        return isinstance(value, bool)
    if hint in (int, float):
        kind = numbers.Integral if hint is int else numbers.Real
        if isinstance(value, bool) or not isinstance(value, kind):
            return False
        if math.isnan(value) or (spec.finite and not math.isfinite(value)):
            return False
        return spec.in_bounds(value)
    if hint is str:
        return isinstance(value, str)
    return True


def _tuple_problem(hint, spec: Spec, value) -> Optional[str]:
    args = typing.get_args(hint)
    inner = args[0] if args else Any
    length = spec.length if spec.length is not None else (
        len(args) if args and Ellipsis not in args else None)
    entries = _kind(inner, spec, plural=True)
    if length == 2 and spec.ordered:
        shape = f"[min, max] with min <= max, both {entries}"
    elif length is not None:
        shape = f"a list of {length} {entries}"
    elif spec.min_length:
        shape = f"a non-empty list of {entries}" if spec.min_length == 1 else \
            f"a list of at least {spec.min_length} {entries}"
    else:
        shape = f"a list of {entries}"
    if spec.empty_ok:
        shape += ", or empty"
    if not isinstance(value, (tuple, list)):
        return shape
    if not value and spec.empty_ok:
        return None
    if (length is not None and len(value) != length) or len(value) < spec.min_length \
            or not all(_scalar_ok(inner, spec, entry) for entry in value) \
            or (spec.ordered and any(a > b for a, b in zip(value, value[1:]))):
        return shape
    return None


def value_problem(hint, spec: Spec, value) -> Optional[str]:
    """What `value` should be ('an integer >= 1', ...) when it breaks `spec` for a field
    of type `hint`; None when it is valid."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in typing.get_args(hint):
            return None
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        problem = value_problem(inner[0] if len(inner) == 1 else Any, spec, value)
        return None if problem is None else f"{problem}, or null"
    if origin is tuple:
        return _tuple_problem(hint, spec, value)
    return None if _scalar_ok(hint, spec, value) else _kind(hint, spec)


def _shown(value) -> str:
    return repr(list(value) if isinstance(value, tuple) else value)


def check_settings(config, section: str) -> None:
    """Raises ConfigError '<section>.<field>=<value>: expected ...' for the first field of
    dataclass instance `config` whose value breaks its spec (what `__post_init__` calls)."""
    for name, hint, spec in _field_specs(type(config)):
        value = getattr(config, name)
        problem = value_problem(hint, spec, value)
        if problem is not None:
            raise ConfigError(f"{section}.{name}={_shown(value)}: expected {problem}")


# --------------------------------------------------------------------------- the model
@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The network. Defaults are the released A2-GNN model (configs/a2gnn.yaml); a model
    YAML names every field but `compute_dtype` (`load_model_config`)."""

    feature_dim: int = setting(128, low=1, architecture=True)
    # Residual blocks of the bearing-vector / colour encoders and of the outlier classifier.
    encoder_blocks: int = setting(12, low=0, architecture=True)
    classifier_blocks: int = setting(4, low=0, architecture=True)
    layers: tuple[str, ...] = setting(("self", "cross", "self"), choices=("self", "cross"),
                                      architecture=True)
    num_neighbors: int = setting(9, low=1, architecture=True)   # k of the self layer's kNN graph
    num_groups: int = setting(3, low=1, architecture=True)      # annular rings; k divisible by it
    num_heads: int = setting(4, low=1, architecture=True)       # cross attention heads
    # Ablation switches of the paper's Table 3 (GoMatch = max-pool only, no colour).
    use_maxpool_branch: bool = setting(True, architecture=True)
    use_annular_branch: bool = setting(True, architecture=True)
    use_angle_embedding: bool = setting(True, architecture=True)
    use_color_encoder: bool = setting(True, architecture=True)
    # "bearing_vectors", or "features" (GoMatch: cat[f2d, f3d]).
    classifier_input: str = setting("bearing_vectors", choices=("bearing_vectors", "features"),
                                    architecture=True)
    # Optimal transport and matching.
    sinkhorn_iters: int = setting(20, low=1, architecture=True)
    sinkhorn_eps: float = setting(0.1, above=0, architecture=True)
    bin_score_init: float = setting(1.0, architecture=True)
    # <= this many mutual matches: keep the union instead.
    mutual_fallback_max: int = setting(12, low=0, architecture=True)
    # The classifier probability above which a match is kept: at 1 or above no match
    # could ever be kept.
    match_threshold: float = setting(0.5, low=0, below=1, architecture=True)
    # The reference adds it to -log P (GoMatch: 0).
    loss_log_eps: float = setting(1e-6, low=0, architecture=True)
    # Execution, not architecture: the dtype of the network's matmul inputs ("float32",
    # the parity path, or "bfloat16"; parameters, accumulation, norms, softmax, Sinkhorn
    # and losses stay float32). Checkpoints of either run in either (`architecture()`).
    compute_dtype: str = setting("float32", choices=COMPUTE_DTYPES)

    def architecture(self) -> "ModelConfig":
        """This config without its execution settings: what two checkpoints must share
        for one's parameters to serve the other."""
        return dataclasses.replace(self, compute_dtype="float32")

    def __post_init__(self):
        # Ranges first: the divisibility checks below divide by these.
        check_settings(self, "model")
        if self.num_neighbors % self.num_groups:
            raise ConfigError(
                f"model.num_neighbors={self.num_neighbors} must be divisible by "
                f"model.num_groups={self.num_groups}")
        if self.feature_dim % self.num_heads:
            raise ConfigError(
                f"model.feature_dim={self.feature_dim} must be divisible by "
                f"model.num_heads={self.num_heads}")
        if not (self.use_maxpool_branch or self.use_annular_branch):
            raise ConfigError("model: at least one of use_maxpool_branch / use_annular_branch")


ARCHITECTURE_FIELDS = architecture_fields(ModelConfig)


# ------------------------------------------------------------------------------ YAML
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


def from_dict(cls, data: dict | None, where: str = "", required: Sequence[str] = ()):
    """Builds dataclass `cls` from a dict, recursing into dataclass-typed fields.

    Each value is checked against its field's type and `Spec` as it is read: a bad one
    is a ConfigError '<where>.<key>=<value>: expected ...' (`where`: the file and
    section, 'configs/x.yaml:train'). `required`: fields the dict must name (no default
    stands in for them). A check of the constructor that ties fields together is
    prefixed with `where`.
    """
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    label = where or cls.__name__
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{label}: unknown field(s) {unknown}; known: {sorted(names)}")
    specs = {name: spec for name, _, spec in _field_specs(cls)}
    kwargs = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        kwargs[name] = value = _coerce(hints[name], value, key)
        if name in specs:
            problem = value_problem(hints[name], specs[name], value)
            if problem is not None:
                raise ConfigError(f"{key}={_shown(value)}: expected {problem}")
    missing = [name for name in required if name not in data]
    if missing:
        raise ConfigError(f"{label}: missing field(s) {missing}: a model config names every "
                          "architecture field (an experiment's model section may start from "
                          "`base: a2gnn`); none is taken from defaults")
    try:
        return cls(**kwargs)
    except ConfigError as error:
        raise ConfigError(f"{label}: {error}") from error
    except ValueError as error:
        # A nested settings class (pose.RansacSettings) checks its values without knowing
        # where in the config it sits.
        raise ConfigError(f"{label}: {error}") from error


def _coerce(hint, value, where: str):
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(hint, value, where)
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        inner = args[0] if args else Any
        if dataclasses.is_dataclass(inner):
            # A list of sections: each named by its index, as overrides address it.
            return tuple(_coerce(inner, v, f"{where}.{index}") for index, v in enumerate(value))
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


def model_config_from_dict(fields: dict, where: str) -> ModelConfig:
    """A ModelConfig from a model YAML's mapping: every architecture field named, each
    value in its range (errors name `where`, the file)."""
    return from_dict(ModelConfig, fields, where=where, required=ARCHITECTURE_FIELDS)


def load_model_config(path: str | pathlib.Path, overrides: Sequence[str] = ()) -> ModelConfig:
    """Reads a model YAML (`configs/a2gnn.yaml`, `configs/gomatch.yaml`, a checkpoint's
    model.yaml): every architecture field must be there (`ARCHITECTURE_FIELDS`)."""
    return model_config_from_dict(load_yaml(path, overrides), where=f"{path}:model")
