"""Reads PyTorch checkpoints (`torch.save` zip files) into numpy, without torch.

A torch checkpoint is a zip archive `<archive>/data.pkl` (a pickle of the saved object)
plus one raw record `<archive>/data/<key>` per tensor storage and a `byteorder` record.
Tensors appear in the pickle as calls of `torch._utils._rebuild_tensor_v2(storage,
offset, size, stride, ...)` whose storage is a persistent id `('storage', <dtype>Storage,
key, location, numel)`.

Unpickling a file runs whatever callables its pickle names, so a checkpoint downloaded
from the web could run code. The unpickler here (`safe_pickle.RestrictedUnpickler`, the
one the data files are read with too) resolves only a fixed allow-list of names, each
to a function or class of ours that builds numpy arrays or plain containers; any other
global is refused before anything is called, instance state (the BUILD opcode) may only
be set on those plain containers, and nesting is bounded (`safe_pickle.MAX_DEPTH`).

Every returned array is an independent, C-contiguous, native-byte-order copy (tensors
that share a storage in the file, like A2-GNN's `kp2d_enc` / `kp3d_enc`, come back as
equal but separate arrays).
"""
from __future__ import annotations

import collections
import dataclasses
import math
import pathlib
import pickle
import struct
import sys
import zipfile
from typing import Any

import ml_dtypes
import numpy as np

from a2gnn_jax.checkpoints import safe_pickle

__all__ = [
    "CheckpointError",
    "UnsafeCheckpointError",
    "TorchCheckpoint",
    "read_checkpoint",
    "read_state_dict",
]

# `pickle.dumps(LEGACY_MAGIC_NUMBER, protocol=2)` opens every pre-zip torch file.
_MAX_BROADCAST_ELEMENTS = 2**24
_LEGACY_TORCH_PREFIX = b"\x80\x02\x8a\nl\xfc\x9cF\xf9 j\xa8P\x19"
_ZIP_PREFIX = b"PK"


class CheckpointError(ValueError):
    """A checkpoint file cannot be read: missing, corrupt, or of an unsupported kind."""


class UnsafeCheckpointError(CheckpointError, safe_pickle.UnsafePickleError):
    """The checkpoint's pickle names a global outside the allow-list (it could run code)."""


@dataclasses.dataclass(frozen=True)
class TorchCheckpoint:
    """The parts of a torch checkpoint, as numpy arrays and plain Python values.

    state_dict: parameter name -> array, in the file's order.
    hyper_parameters: Lightning's `hyper_parameters` as a plain dict ({} if absent).
    extra: every other top-level entry (`epoch`, `global_step`, optimizer states, ...),
      with tensors as arrays and containers as plain dicts / lists / tuples.
    """

    state_dict: dict[str, np.ndarray]
    hyper_parameters: dict
    extra: dict


# ---------------------------------------------------------------------------- storages

@dataclasses.dataclass(frozen=True)
class _StorageType:
    """What a `torch.<Name>Storage` global resolves to: the element type of a storage."""

    torch_name: str
    dtype: np.dtype          # element type of the returned arrays
    swap_unit: int           # bytes reversed per value for a foreign byte order


def _storage_type(torch_name: str, dtype) -> _StorageType:
    dtype = np.dtype(dtype)
    swap_unit = dtype.itemsize // 2 if dtype.kind == "c" else dtype.itemsize
    return _StorageType(torch_name, dtype, swap_unit)


_STORAGE_TYPES = {
    t.torch_name: t
    for t in (
        _storage_type("FloatStorage", np.float32),
        _storage_type("DoubleStorage", np.float64),
        _storage_type("HalfStorage", np.float16),
        _storage_type("BFloat16Storage", ml_dtypes.bfloat16),
        _storage_type("LongStorage", np.int64),
        _storage_type("IntStorage", np.int32),
        _storage_type("ShortStorage", np.int16),
        _storage_type("CharStorage", np.int8),
        _storage_type("ByteStorage", np.uint8),
        _storage_type("BoolStorage", np.bool_),
        _storage_type("ComplexFloatStorage", np.complex64),
        _storage_type("ComplexDoubleStorage", np.complex128),
    )
}


@dataclasses.dataclass(frozen=True)
class _Storage:
    """One storage record: a flat array of `numel` elements in native byte order."""

    key: str
    storage_type: _StorageType
    values: np.ndarray       # (numel,); bool storages are kept as uint8 until the copy


