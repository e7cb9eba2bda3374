"""Helpers shared by several test modules (independent of the code under test): arrays,
random samples and loaders, small model configurations and batches, hand-written
torch-layout checkpoint files, a tiny training experiment."""
from __future__ import annotations

import collections
import functools
import io
import pathlib
import pickle
import sys
import time
import types
import zipfile

import cv2
import jax
import ml_dtypes
import numpy as np
import pytest

from a2gnn_jax.network import model as model_lib
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.data.records import BadSampleError, Sample
from a2gnn_jax.data.synthetic import SyntheticConfig
from a2gnn_jax.experiment import DataConfig, ExperimentConfig, SourceConfig, TrainConfig



def pad_dustbin_matrix(matrix: np.ndarray, n3d_max: int, n2d_max: int,
                       fill: float) -> np.ndarray:
    """(n3d+1, n2d+1) with dustbins last -> (n3d_max+1, n2d_max+1), dustbins last."""
    n3d, n2d = matrix.shape[0] - 1, matrix.shape[1] - 1
    out = np.full((n3d_max + 1, n2d_max + 1), fill, matrix.dtype)
    out[:n3d, :n2d] = matrix[:n3d, :n2d]
    out[:n3d, n2d_max] = matrix[:n3d, n2d]
    out[n3d_max, :n2d] = matrix[n3d, :n2d]
    out[n3d_max, n2d_max] = matrix[n3d, n2d]
    return out


