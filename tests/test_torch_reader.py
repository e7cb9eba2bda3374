"""torch_reader against hand-written torch-layout zip files and the shared reference checkpoints.

The hand-written files emulate `torch.save`: a protocol-2 pickle whose tensors reduce to
`torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` and whose storages
are persistent ids `('storage', torch.<T>Storage, key, 'cpu', numel)`, the raw storages in
`<archive>/data/<key>`. The names live in fake `torch` modules registered in
`sys.modules` for the duration of a test only. Expected values are numpy views of the
same base arrays, so offsets and strides are checked against numpy's own indexing.
"""
from __future__ import annotations

import argparse
import ast
import collections
import os
import pickle
import zipfile

import numpy as np
import pytest

from a2gnn_jax.checkpoints import torch_reader
from a2gnn_jax.checkpoints.torch_reader import (CheckpointError, UnsafeCheckpointError,
                                                read_checkpoint, read_state_dict)
from conftest import require_shared

from helpers import (STORAGE_NAMES, FakeStorage, FakeTensor, fake_torch,  # noqa: F401 (fixture)
                     write_torch_zip)


def sample_values(dtype, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return rng.random(n) > 0.5
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, n, endpoint=True, dtype=dtype)
    if dtype.kind == "c":
        return (rng.normal(size=n) + 1j * rng.normal(size=n)).astype(dtype)
    return (rng.normal(size=n) * 100).astype(dtype)


def assert_same(actual: np.ndarray, expected: np.ndarray):
    assert actual.dtype == expected.dtype
    assert actual.shape == expected.shape
    assert actual.flags.c_contiguous
    # Bitwise, so -0.0 / NaN payloads / bfloat16 rounding cannot hide a wrong copy.
    assert np.ascontiguousarray(expected).tobytes() == actual.tobytes()


# -------------------------------------------------------------- hand-written checkpoints

@pytest.mark.parametrize("byteorder", ["little", "big"])
@pytest.mark.parametrize("dtype", list(STORAGE_NAMES), ids=lambda d: d.name)
def test_dtypes_views_offsets_and_byteorder(tmp_path, fake_torch, dtype, byteorder):
    flat = sample_values(dtype, 60, seed=3)
    storage = FakeStorage("0", flat)
    base = flat[:48].reshape(4, 12)
    views = {
        "contiguous": base,
        "transposed": base.T,                     # strides (1, 12)
        "offset_and_steps": base[1:, 2::3],       # offset 14, strides (12, 3)
        "tail_offset": flat[50:57],               # offset 50
        "scalar": flat[59:60].reshape(()),        # 0-d at offset 59
        "empty": flat[5:5].reshape(0, 3),
    }
    state = collections.OrderedDict(
        (name, FakeTensor(storage, view)) for name, view in views.items())
    path = write_torch_zip(tmp_path / "m.pth", state, [storage], byteorder)

    loaded = read_state_dict(path)

    assert list(loaded) == list(views)
    for name, view in views.items():
        assert_same(loaded[name], view)


def test_shared_storage_gives_equal_independent_arrays(tmp_path, fake_torch):
    flat = sample_values(np.float32, 24)
    storage = FakeStorage("7", flat)
    state = {"enc2d.weight": FakeTensor(storage, flat.reshape(2, 12)),
             "enc3d.weight": FakeTensor(storage, flat.reshape(2, 12)),
             "enc3d.bias": FakeTensor(storage, flat[4:8])}
    path = write_torch_zip(tmp_path / "shared.pth", state, [storage])

    loaded = read_state_dict(path)

    assert_same(loaded["enc2d.weight"], flat.reshape(2, 12))
    assert_same(loaded["enc3d.weight"], flat.reshape(2, 12))
    assert_same(loaded["enc3d.bias"], flat[4:8])
    loaded["enc2d.weight"][0, 4] = 12345.0
    assert loaded["enc3d.weight"][0, 4] == flat[4]
    assert loaded["enc3d.bias"][0] == flat[4]