def _decode_storage(raw: bytes, key: str, storage_type: _StorageType, numel: int,
                    byteorder: str, where: str) -> _Storage:
    dtype = storage_type.dtype
    expected = numel * dtype.itemsize
    if len(raw) != expected:
        raise CheckpointError(
            f"{where}: storage record data/{key} holds {len(raw)} bytes, expected "
            f"{expected} ({numel} x {storage_type.torch_name})")
    if byteorder != sys.byteorder and storage_type.swap_unit > 1:
        raw = np.frombuffer(raw, np.uint8).reshape(-1, storage_type.swap_unit)[:, ::-1].tobytes()
    stored_dtype = np.dtype(np.uint8) if dtype == np.bool_ else dtype
    return _Storage(key, storage_type, np.frombuffer(raw, stored_dtype))


# ---------------------------------------------------------------- allowed pickle globals

def _as_shape(value, what: str) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise CheckpointError(f"tensor {what} must be a tuple of ints, got {value!r}")
    return tuple(value)


def _tensor_from_storage(storage, storage_offset, size, stride) -> np.ndarray:
    """The strided view `storage[offset + sum(i_d * stride_d)]` of shape `size`, copied."""
    if not isinstance(storage, _Storage):
        raise CheckpointError(f"tensor storage must be a storage record, got {type(storage).__name__}")
    if not isinstance(storage_offset, int) or storage_offset < 0:
        raise CheckpointError(f"tensor storage offset must be an int >= 0, got {storage_offset!r}")
    size, stride = _as_shape(size, "size"), _as_shape(stride, "stride")
    if len(size) != len(stride) or min(size + stride, default=0) < 0:
        raise CheckpointError(f"tensor size {size} and stride {stride} do not describe a view")
    dtype = storage.storage_type.dtype
    if math.prod(size) == 0:
        return np.zeros(size, dtype)
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride))
    numel = storage.values.shape[0]
    if math.prod(size) > max(numel, _MAX_BROADCAST_ELEMENTS):
        # Only zero strides give a view more elements than its storage: bounded, so a
        # few bytes of pickle cannot ask for gigabytes.
        raise CheckpointError(
            f"tensor of size {size} (stride {stride}) has {math.prod(size)} elements, more "
            f"than its storage data/{storage.key} holds ({numel}); refused")
    if last >= numel:
        raise CheckpointError(
            f"tensor (offset {storage_offset}, size {size}, stride {stride}) reaches element "
            f"{last} of storage data/{storage.key}, which holds {numel}")
    itemsize = storage.values.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage.values[storage_offset:], shape=size,
        strides=tuple(s * itemsize for s in stride), writeable=False)
    array = np.array(view, order="C")
    # Any non-zero byte is true, as in torch; asarray keeps a 0-d result an array.
    return np.asarray(array != 0) if dtype == np.bool_ else array


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _tensor_from_storage(storage, storage_offset, size, stride)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                       backward_hooks=None, metadata=None):
    # requires_grad, hooks and Python-side metadata do not change the values.
    return _tensor_from_storage(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=True, backward_hooks=None):
    if not isinstance(data, np.ndarray):
        raise CheckpointError(f"a Parameter must wrap a tensor, got {type(data).__name__}")
    return data


def _rebuild_parameter_with_state(data, requires_grad, backward_hooks, state):
    return _rebuild_parameter(data, requires_grad, backward_hooks)


class _TensorClass:
    """What `torch.Tensor` / `torch.nn.parameter.Parameter` resolve to; never called."""

    __slots__ = ("torch_name",)

    def __init__(self, torch_name: str):
        self.torch_name = torch_name

    def __repr__(self):
        return self.torch_name


_TENSOR_REBUILDERS = (_rebuild_tensor, _rebuild_tensor_v2, _rebuild_parameter,
                      _rebuild_parameter_with_state)


def _rebuild_from_type_v2(func, new_type, args, state):
    # torch wraps the rebuild of a tensor that carries Python attributes in this call.
    if func not in _TENSOR_REBUILDERS or not isinstance(new_type, _TensorClass):
        raise CheckpointError(
            f"_rebuild_from_type_v2 of {new_type!r} with {func!r}: only plain tensors and "
            "parameters are supported")
    return func(*args)


def _device(kind, index=None) -> str:
    if not isinstance(kind, str) or not (index is None or isinstance(index, int)):
        raise CheckpointError(f"torch.device({kind!r}, {index!r}): expected (str, int)")
    return kind if index is None else f"{kind}:{index}"


class _LoadedDict(dict):
    """Stands for a dict subclass of a training framework (Lightning's AttributeDict)."""


class _LoadedNamespace(dict):
    """Stands for `argparse.Namespace`: its attributes become the dict's items."""


