"""Unpickling files from elsewhere without running code: one allow-list unpickler.

Unpickling runs whatever callables a pickle names, so a downloaded checkpoint or data
file could run code. Every pickle this project reads (torch checkpoints in
`checkpoints.torch_reader`, the released-format `.npy` / `.pkl` data files in
`data.gomatch_format`) goes through `RestrictedUnpickler`:

- a global resolves only through the reader's allow-list, each entry a function or class
  of ours (or a plain container type) that builds arrays or containers; any other name is
  refused before anything is called;
- instance state (the BUILD opcode) may only be set on the types of the reader's build
  rules, each a function of ours that validates the state;
- after loading, nesting deeper than `MAX_DEPTH` levels (or a reference cycle) is refused,
  so no later recursive walk over the result can hit Python's recursion limit.

The numpy part of an allow-list (`NUMPY_GLOBALS`, `NUMPY_BUILD_RULES`) rebuilds arrays of
plain dtypes (bool, integers, floats, complex, bytes, str, and object arrays whose
elements were themselves unpickled here) and numpy scalars; structured, datetime and
other dtypes are refused.
"""
from __future__ import annotations

import collections
import io
import math
import pickle
import re
import reprlib
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["MAX_DEPTH", "UnsafePickleError", "RestrictedUnpickler", "PLAIN_GLOBALS",
           "NUMPY_GLOBALS",
           "NUMPY_BUILD_RULES", "check_depth"]

# Real files nest a handful of levels (data file -> scene -> images -> fields -> array).
MAX_DEPTH = 100
# Protocol-2 pickles written with fix_imports name Python 3's builtins by their Python 2 name.
_MODULE_ALIASES = {"__builtin__": "builtins"}


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global, or sets a state, outside the allow-list (it could run code)."""


BuildRule = Callable[[Any, Any], None]


class RestrictedUnpickler(pickle._Unpickler):  # the pure-Python unpickler, to restrict BUILD
    """Unpickles only what the allow-list names; refuses every other global and state.

    Args:
      data: the pickle's bytes.
      where: the file (and record) it came from, for messages.
      allowed_globals: (module, name) -> the object that name resolves to.
      build_rules: exact type -> rule(instance, state) that validates and applies a BUILD
        state (raising ValueError / TypeError to refuse it); any other type is refused.
      describe: what the allowed objects are, for the refusal message.
      unsafe_error: the exception type of a refusal.
      resolve_other: (module, name) -> a stand-in object or None (refused), for names an
        allow-list cannot list one by one.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, data: bytes, where: str, allowed_globals: Mapping[tuple[str, str], Any],
                 build_rules: Mapping[type, BuildRule], *, describe: str,
                 unsafe_error: type[Exception] = UnsafePickleError,
                 resolve_other: Callable[[str, str], Any] | None = None):
        super().__init__(io.BytesIO(data))
        self.where = where
        self._allowed = allowed_globals
        self._build_rules = build_rules
        self._describe = describe
        self._unsafe_error = unsafe_error
        self._resolve_other = resolve_other

    def find_class(self, module: str, name: str):
        module = _MODULE_ALIASES.get(module, module)
        allowed = self._allowed.get((module, name))
        if allowed is None and self._resolve_other is not None:
            allowed = self._resolve_other(module, name)
        if allowed is not None:
            return allowed
        raise self._unsafe_error(
            f"{self.where}: refusing to load global '{module}.{name}' named by the pickle: "
            f"only {self._describe} are allowed (loading it could run code)")

    def load_build(self):
        state = self.stack.pop()
        instance = self.stack[-1]
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state, slot_state = state
            if slot_state:
                raise self._unsafe_error(
                    f"{self.where}: the pickle sets slot attributes on a "
                    f"{type(instance).__name__}; refused")
        rule = self._build_rules.get(type(instance))
        if rule is None:
            raise self._unsafe_error(
                f"{self.where}: the pickle sets a state on a {type(instance).__name__}; only "
                f"{sorted(t.__name__ for t in self._build_rules)} may receive state")
        try:
            rule(instance, state)
        except (TypeError, ValueError) as err:
            raise self._unsafe_error(
                f"{self.where}: refused state of a {type(instance).__name__}: {err}") from err

    dispatch[pickle.BUILD[0]] = load_build


