"""The allow-list unpickler (a2gnn_jax/checkpoints/safe_pickle.py) as the data-file reader uses it:
what numpy itself wrote comes back as numpy's own loader gives it, nothing else runs.

The reference is `pickle.loads` / `np.load(allow_pickle=True)` on trusted files."""
from __future__ import annotations

import argparse
import collections
import os
import pickle
import zipfile

import numpy as np
import pytest

from a2gnn_jax.checkpoints import safe_pickle
from a2gnn_jax.checkpoints.torch_reader import CheckpointError, read_checkpoint
from a2gnn_jax.data import gomatch_format as gf
from a2gnn_jax.data.records import BadSampleError
from conftest import require_shared


def save_npy(path, value):
    np.save(path, np.asarray(value, dtype=object), allow_pickle=True)
    return path


def assert_same_tree(ours, ref):
    """Equal values, types and array dtypes, recursively (the reference: numpy's loader)."""
    assert type(ours) is type(ref), (type(ours), type(ref))
    if isinstance(ref, dict):
        assert list(ours) == list(ref)
        for key in ref:
            assert_same_tree(ours[key], ref[key])
    elif isinstance(ref, (list, tuple)):
        assert len(ours) == len(ref)
        for a, b in zip(ours, ref):
            assert_same_tree(a, b)
    elif isinstance(ref, argparse.Namespace):
        assert_same_tree(vars(ours), vars(ref))
    elif isinstance(ref, np.ndarray):
        assert ours.dtype == ref.dtype and ours.shape == ref.shape
        if ref.dtype == object:
            for a, b in zip(ours.flat, ref.flat):
                assert_same_tree(a, b)
        else:
            np.testing.assert_array_equal(ours, ref)
    elif isinstance(ref, float) and np.isnan(ref):
        assert np.isnan(ours)
    else:
        assert ours == ref


PLAIN_VALUES = {
    "floats": np.arange(12, dtype=np.float64).reshape(3, 4) / 7,
    "big_endian": np.arange(5, dtype=">f4"),
    "fortran": np.asfortranarray(np.arange(6, dtype=np.int32).reshape(2, 3)),
    "types": [np.zeros(2, dt) + 1 for dt in (np.bool_, np.int8, np.uint16, np.int64,
                                               np.float16, np.complex128)],
    "text": np.array(["ab", "cde"]),
    "bytes": np.array([b"x", b"yz"]),
    "empty": np.zeros((0, 3)),
    "objects": np.array([{"a": 1}, None, [2, 3]], dtype=object),
    "scalars": [np.float64(1.5), np.int64(-3), np.bool_(True), np.uint8(7)],
    "namespace": argparse.Namespace(name="a.jpg", K=np.eye(3), w=640, topk=np.arange(3)),
    "containers": (collections.OrderedDict(b=1, a=2), {1, 2}, frozenset({"x"}), 1 + 2j,
                   b"raw", None, True, float("nan"), "é"),
}


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_pkl_of_plain_values_reads_as_pickle_does(tmp_path, protocol):
    path = tmp_path / "values.pkl"
    path.write_bytes(pickle.dumps(PLAIN_VALUES, protocol=protocol))

    assert_same_tree(gf.load_pickle(path), pickle.loads(path.read_bytes()))


def test_npy_of_plain_values_reads_as_numpy_does(tmp_path):
    path = save_npy(tmp_path / "values.npy", PLAIN_VALUES)

    assert_same_tree(gf.load_pickle(path), np.load(path, allow_pickle=True).item())


@pytest.mark.parametrize("name", ["fox_2d3d_q17every4-covis10.npy", "scene_points3d/test.npy"])
def test_released_files_read_as_numpy_does(name):
    path = require_shared("released_format/fox/data_processed") / name

    assert_same_tree(gf.load_pickle(path), np.load(path, allow_pickle=True).item())


class RunsCommand:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


@pytest.mark.parametrize("suffix", [".npy", ".pkl"])
def test_code_running_data_file_is_refused_without_running(tmp_path, suffix):
    marker = tmp_path / "pwned"
    value = {"fox": {"ims": {1: argparse.Namespace(name=RunsCommand(f"touch {marker}"))}}}
    path = tmp_path / f"data{suffix}"
    if suffix == ".npy":
        save_npy(path, value)
    else:
        path.write_bytes(pickle.dumps(value))

    with pytest.raises(gf.UnsafeDataError) as info:
        gf.load_pickle(path)

    message = str(info.value)
    assert str(path) in message and f"'{os.system.__module__}.system'" in message
    assert isinstance(info.value, BadSampleError)
    assert not marker.exists()