@pytest.mark.parametrize("hparams_kind", ["attribute_dict", "namespace", "dict"])
def test_lightning_checkpoint(tmp_path, fake_torch, hparams_kind):
    weight = sample_values(np.float32, 6, seed=1)
    moment = sample_values(np.float32, 6, seed=2)
    step_count = np.array([5], np.int64)
    storages = [FakeStorage("0", weight), FakeStorage("1", moment), FakeStorage("2", step_count)]
    hparams = {"matcher_class": "OTMatcherCls", "att_layers": ["self", "cross"], "lr": 1e-3,
               "npts": (10, 1024), "share_kp2d_enc": True}
    wrapped = {"attribute_dict": lambda: fake_torch.AttributeDict(hparams),
               "namespace": lambda: argparse.Namespace(**hparams),
               "dict": lambda: dict(hparams)}[hparams_kind]()
    checkpoint = {
        "epoch": 3,
        "global_step": 70,
        "pytorch-lightning_version": "1.5.10",
        "state_dict": collections.OrderedDict(
            [("matcher.w", FakeTensor(storages[0], weight.reshape(2, 3), parameter=True))]),
        "callbacks": {fake_torch.ModelCheckpoint: {
            "best_model_score": FakeTensor(storages[2], step_count.reshape(())),
            "dirpath": "/x"}},
        "optimizer_states": [{"state": {0: {"step": 5,
                                            "exp_avg": FakeTensor(storages[1], moment)}},
                              "param_groups": [{"lr": 1e-3, "betas": (0.9, 0.999),
                                                "params": [0]}]}],
        "hyper_parameters": wrapped,
    }
    path = write_torch_zip(tmp_path / "last.ckpt", checkpoint, storages)

    ckpt = read_checkpoint(path)

    assert list(ckpt.state_dict) == ["matcher.w"]
    assert_same(ckpt.state_dict["matcher.w"], weight.reshape(2, 3))
    assert type(ckpt.hyper_parameters) is dict
    assert ckpt.hyper_parameters == hparams
    assert set(ckpt.extra) == {"epoch", "global_step", "pytorch-lightning_version",
                               "callbacks", "optimizer_states"}
    assert (ckpt.extra["epoch"], ckpt.extra["global_step"]) == (3, 70)
    callback_state = ckpt.extra["callbacks"][
        "pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint"]
    assert_same(callback_state["best_model_score"], step_count.reshape(()))
    adam = ckpt.extra["optimizer_states"][0]
    assert_same(adam["state"][0]["exp_avg"], moment)
    assert adam["param_groups"][0]["betas"] == (0.9, 0.999)


@pytest.mark.parametrize("layout", ["plain", "model", "state_dict"])
def test_state_dict_layouts(tmp_path, fake_torch, layout):
    flat = sample_values(np.int64, 5)
    storage = FakeStorage("0", flat)
    state = collections.OrderedDict([("b", FakeTensor(storage, flat[:2])),
                                     ("a", FakeTensor(storage, flat[2:]))])
    obj = {"plain": state, "model": {"model": state, "epoch": 1},
           "state_dict": {"state_dict": state}}[layout]
    path = write_torch_zip(tmp_path / "x.pth", obj, [storage])

    loaded = read_state_dict(path)

    assert list(loaded) == ["b", "a"]
    assert_same(loaded["b"], flat[:2])
    assert_same(loaded["a"], flat[2:])


# ------------------------------------------------------------------------ hostile files

class RunsCommand:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def test_malicious_global_is_refused_without_running(tmp_path, fake_torch):
    marker = tmp_path / "pwned"
    obj = {"state_dict": {"w": RunsCommand(f"touch {marker}")}}
    path = write_torch_zip(tmp_path / "evil.ckpt", obj, [])

    with pytest.raises(UnsafeCheckpointError) as info:
        read_checkpoint(path)

    assert f"'{os.system.__module__}.system'" in str(info.value)
    assert str(path) in str(info.value)
    assert not marker.exists()


@pytest.mark.parametrize("module,name", [("builtins", "eval"), ("__builtin__", "exec"),
                                         ("torch", "load"), ("torch._utils", "_rebuild_qtensor"),
                                         ("numpy", "load"), ("copyreg", "_reconstructor")])
def test_any_other_global_is_refused(tmp_path, module, name):
    data = b"\x80\x02c" + f"{module}\n{name}\n".encode() + b"."
    path = tmp_path / "g.ckpt"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("a/data.pkl", data)

    with pytest.raises(UnsafeCheckpointError, match=f"{name}'"):
        read_checkpoint(path)


def test_setting_attributes_on_allowed_functions_is_refused(tmp_path):
    defaults = torch_reader._rebuild_tensor_v2.__defaults__
    # GLOBAL _rebuild_tensor_v2; state (None, {"__defaults__": (1,)}); BUILD -> setattr.
    data = (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\nN}X\x0c\x00\x00\x00__defaults__"
            b"K\x01\x85s\x86b.")
    path = tmp_path / "b.ckpt"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("a/data.pkl", data)

    with pytest.raises(UnsafeCheckpointError, match="slot attributes"):
        read_checkpoint(path)
    assert torch_reader._rebuild_tensor_v2.__defaults__ == defaults


def test_view_outside_its_storage_is_refused(tmp_path, fake_torch):
    flat = sample_values(np.float32, 10)
    storage = FakeStorage("0", flat)
    tensor = FakeTensor(storage, flat[:4])
    tensor.stride = (3,)               # elements 0, 3, 6, 9: the last one fits
    ok = write_torch_zip(tmp_path / "ok.pth", {"w": tensor}, [storage])
    assert_same(read_state_dict(ok)["w"], flat[::3])
    tensor.offset = 1                  # elements 1 ... 10: one past the end
    bad = write_torch_zip(tmp_path / "bad.pth", {"w": tensor}, [storage])

    with pytest.raises(CheckpointError, match="reaches element 10 of storage data/0"):
        read_state_dict(bad)


