"""Fuzzing the two readers of untrusted files: random mutations of small files cut from
the shared fixtures (a checkpoint of the reference's smallest tensors; a released-format
dataset of a few fox images), each read back. A reader may accept a mutation or refuse it
with its own error (CheckpointError / BadSampleError); any other exception is a bug.

The default run makes a few hundred mutations per reader (seconds); the slow variant a
few thousand.
"""
from __future__ import annotations

import argparse
import io
import pickle
import traceback
import zipfile

import numpy as np
import pytest
import yaml

from a2gnn_jax.checkpoints.torch_reader import CheckpointError, read_checkpoint, read_state_dict
from a2gnn_jax.data import gomatch_format as gf
from a2gnn_jax.data.records import BadSampleError
from conftest import require_shared
from helpers import FakeStorage, FakeTensor, fake_torch, write_torch_zip  # noqa: F401


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """1-4 random edits: flip a bit, overwrite / insert / delete a run of bytes, truncate,
    or set a byte to an interesting value (0, 0xff, a pickle opcode's neighbour)."""
    data = bytearray(data)
    for _ in range(rng.integers(1, 5)):
        if not data:
            break
        at = int(rng.integers(len(data)))
        kind = rng.integers(6)
        if kind == 0:
            data[at] ^= 1 << int(rng.integers(8))
        elif kind == 1:
            run = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
            data[at:at + len(run)] = run
        elif kind == 2:
            data[at:at] = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        elif kind == 3:
            del data[at:at + int(rng.integers(1, 9))]
        elif kind == 4:
            del data[at:]
        else:
            data[at] = int(rng.choice([0, 0xFF, 0x7F, 0x80, (data[at] + 1) % 256]))
    return bytes(data)


def fuzz(read, write, originals: list[bytes], allowed: type[Exception], count: int, seed: int):
    """Feeds `count` mutations to `read()` after `write(index, bytes)`; collects the others."""
    rng = np.random.default_rng(seed)
    crashes, refused = [], 0
    crash_kinds = set()
    for trial in range(count):
        index = int(rng.integers(len(originals)))
        write(index, mutate(originals[index], rng))
        try:
            read()
        except allowed:
            refused += 1
        except Exception:  # noqa: BLE001 - any other exception is what the fuzz looks for
            crashes.append(f"trial {trial} (file {index}): {traceback.format_exc(limit=-3)}")
    assert not crashes, f"{len(crashes)} crash(es); first:\n{crashes[0]}"
    assert refused > count // 4, refused        # the mutations do reach the refusals


# ------------------------------------------------------------------------ checkpoints

@pytest.fixture
def small_checkpoint_parts(fake_torch, tmp_path):
    """(data.pkl, storage records) of the reference's 12 smallest tensors, torch's layout."""
    state = read_state_dict(require_shared("parity/reference.ckpt"))
    names = sorted(state, key=lambda name: (state[name].size, name))[:12]
    storages, tensors = [], {}
    for index, name in enumerate(names):
        storage = FakeStorage(str(index), np.ascontiguousarray(state[name]).reshape(-1))
        storages.append(storage)
        tensors[name] = FakeTensor(storage, storage.flat.reshape(state[name].shape))
    path = write_torch_zip(tmp_path / "small.ckpt", {"state_dict": tensors,
                                                      "hyper_parameters": {"lr": 1e-3}},
                           storages)
    assert read_state_dict(path).keys() == set(names)
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}, path


def _checkpoint_fuzz(parts, tmp_path, count, seed):
    records, original_zip = parts
    target = tmp_path / "mutated.ckpt"
    pickle_name = next(name for name in records if name.endswith("data.pkl"))
    originals = [records[pickle_name], original_zip.read_bytes()]

    def write(index, data):
        if index == 1:                       # the archive's own bytes
            target.write_bytes(data)
            return
        with zipfile.ZipFile(target, "w", zipfile.ZIP_STORED) as archive:
            for name, value in records.items():
                archive.writestr(name, data if name == pickle_name else value)

    fuzz(lambda: read_checkpoint(target), write, originals, CheckpointError, count, seed)


def test_checkpoint_reader_survives_mutations(small_checkpoint_parts, tmp_path):
    _checkpoint_fuzz(small_checkpoint_parts, tmp_path, 200, seed=0)


@pytest.mark.slow
def test_checkpoint_reader_survives_many_mutations(small_checkpoint_parts, tmp_path):
    _checkpoint_fuzz(small_checkpoint_parts, tmp_path, 5000, seed=1)


# ------------------------------------------------------------------------- data files

@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    """The fox data, points and keypoint files cut to 2 queries and their top-2 images."""
    fox = require_shared("released_format/fox")
    processed = fox / "data_processed"
    data = np.load(processed / "fox_2d3d_q17every4-covis10.npy", allow_pickle=True).item()
    scene = data["fox"]
    queries = scene["qids"][:2]
    keep = set(queries)
    for query in queries:
        scene["ims"][query].topk = scene["ims"][query].topk[:2]
        keep.update(int(i) for i in scene["ims"][query].topk)
    images = {i: scene["ims"][i] for i in sorted(keep)}
    observed = set()
    for info in images.values():
        info.pts3d = info.pts3d[:40]
        observed.update(int(p) for p in info.pts3d)
    points = np.load(processed / "scene_points3d/test.npy", allow_pickle=True).item()
    features = np.load(processed / "desc_cache/SIFT1024/fox.npy", allow_pickle=True).item()
    root = tmp_path_factory.mktemp("small_fox")
    files = {
        "data_processed/fox.npy": {"fox": {"ims": images, "qids": queries}},
        "data_processed/scene_points3d/test.npy":
            {"fox": {p: points["fox"][p] for p in sorted(observed)}},
        "data_processed/desc_cache/SIFT1024/fox.npy":
            {i: {"kpts": features[i]["kpts"][:60], "color": features[i]["color"][:60]}
             for i in images},
    }
    originals = []
    for relative, value in files.items():
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(value, dtype=object), allow_pickle=True)
        originals.append(buffer.getvalue())
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_bytes(originals[-1])
    (root / "datasets.yml").write_text(yaml.safe_dump({"fox": dict(
        data_dir=".", data_processed_dir="data_processed", data_file="fox.npy",
        splits={"test": ["fox"]})}))
    config = gf.read_dataset_config(root / "datasets.yml", "fox")
    (loaded,) = gf.load_scenes(root, config, "test")
    assert loaded.query_ids == queries
    return root, list(files), originals


def _data_fuzz(small_dataset, count, seed):
    root, relatives, originals = small_dataset

    def write(index, data):
        for i, relative in enumerate(relatives):     # one mutated file, the others intact
            (root / relative).write_bytes(data if i == index else originals[i])

    def read():
        config = gf.read_dataset_config(root / "datasets.yml", "fox")
        gf.load_scenes(root, config, "test", on_bad="skip")

    try:
        fuzz(read, write, originals, BadSampleError, count, seed)
    finally:
        write(-1, b"")


def test_data_reader_survives_mutations(small_dataset):
    _data_fuzz(small_dataset, 200, seed=0)


@pytest.mark.slow
def test_data_reader_survives_many_mutations(small_dataset):
    _data_fuzz(small_dataset, 5000, seed=1)