def axis_angle_rotation(axis, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by `angle_rad` about `axis`: Rodrigues' formula, written out for the
    tests (independent of the code under test)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * cross + (1 - np.cos(angle_rad)) * cross @ cross


# ------------------------------------------------------------------ random samples and loaders
def random_sample(rng: np.random.Generator, num_2d: int, num_3d: int, name="s") -> Sample:
    """A sample with a random one-to-one partial assignment."""
    matched = rng.integers(0, min(num_2d, num_3d) + 1)
    rows = rng.choice(num_3d, matched, replace=False)
    cols = rng.choice(num_2d, matched, replace=False)
    matches = np.zeros((num_3d + 1, num_2d + 1), bool)
    matches[rows, cols] = True
    matches[:-1, -1] = ~matches[:-1, :-1].any(1)
    matches[-1, :-1] = ~matches[:-1, :-1].any(0)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return Sample(name=name, pts2d=f32(num_2d, 2), pts2d_pix=f32(num_2d, 2),
                  color2d=f32(num_2d, 3), pts3d=f32(num_3d, 2), pts3d_world=f32(num_3d, 3),
                  color3d=f32(num_3d, 3), matches_bin=matches, K=f32(3, 3), R=f32(3, 3),
                  t=f32(3), db_index=rng.integers(0, 3, num_3d).astype(np.int32),
                  point_ids=np.arange(num_3d), image_size=(640, 480))


class ToySource:
    """Seeded per index; every index divisible by `bad_every` is unusable."""

    def __init__(self, size=23, bad_every=7, fail_at=None, delay=0.0):
        self.size, self.bad_every, self.fail_at, self.delay = size, bad_every, fail_at, delay
        self.calls = 0

    def __len__(self):
        return self.size

    def get(self, index, rng):
        self.calls += 1
        time.sleep(self.delay)
        if index == self.fail_at:
            raise RuntimeError(f"source broke at {index}")
        if self.bad_every and index % self.bad_every == 0:
            raise BadSampleError(f"index {index} has no points")
        return random_sample(rng, int(rng.integers(10, 300)), int(rng.integers(10, 600)),
                             name=f"toy/{index}")

def run_batches(loader, count):
    out = []
    for batch in loader:
        out.append(batch)
        if len(out) == count:
            break
    return out


def assert_same_batches(first, second):
    assert len(first) == len(second)
    for a, b in zip(first, second):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# ------------------------------------------------------------------ small models and their batches
SMALL = dict(feature_dim=16, encoder_blocks=1, classifier_blocks=1, num_heads=4)
A2GNN_SMALL = ModelConfig(**SMALL)
GOMATCH_SMALL = ModelConfig(**SMALL, num_neighbors=10, num_groups=1, use_annular_branch=False,
                            use_angle_embedding=False, use_color_encoder=False,
                            classifier_input="features", mutual_fallback_max=4, loss_log_eps=0.0)
CONFIGS = {"a2gnn": A2GNN_SMALL, "gomatch": GOMATCH_SMALL}
SIZES = [(12, 15), (10, 11)]      # (n2d, n3d) per sample
M_MAX, N_MAX = 16, 18


def make_sample(rng, n2d, n3d):
    return {
        "pts2d": rng.uniform(-0.6, 0.6, (n2d, 2)).astype(np.float32),
        "pts3d": rng.uniform(-0.6, 0.6, (n3d, 2)).astype(np.float32),
        "color2d": rng.uniform(-1, 1, (n2d, 3)).astype(np.float32),
        "color3d": rng.uniform(-1, 1, (n3d, 3)).astype(np.float32),
    }


def pad_batch(samples, m_max, n_max, filler=False):
    """Stacks samples, garbage (not zeros) in the padding; optional all-padding filler."""
    rng = np.random.default_rng(99)
    count = len(samples) + int(filler)
    batch = {
        "pts2d": rng.normal(size=(count, m_max, 2)).astype(np.float32) * 5,
        "pts3d": rng.normal(size=(count, n_max, 2)).astype(np.float32) * 5,
        "color2d": rng.normal(size=(count, m_max, 3)).astype(np.float32),
        "color3d": rng.normal(size=(count, n_max, 3)).astype(np.float32),
        "mask2d": np.zeros((count, m_max), bool), "mask3d": np.zeros((count, n_max), bool),
        "sample_valid": np.arange(count) < len(samples),
    }
    for b, sample in enumerate(samples):
        n2d, n3d = len(sample["pts2d"]), len(sample["pts3d"])
        for side, n in (("2d", n2d), ("3d", n3d)):
            batch[f"pts{side}"][b, :n] = sample[f"pts{side}"]
            batch[f"color{side}"][b, :n] = sample[f"color{side}"]
            batch[f"mask{side}"][b, :n] = True
    return batch


@functools.lru_cache(maxsize=None)
def compiled_forward(config: ModelConfig):
    """`A2GNN(config).apply({"params": p}, batch)` jitted once per configuration: the
    tests that compare against the plain forward share its compiled programs (one per
    batch shape) instead of compiling a fresh lambda each."""
    net = model_lib.A2GNN(config)
    return jax.jit(lambda params, batch: net.apply({"params": params}, batch))


def random_params(config, seed=3):
    """Parameters in the model's shapes without compiling `init`: kernels
    U(+-1/sqrt(fan_in)) as torch's default, biases U(+-0.25), bin_score 1."""
    shapes = jax.eval_shape(lambda: model_lib.A2GNN(config).init(
        jax.random.PRNGKey(0), model_lib.dummy_batch(config))["params"])
    rng = np.random.default_rng(seed)

    def draw(leaf):
        if leaf.ndim == 0:
            return np.float32(1.0)
        bound = 1.0 / np.sqrt(leaf.shape[0]) if leaf.ndim >= 2 else 0.25
        return rng.uniform(-bound, bound, leaf.shape).astype(np.float32)
    return jax.tree_util.tree_map(draw, shapes)


def one_query_against_three(seed: int, n2d: int) -> tuple[dict, dict]:
    """(plain batch repeating one query over three database sides and a filler with no
    3D point, the same in the shared-query layout: 2D keys with batch 1)."""
    rng = np.random.default_rng(seed)
    query = make_sample(rng, n2d, 10)
    databases = [make_sample(rng, 14, n3d) for n3d in (15, 11, 18)]
    samples = [{**db, "pts2d": query["pts2d"], "color2d": query["color2d"]} for db in databases]
    repeated = pad_batch(samples, M_MAX, N_MAX, filler=True)
    for key in ("pts2d", "color2d", "mask2d"):
        repeated[key][-1] = repeated[key][0]
    shared = {**repeated, **{key: repeated[key][:1] for key in ("pts2d", "color2d", "mask2d")}}
    return repeated, shared


# ------------------------------------------------------------------ a fake torch.save
STORAGE_NAMES = {
    np.dtype(np.float32): "FloatStorage", np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float16): "HalfStorage", np.dtype(ml_dtypes.bfloat16): "BFloat16Storage",
    np.dtype(np.int64): "LongStorage", np.dtype(np.int32): "IntStorage",
    np.dtype(np.int16): "ShortStorage", np.dtype(np.int8): "CharStorage",
    np.dtype(np.uint8): "ByteStorage", np.dtype(np.bool_): "BoolStorage",
    np.dtype(np.complex64): "ComplexFloatStorage",
}


class FakeStorage:
    def __init__(self, key: str, flat: np.ndarray):
        self.key, self.flat = key, flat