def test_storage_record_of_wrong_length_is_refused(tmp_path, fake_torch):
    flat = sample_values(np.float64, 8)
    storage = FakeStorage("0", flat)
    path = write_torch_zip(tmp_path / "short.pth", {"w": FakeTensor(storage, flat)}, [])
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("archive/data/0", flat[:7].tobytes())

    with pytest.raises(CheckpointError, match=r"data/0 holds 56 bytes, expected 64"):
        read_state_dict(path)


def test_missing_storage_record(tmp_path, fake_torch):
    flat = sample_values(np.float32, 3)
    path = write_torch_zip(tmp_path / "m.pth", {"w": FakeTensor(FakeStorage("5", flat), flat)}, [])

    with pytest.raises(CheckpointError, match="archive/data/5 is missing"):
        read_state_dict(path)


@pytest.fixture
def valid_file(tmp_path, fake_torch):
    flat = np.arange(4096, dtype=np.float32)
    storage = FakeStorage("0", flat)
    return write_torch_zip(tmp_path / "valid.pth", {"w": FakeTensor(storage, flat)}, [storage])


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_zip(valid_file, keep):
    data = valid_file.read_bytes()
    valid_file.write_bytes(data[: int(len(data) * keep)])

    with pytest.raises(CheckpointError, match="corrupt or truncated zip") as info:
        read_state_dict(valid_file)
    assert str(valid_file) in str(info.value)


def test_corrupt_storage_bytes(valid_file):
    data = bytearray(valid_file.read_bytes())
    at = data.find(np.float32(1000.0).tobytes())
    data[at] ^= 0xFF
    valid_file.write_bytes(bytes(data))

    with pytest.raises(CheckpointError, match="data/0 is corrupt") as info:
        read_state_dict(valid_file)
    assert str(valid_file) in str(info.value)


def test_legacy_format_is_not_supported(tmp_path):
    path = tmp_path / "old.pth"
    path.write_bytes(pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2) + pickle.dumps(1001))

    with pytest.raises(CheckpointError, match="legacy .* not supported"):
        read_checkpoint(path)


@pytest.mark.parametrize("content", [b"", b"hello world", b"\x89HDF\r\n"])
def test_not_a_checkpoint(tmp_path, content):
    path = tmp_path / "x.ckpt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        read_checkpoint(path)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        read_checkpoint(tmp_path / "absent.ckpt")


def test_non_tensor_in_state_dict(tmp_path, fake_torch):
    path = write_torch_zip(tmp_path / "x.pth", {"state_dict": {"w": [1.0, 2.0]}}, [])
    with pytest.raises(CheckpointError, match="entry 'w' is a list, not a tensor"):
        read_state_dict(path)


# --------------------------------------------------------- the shared reference files

REFERENCE_HPARAMS = {
    "matcher_class": "OTMatcherCls", "p3d_type": "bvs", "share_kp2d_enc": True,
    "att_layers": ["self", "cross", "self"], "lr": 0.001, "batch": 16, "rpthres": 0.01,
    "inls2d_thres": 0.001, "outlier_rate": [0.5, 0.5], "npts": [100, 1024], "topk": 1,
    "p2d_type": "sift", "dataset": "megadepth"}


def read_keys_txt(path):
    rows = []
    for line in path.read_text().splitlines():
        name, shape, dtype = line.split("\t")
        rows.append((name, tuple(ast.literal_eval(shape)), dtype))
    return rows


@pytest.mark.parametrize("fixture,n_tensors", [("parity", 295), ("parity_gomatch", 195)])
def test_reference_checkpoint(fixture, n_tensors):
    folder = require_shared(fixture)
    ckpt = read_checkpoint(folder / "reference.ckpt")
    sd = ckpt.state_dict

    expected = read_keys_txt(folder / "keys.txt")
    assert len(expected) == n_tensors
    assert [(k, v.shape, str(v.dtype)) for k, v in sd.items()] == expected
    assert ckpt.hyper_parameters == REFERENCE_HPARAMS
    assert ckpt.extra == {"epoch": 0, "global_step": 40}

    # The shared keypoint encoder: the same values under both names.
    kp2d = {k: v for k, v in sd.items() if ".kp2d_enc." in k}
    assert len(kp2d) == 74
    for name, value in kp2d.items():
        np.testing.assert_array_equal(sd[name.replace(".kp2d_enc.", ".kp3d_enc.")], value)

    # The dustbin cost is the learned bin_score (reference outputs, independent of us).
    case = np.load(folder / "case_10x12.npz")
    assert sd["matcher.raw_matcher.bin_score"] == case["ot_cost"][-1, -1]

    # Every tensor is one whole storage record, byte for byte; every record is used.
    with zipfile.ZipFile(folder / "reference.ckpt") as zf:
        records = {zf.read(n) for n in zf.namelist() if "/data/" in n}
    used = {v.tobytes() for v in sd.values()}
    assert used == records