@pytest.mark.parametrize("value", [
    np.zeros(2, dtype=[("a", "f4"), ("b", "O")]),             # structured
    np.zeros(2, dtype="datetime64[s]"),
    np.zeros(2, dtype="V8"),
])
def test_arrays_of_other_dtypes_are_refused(tmp_path, value):
    path = tmp_path / "d.pkl"
    path.write_bytes(pickle.dumps({"x": value}))

    with pytest.raises(BadSampleError, match="d.pkl"):
        gf.load_pickle(path)


def test_tampered_dtype_flags_are_refused(tmp_path):
    # An object dtype whose state claims no reference-counted items (flags 0, not 63).
    data = pickle.dumps(np.array([None], dtype=object), protocol=2)
    tampered = data.replace(b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK?", b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00")
    assert tampered != data
    path = tmp_path / "flags.pkl"
    path.write_bytes(tampered)

    with pytest.raises(gf.UnsafeDataError, match="flags.pkl: refused state"):
        gf.load_pickle(path)


def test_array_data_of_the_wrong_size_is_refused(tmp_path):
    data = pickle.dumps(np.arange(4, dtype=np.int64), protocol=3)
    raw = np.arange(4, dtype=np.int64).tobytes()
    path = tmp_path / "short.pkl"
    path.write_bytes(data.replace(b"C" + bytes([len(raw)]) + raw, b"C\x08" + raw[:8]))

    with pytest.raises(gf.UnsafeDataError, match="needs 32 bytes"):
        gf.load_pickle(path)


def nested_list(depth: int) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


def nested_list_pickle(depth: int) -> bytes:
    """`nested_list(depth)` pickled by hand (the pickler itself recurses): EMPTY_LIST x
    (depth + 1), APPEND x depth."""
    return b"\x80\x02" + b"]" * (depth + 1) + b"a" * depth + b"."


def test_deep_nesting_is_refused_with_the_file_name(tmp_path):
    path = tmp_path / "deep.pkl"
    path.write_bytes(nested_list_pickle(5000))
    ok = tmp_path / "ok.pkl"
    ok.write_bytes(nested_list_pickle(safe_pickle.MAX_DEPTH - 1))

    with pytest.raises(BadSampleError, match=r"deep.pkl: .* deeper than 100 levels"):
        gf.load_pickle(path)
    assert gf.load_pickle(ok) == nested_list(safe_pickle.MAX_DEPTH - 1)


def test_reference_cycle_is_refused(tmp_path):
    cyclic: list = []
    cyclic.append([cyclic])
    path = tmp_path / "cycle.pkl"
    path.write_bytes(pickle.dumps({"a": cyclic}))

    with pytest.raises(BadSampleError, match="cycle.pkl: .* contains itself"):
        gf.load_pickle(path)


def test_shared_subtrees_are_measured_by_their_depth():
    # 60 levels, each holding the level below twice: 2**60 paths, one walk per object.
    level: list = []
    for _ in range(60):
        level = [level, level]
    safe_pickle.check_depth(level, "x", ValueError)
    with pytest.raises(ValueError, match="deeper than 40"):
        safe_pickle.check_depth(level, "x", ValueError, max_depth=40)
    # A shallow first sighting must not hide a deep second one.
    deep = nested_list(30)
    around = deep
    for _ in range(15):
        around = [around]
    safe_pickle.check_depth([deep, deep], "x", ValueError, max_depth=40)
    with pytest.raises(ValueError, match="deeper than 40"):
        safe_pickle.check_depth([deep, around], "x", ValueError, max_depth=40)


def test_deeply_nested_checkpoint_is_refused_with_the_file_name(tmp_path):
    path = tmp_path / "deep.ckpt"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("a/data.pkl", nested_list_pickle(5000))
        archive.writestr("a/byteorder", "little")

    with pytest.raises(CheckpointError, match=r"deep.ckpt: .* deeper than 100 levels"):
        read_checkpoint(path)


@pytest.mark.parametrize("header", [b"", b"\x93NUMPY\x03\x00", b"\x93NUMPY\x01\x00\x05\x00{'de"])
def test_broken_npy_header_names_the_file(tmp_path, header):
    path = tmp_path / "h.npy"
    path.write_bytes(header)

    with pytest.raises(BadSampleError, match="h.npy: unreadable or truncated"):
        gf.load_pickle(path)