class _OpaqueName:
    """A class named by the pickle only as a value (old Lightning keys callback states by
    callback class); it cannot be called or instantiated, so it cannot run code."""

    __slots__ = ("qualified_name",)

    def __init__(self, qualified_name: str):
        self.qualified_name = qualified_name

    def __repr__(self):
        return self.qualified_name

    def __eq__(self, other):
        return isinstance(other, _OpaqueName) and other.qualified_name == self.qualified_name

    def __hash__(self):
        return hash(("_OpaqueName", self.qualified_name))


_ATTRIBUTE_DICT_MODULES = (
    "pytorch_lightning.utilities.parsing",
    "lightning.pytorch.utilities.parsing",
    "lightning.fabric.utilities.data",
    "lightning_fabric.utilities.data",
)
_OPAQUE_CLASS_MODULE_PREFIXES = ("pytorch_lightning.callbacks.", "lightning.pytorch.callbacks.")

_ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **safe_pickle.PLAIN_GLOBALS,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
    ("torch", "Tensor"): _TensorClass("torch.Tensor"),
    ("torch.nn.parameter", "Parameter"): _TensorClass("torch.nn.parameter.Parameter"),
    ("torch", "Size"): tuple,
    ("torch", "device"): _device,
    ("argparse", "Namespace"): _LoadedNamespace,
    **{("torch", name): storage_type for name, storage_type in _STORAGE_TYPES.items()},
    **{(module, "AttributeDict"): _LoadedDict for module in _ATTRIBUTE_DICT_MODULES},
}
def _opaque_class(module: str, name: str):
    if module.startswith(_OPAQUE_CLASS_MODULE_PREFIXES):
        return _OpaqueName(f"{module}.{name}")
    return None


def _drop_dict_state(instance: dict, state) -> None:
    # Attributes of a dict (a state dict's `_metadata` of module versions) are dropped.
    if state is not None and not isinstance(state, dict):
        raise TypeError(f"a {type(state).__name__} state")


def _namespace_state(instance: _LoadedNamespace, state) -> None:
    _drop_dict_state(instance, state)
    instance.update(state or {})


_BUILD_RULES = {collections.OrderedDict: _drop_dict_state, _LoadedDict: _drop_dict_state,
                _LoadedNamespace: _namespace_state}


class _TorchUnpickler(safe_pickle.RestrictedUnpickler):
    """The allow-list unpickler with torch's globals; storages come from the archive."""

    def __init__(self, data: bytes, where: str, read_storage):
        super().__init__(data, where, _ALLOWED_GLOBALS, _BUILD_RULES,
                         describe="tensors, storages and plain containers",
                         unsafe_error=UnsafeCheckpointError, resolve_other=_opaque_class)
        self._read_storage = read_storage

    def persistent_load(self, saved_id):
        if not (isinstance(saved_id, tuple) and len(saved_id) == 5 and saved_id[0] == "storage"):
            raise CheckpointError(f"{self.where}: unsupported persistent id {saved_id!r}")
        _, storage_type, key, _location, numel = saved_id
        if not isinstance(storage_type, _StorageType):
            raise CheckpointError(
                f"{self.where}: storage {key!r} has type {storage_type!r}; supported: "
                f"{sorted(_STORAGE_TYPES)}")
        if not isinstance(key, str) or not isinstance(numel, int) or numel < 0:
            raise CheckpointError(f"{self.where}: malformed storage id {saved_id!r}")
        return self._read_storage(key, storage_type, numel)


# --------------------------------------------------------------------------- the archive

def _open_archive(path: pathlib.Path) -> zipfile.ZipFile:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    with open(path, "rb") as f:
        head = f.read(len(_LEGACY_TORCH_PREFIX))
    if head.startswith(_LEGACY_TORCH_PREFIX):
        raise CheckpointError(
            f"{path}: legacy (pre-zip) torch serialization format is not supported; "
            "re-save it with torch >= 1.6 (`torch.save(torch.load(f), f)`)")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        if head.startswith(_ZIP_PREFIX):
            raise CheckpointError(f"{path}: corrupt or truncated zip archive ({err})") from err
        raise CheckpointError(
            f"{path}: not a torch checkpoint (neither a zip archive nor a legacy torch file; "
            f"starts with {head[:8]!r})") from err


def _archive_prefix(archive: zipfile.ZipFile, where: str) -> str:
    pickles = [name for name in archive.namelist()
               if name.endswith("/data.pkl") and name.count("/") == 1]
    if len(pickles) != 1:
        raise CheckpointError(
            f"{where}: expected exactly one '<archive>/data.pkl' record, found {pickles}")
    return pickles[0][: -len("data.pkl")]