def _codecs_encode(text, encoding="utf-8"):
    # Protocol-2 pickles store `bytes` as `_codecs.encode(str, "latin1")`.
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise ValueError(f"_codecs.encode({reprlib.repr(text)}, {reprlib.repr(encoding)}): only "
                         "latin1 text")
    return text.encode("latin1")


def _empty_bytes(*args):
    # Protocol-2 pickles store an empty `bytes` as `bytes()`; a size would allocate it.
    if args:
        raise ValueError(f"bytes{reprlib.repr(args)}: only bytes() (empty) is supported")
    return b""


# Plain containers and values every allow-list may hold (none of them runs code).
PLAIN_GLOBALS: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("_codecs", "encode"): _codecs_encode,
    ("builtins", "bytes"): _empty_bytes,
}


def check_depth(value: Any, where: str, error: type[Exception],
                max_depth: int = MAX_DEPTH) -> None:
    """Refuses containers nested deeper than `max_depth` levels, or holding themselves.

    An iterative walk (never recursive itself); shared sub-objects are measured once.
    """
    heights: dict[int, int] = {}       # id -> levels below a finished container
    on_path: set[int] = set()
    path = [(value, iter(_children(value)), 0)]
    on_path.add(id(value))
    while path:
        node, children, height = path[-1]
        child = next(children, _DONE)
        if child is _DONE:
            path.pop()
            on_path.discard(id(node))
            heights[id(node)] = height
            if path:
                parent, siblings, parent_height = path[-1]
                path[-1] = (parent, siblings, max(parent_height, height + 1))
            continue
        if not _is_container(child):
            continue
        key = id(child)
        if key in on_path:
            raise error(f"{where}: the pickle holds a container that contains itself "
                        "(a reference cycle); refused")
        # The deepest path through the child: the levels above it plus those below it.
        if len(path) + heights.get(key, 0) >= max_depth:
            raise error(f"{where}: the pickle nests containers deeper than {max_depth} "
                        "levels; refused")
        if key in heights:
            path[-1] = (node, children, max(height, heights[key] + 1))
        else:
            on_path.add(key)
            path.append((child, iter(_children(child)), 0))


_DONE = object()


def _is_container(value) -> bool:
    return (isinstance(value, (dict, list, tuple, set, frozenset))
            or (isinstance(value, np.ndarray) and value.dtype == object)
            or hasattr(value, "__dict__") and isinstance(getattr(value, "__dict__"), dict))


def _children(value):
    if isinstance(value, dict):
        for key, item in value.items():
            yield key
            yield item
    elif isinstance(value, (list, tuple, set, frozenset)):
        yield from value
    elif isinstance(value, np.ndarray):
        if value.dtype == object:
            yield from value.flat
    elif hasattr(value, "__dict__"):
        yield from vars(value).values()


# ----------------------------------------------------------------------------- numpy

# One-character kinds of the plain dtypes; a number after the kind is the item size.
_PLAIN_DTYPE = re.compile(r"^[biufcSUO?][0-9]*$")
_PLAIN_KINDS = frozenset("biufcSUO")


class _NdarrayType:
    """What the global `numpy.ndarray` resolves to: a token `_reconstruct` accepts, never
    the class itself (calling the class on pickle-chosen arguments could view any memory)."""

    __slots__ = ()

    def __repr__(self):
        return "numpy.ndarray"


_NDARRAY = _NdarrayType()


def _plain_dtype(dtype, what: str) -> np.dtype:
    if not isinstance(dtype, np.dtype) or dtype.kind not in _PLAIN_KINDS or dtype.fields \
            or dtype.subdtype is not None:
        raise ValueError(f"{what}: dtype {reprlib.repr(dtype)} is not a plain dtype")
    return dtype


def _dtype(name, align=False, copy=False) -> np.dtype:
    """`numpy.dtype(name, align, copy)` for the names of plain dtypes only; always a copy,
    so the BUILD state that follows never changes numpy's shared builtin dtypes."""
    if not isinstance(name, str) or not _PLAIN_DTYPE.match(name):
        raise ValueError(f"numpy.dtype({reprlib.repr(name)}): only plain dtypes are supported")
    return np.dtype(name, align=False, copy=True)