class FakeTensor:
    """A view of `base` (a numpy view of a FakeStorage's flat array) pickled torch's way."""

    def __init__(self, storage: FakeStorage, view: np.ndarray, parameter: bool = False):
        itemsize = storage.flat.itemsize
        start = view.__array_interface__["data"][0] - storage.flat.__array_interface__["data"][0]
        self.storage, self.offset = storage, start // itemsize
        self.size = tuple(view.shape)
        self.stride = tuple(s // itemsize for s in view.strides)
        self.parameter = parameter

    def __reduce_ex__(self, protocol):
        utils = sys.modules["torch._utils"]
        tensor = (utils._rebuild_tensor_v2,
                  (self.storage, self.offset, self.size, self.stride, False,
                   collections.OrderedDict()))
        if not self.parameter:
            return tensor
        inner = FakeTensor.__new__(FakeTensor)
        inner.__dict__.update(self.__dict__, parameter=False)
        return (utils._rebuild_parameter, (inner, True, collections.OrderedDict()))


@pytest.fixture
def fake_torch(monkeypatch):
    """Registers fake `torch`, `torch._utils` and Lightning modules for pickling."""
    modules = {}

    def module(name):
        mod = types.ModuleType(name)
        monkeypatch.setitem(sys.modules, name, mod)
        modules[name] = mod
        return mod

    torch, utils = module("torch"), module("torch._utils")
    torch._utils = utils
    for storage_name in STORAGE_NAMES.values():
        cls = type(storage_name, (), {"__module__": "torch"})
        setattr(torch, storage_name, cls)

    def _rebuild_tensor_v2(*args):
        raise AssertionError("only pickled, never called")

    def _rebuild_parameter(*args):
        raise AssertionError("only pickled, never called")

    for fn in (_rebuild_tensor_v2, _rebuild_parameter):
        fn.__module__, fn.__qualname__ = "torch._utils", fn.__name__
        setattr(utils, fn.__name__, fn)

    module("pytorch_lightning")
    module("pytorch_lightning.utilities")
    parsing = module("pytorch_lightning.utilities.parsing")
    parsing.AttributeDict = type("AttributeDict", (dict,),
                                 {"__module__": "pytorch_lightning.utilities.parsing"})
    module("pytorch_lightning.callbacks")
    checkpoint_module = module("pytorch_lightning.callbacks.model_checkpoint")
    checkpoint_module.ModelCheckpoint = type(
        "ModelCheckpoint", (), {"__module__": "pytorch_lightning.callbacks.model_checkpoint"})
    return types.SimpleNamespace(torch=torch, utils=utils, AttributeDict=parsing.AttributeDict,
                                 ModelCheckpoint=checkpoint_module.ModelCheckpoint)


def storage_bytes(flat: np.ndarray, byteorder: str) -> bytes:
    if byteorder == "little" or flat.itemsize == 1:
        return flat.tobytes()
    if flat.dtype == ml_dtypes.bfloat16:
        return flat.view(np.uint16).astype(">u2").tobytes()
    return flat.astype(flat.dtype.newbyteorder(">")).tobytes()


def write_torch_zip(path, obj, storages, byteorder="little", archive="archive"):
    """Writes `obj` as torch.save would (zip format, pickle protocol 2)."""
    torch = sys.modules["torch"]

    class Pickler(pickle.Pickler):
        def persistent_id(self, value):
            if isinstance(value, FakeStorage):
                type_name = STORAGE_NAMES[value.flat.dtype]
                return ("storage", getattr(torch, type_name), value.key, "cpu", value.flat.size)
            return None

    buffer = io.BytesIO()
    Pickler(buffer, protocol=2).dump(obj)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(f"{archive}/data.pkl", buffer.getvalue())
        zf.writestr(f"{archive}/byteorder", byteorder)
        for storage in storages:
            zf.writestr(f"{archive}/data/{storage.key}", storage_bytes(storage.flat, byteorder))
        zf.writestr(f"{archive}/version", "3\n")
    return path


# ------------------------------------------------------------------ a tiny training experiment
TINY_FIELDS = dict(feature_dim=32, encoder_blocks=1, classifier_blocks=1)
TINY = ModelConfig(**TINY_FIELDS)
POINTS = 32
LR = 1e-3
RPTHRES = 0.01
SCENE = SyntheticConfig(max_keypoints=256, sfm_features=1024)


def tiny_experiment(steps: int, eval_every: int, model: ModelConfig = TINY) -> ExperimentConfig:
    """Synthetic data capped at 32 points per side, batch 2, one pad size."""
    data = DataConfig(
        train=(SourceConfig(kind="synthetic", num_samples=8, seed=0, scene=SCENE),),
        val=(SourceConfig(kind="synthetic", num_samples=2, seed=1, scene=SCENE),),
        npts=(16, POINTS), val_npts=(10, POINTS), buckets=(POINTS,), val_buckets=(POINTS,),
        prefetch=1)
    train = TrainConfig(steps=steps, batch_size=2, val_batch_size=2, lr=LR, rpthres=RPTHRES,
                        log_every=1, eval_every=eval_every, pose_threads=1)
    return ExperimentConfig(model=model, data=data, train=train)

def leaves(tree):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(jax.device_get(tree))]


# ------------------------------------------------------------------ small photo folders
def downscale(source: pathlib.Path, target: pathlib.Path, size: int) -> None:
    """Writes `source` resized so its longer side is `size` pixels (SfM on it: seconds)."""
    image = cv2.imread(str(source), cv2.IMREAD_COLOR)
    scale = size / max(image.shape[:2])
    width, height = round(image.shape[1] * scale), round(image.shape[0] * scale)
    cv2.imwrite(str(target), cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA))


def downscaled_photos(source_dir: pathlib.Path, folder: pathlib.Path, first: int, count: int,
                      size: int) -> pathlib.Path:
    """`count` photos of `source_dir` from the `first` by name, downscaled into
    `folder`/images; returns that folder."""
    names = sorted(path.name for path in source_dir.iterdir())[first:first + count]
    images = folder / "images"
    images.mkdir()
    for name in names:
        downscale(source_dir / name, images / name, size)
    return images