def _read_record(archive: zipfile.ZipFile, name: str, where: str) -> bytes:
    try:
        return archive.read(name)
    except KeyError as err:
        raise CheckpointError(f"{where}: record {name} is missing from the archive") from err
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise CheckpointError(f"{where}: record {name} is corrupt ({err})") from err


def _read_byteorder(archive: zipfile.ZipFile, prefix: str, where: str) -> str:
    name = prefix + "byteorder"
    if name not in archive.namelist():
        return "little"     # torch < 1.12 wrote no record; its supported hosts were little endian
    byteorder = _read_record(archive, name, where).decode("ascii", "replace").strip()
    if byteorder not in ("little", "big"):
        raise CheckpointError(f"{where}: record {name} holds {byteorder!r}, expected little or big")
    return byteorder


def _unpickle(path: pathlib.Path) -> Any:
    where = str(path)
    with _open_archive(path) as archive:
        prefix = _archive_prefix(archive, where)
        byteorder = _read_byteorder(archive, prefix, where)
        storages: dict[str, _Storage] = {}

        def read_storage(key: str, storage_type: _StorageType, numel: int) -> _Storage:
            if key not in storages:
                raw = _read_record(archive, f"{prefix}data/{key}", where)
                storages[key] = _decode_storage(raw, key, storage_type, numel, byteorder, where)
            storage = storages[key]
            if storage.storage_type != storage_type:
                raise CheckpointError(
                    f"{where}: storage data/{key} is used as {storage_type.torch_name} and "
                    f"as {storage.storage_type.torch_name}")
            return storage

        data = _read_record(archive, prefix + "data.pkl", where)
        unpickler = _TorchUnpickler(data, where, read_storage)
        try:
            loaded = unpickler.load()
            safe_pickle.check_depth(loaded, where, CheckpointError)
            return loaded
        except CheckpointError as err:
            if str(err).startswith(where):
                raise
            raise type(err)(f"{where}: {err}") from err
        except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError,
                IndexError, KeyError, RecursionError, struct.error, OverflowError) as err:
            raise CheckpointError(f"{where}: cannot unpickle data.pkl ({type(err).__name__}: {err})") from err


# ------------------------------------------------------------------------ the public API

def _plain(value):
    """Framework containers -> dict / list / tuple, recursively; arrays stay arrays."""
    if isinstance(value, dict):
        return {_plain(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_plain(v) for v in value)
    if isinstance(value, _OpaqueName):
        return value.qualified_name
    return value


def _select_state_dict(obj, where: str) -> tuple[Any, dict]:
    """(state dict, remaining top-level entries) of a Lightning / plain / {"model": ...} file."""
    if not isinstance(obj, dict):
        raise CheckpointError(f"{where}: the checkpoint holds a {type(obj).__name__}, expected a dict")
    for key in ("state_dict", "model"):
        if key in obj and isinstance(obj[key], dict):
            rest = {k: v for k, v in obj.items() if k != key}
            return obj[key], rest
    if obj and all(isinstance(v, np.ndarray) for v in obj.values()):
        return obj, {}
    raise CheckpointError(
        f"{where}: no state dict found: expected a 'state_dict' or 'model' entry or a dict of "
        f"tensors; top-level keys: {sorted(map(str, obj))[:20]}")


def read_checkpoint(path: str | pathlib.Path) -> TorchCheckpoint:
    """Reads a torch checkpoint (Lightning `.ckpt`, a `.pth` state dict, `{"model": ...}`).

    Raises:
      UnsafeCheckpointError: the pickle names a global outside the allow-list.
      CheckpointError: the file is missing, corrupt, legacy-format or holds no state dict.
    """
    path = pathlib.Path(path)
    where = str(path)
    state_dict, rest = _select_state_dict(_unpickle(path), where)
    if not state_dict:
        raise CheckpointError(f"{where}: the state dict is empty")
    for name, value in state_dict.items():
        if not isinstance(name, str):
            raise CheckpointError(f"{where}: state dict key {name!r} is not a string")
        if not isinstance(value, np.ndarray):
            raise CheckpointError(
                f"{where}: state dict entry {name!r} is a {type(value).__name__}, not a tensor")
    hyper_parameters = _plain(rest.pop("hyper_parameters", None) or {})
    if not isinstance(hyper_parameters, dict):
        raise CheckpointError(
            f"{where}: hyper_parameters is a {type(hyper_parameters).__name__}, expected a mapping")
    return TorchCheckpoint(state_dict=dict(state_dict), hyper_parameters=hyper_parameters,
                           extra=_plain(rest))


def read_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The state dict of a torch checkpoint, names unchanged, in the file's order."""
    return read_checkpoint(path).state_dict