def _build_dtype(dtype: np.dtype, state) -> None:
    # Only the state numpy itself writes for this dtype in some byte order: flags, sizes
    # and alignment from a file could otherwise break numpy's own invariants.
    byteorder = state[1] if isinstance(state, tuple) and len(state) > 1 else None
    if byteorder not in ("<", ">", "|", "="):
        raise ValueError(f"dtype state {reprlib.repr(state)} is not that of a plain dtype")
    expected = dtype.newbyteorder(byteorder) if byteorder in "<>" else dtype
    if expected.__reduce__()[2] != state:
        raise ValueError(f"dtype state {reprlib.repr(state)} is not that of a plain dtype")
    dtype.__setstate__(state)


def _reconstruct(subtype, shape, typecode) -> np.ndarray:
    """`numpy.core.multiarray._reconstruct`: an empty array that BUILD fills in."""
    if subtype is not _NDARRAY:
        raise ValueError(f"_reconstruct of {reprlib.repr(subtype)}: only numpy.ndarray is "
                         "supported")
    return np.ndarray((0,), np.uint8)


def _build_array(array: np.ndarray, state) -> None:
    # (version, shape, dtype, is_fortran, data): data is bytes, or a list for object arrays.
    if not (isinstance(state, tuple) and len(state) == 5 and state[0] == 1):
        raise ValueError(f"array state of {type(state).__name__} is not (1, shape, dtype, "
                         "fortran, data)")
    _, shape, dtype, fortran, data = state
    if not (isinstance(shape, tuple) and all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise ValueError(f"array shape {reprlib.repr(shape)} is not a tuple of ints >= 0")
    dtype = _plain_dtype(dtype, "array")
    if not isinstance(fortran, bool):
        raise ValueError(f"array order flag {reprlib.repr(fortran)} is not a bool")
    size = math.prod(shape)
    if dtype == object:
        if not isinstance(data, list) or len(data) != size:
            raise ValueError(f"object array of shape {shape} needs a list of {size} items")
    elif not isinstance(data, (bytes, bytearray)) or len(data) != size * dtype.itemsize:
        raise ValueError(f"array of shape {shape} and dtype {dtype} needs "
                         f"{size * dtype.itemsize} bytes of data")
    array.__setstate__(state)


def _scalar(dtype, data=None):
    """`numpy.core.multiarray.scalar(dtype, bytes)`: one numpy scalar of a plain dtype."""
    dtype = _plain_dtype(dtype, "scalar")
    if dtype == object or not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise ValueError(f"numpy scalar of dtype {dtype} needs {dtype.itemsize} bytes")
    return np.frombuffer(data, dtype)[0]


def _frombuffer(buffer, dtype, shape, order):
    """`numpy.core.numeric._frombuffer` (protocol 5 arrays): a copy of plain-dtype data."""
    dtype = _plain_dtype(dtype, "array")
    if isinstance(buffer, pickle.PickleBuffer):
        buffer = buffer.raw()
    if not (isinstance(shape, tuple) and all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise ValueError(f"array shape {reprlib.repr(shape)} is not a tuple of ints >= 0")
    if dtype == object or order not in ("C", "F") or not isinstance(
            buffer, (bytes, bytearray, memoryview)) or len(buffer) != math.prod(shape) * dtype.itemsize:
        raise ValueError(f"array of shape {shape} and dtype {dtype} needs "
                         f"{math.prod(shape) * dtype.itemsize} bytes of data")
    return np.frombuffer(buffer, dtype).reshape(shape, order=order).copy(order="K")


NUMPY_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    **{(module, "_reconstruct"): _reconstruct
       for module in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(module, "scalar"): _scalar
       for module in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(module, "_frombuffer"): _frombuffer
       for module in ("numpy.core.numeric", "numpy._core.numeric")},
}
NUMPY_BUILD_RULES: dict[type, BuildRule] = {np.ndarray: _build_array}
# Each plain dtype instance has its own class (numpy.dtypes.Float64DType, ...).
NUMPY_BUILD_RULES.update({type(np.dtype(kind)): _build_dtype for kind in "?bBhHiIlLqQefdgFDGSUO"})
