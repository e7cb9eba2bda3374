"""Stored files are checked for sense on read, not only for shape: parameter checkpoints
(digests, finiteness), the database cache (entry digests, content, counts), map.npz
(finite values, rotations, cameras, indices) and the released data format.

Byte flips at seeded random offsets of an orbax parameter blob and of a cache entry must
be refused, naming the file."""
from __future__ import annotations

import hashlib
import json
import pathlib
import shutil
import zipfile

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
import yaml

from a2gnn_jax.inference import database_cache as cache_lib
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import ModelConfig, to_dict
from a2gnn_jax.data import gomatch_format as gf
from a2gnn_jax.data.records import BadSampleError, ImageRecord, Scene
from a2gnn_jax.map import mapfile
from conftest import REPO_ROOT
from helpers import A2GNN_SMALL, axis_angle_rotation, make_sample, random_params

FLIP_SEEDS = range(6)
CONFIG = ModelConfig(num_neighbors=10, num_groups=1, layers=("self", "cross"),
                     use_annular_branch=False, classifier_input="features", loss_log_eps=0.0)


def flip(path: pathlib.Path, offset: int, count: int = 8) -> None:
    """Inverts `count` bytes of `path` from `offset` on."""
    data = bytearray(path.read_bytes())
    for index in range(offset, min(offset + count, len(data))):
        data[index] ^= 0xFF
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------------- checkpoints
def checkpoint_params(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"encoder": {"kernel": rng.normal(size=(64, 256)).astype(np.float32),
                        "bias": rng.normal(size=(256,)).astype(np.float32)},
            "bin_score": np.float32(1.5).reshape(()),
            "counts": np.arange(6, dtype=np.int32)}


def sha256_of(array: np.ndarray) -> str:
    """The digest the format documents: sha256 of "<dtype name>:<shape>;" then the bytes."""
    array = np.asarray(array)
    return hashlib.sha256(f"{array.dtype.name}:{tuple(array.shape)};".encode()
                          + array.tobytes(order="C")).hexdigest()


def assert_identical(actual: dict, expected: dict) -> None:
    flat_a = jax.tree_util.tree_flatten_with_path(actual)[0]
    flat_e = jax.tree_util.tree_flatten_with_path(expected)[0]
    assert [path for path, _ in flat_a] == [path for path, _ in flat_e]
    for (_, a), (_, e) in zip(flat_a, flat_e):
        a, e = np.asarray(a), np.asarray(e)
        assert (a.dtype, a.shape, a.tobytes()) == (e.dtype, e.shape, e.tobytes())


def test_digest_file_lists_every_parameter(tmp_path):
    params = checkpoint_params()
    target = orbax_io.save_params(tmp_path / "ckpt", params, CONFIG)
    stored = json.loads((target / orbax_io.DIGEST_FILE).read_text())
    assert stored["leaves"] == {
        "encoder/kernel": sha256_of(params["encoder"]["kernel"]),
        "encoder/bias": sha256_of(params["encoder"]["bias"]),
        "bin_score": sha256_of(params["bin_score"]),
        "counts": sha256_of(params["counts"])}
    restored, _, _ = orbax_io.restore_params(target)
    assert_identical(restored, params)


def parameter_blob(checkpoint: pathlib.Path) -> pathlib.Path:
    """The orbax data file holding the parameter values: the largest file (the values
    are stored zstd-compressed, so they cannot be searched for)."""
    files = [path for path in (checkpoint / orbax_io.PARAMS_DIR).rglob("*") if path.is_file()]
    return max(files, key=lambda path: path.stat().st_size)


@pytest.mark.parametrize("seed", [*FLIP_SEEDS, "start"])
def test_byte_flips_in_the_parameter_blob_are_refused(tmp_path, seed):
    """Seeded random offsets, and the blob's first bytes (its zstd frame header)."""
    params = checkpoint_params()
    original = orbax_io.save_params(tmp_path / "original", params, CONFIG)
    blob = parameter_blob(original)
    # Random floats hardly compress: this file holds the 64 KiB kernel.
    assert blob.stat().st_size >= 0.8 * params["encoder"]["kernel"].nbytes
    damaged = tmp_path / "damaged"
    shutil.copytree(original, damaged)
    offset = 0 if seed == "start" else int(np.random.default_rng(seed).integers(
        blob.stat().st_size))
    flip(damaged / blob.relative_to(original), offset)

    with pytest.raises(orbax_io.CheckpointError) as info:
        orbax_io.restore_params(damaged)
    message = str(info.value)
    assert str(damaged) in message
    if "sha256" in message:         # the values changed: the damaged leaf is named
        assert "'encoder/kernel'" in message and orbax_io.DIGEST_FILE in message
    else:                           # the container broke: the folder is still named
        assert "params: cannot restore the parameters" in message and len(message) < 600
    assert seed != "start" or "cannot restore" in message


def test_first_differing_parameter_is_named(tmp_path):
    first, second = checkpoint_params(0), checkpoint_params(0)
    second["encoder"]["kernel"][3, 7] += 1.0
    second["counts"][2] = 99
    target = orbax_io.save_params(tmp_path / "ckpt", first, CONFIG)
    other = orbax_io.save_params(tmp_path / "other", second, CONFIG)
    shutil.rmtree(target / orbax_io.PARAMS_DIR)
    shutil.copytree(other / orbax_io.PARAMS_DIR, target / orbax_io.PARAMS_DIR)
    # Sorted by name, "counts" comes before "encoder/kernel".
    with pytest.raises(orbax_io.CheckpointError,
                       match=r"parameter 'counts' in params/ does not match its sha256 in "
                             r"params.sha256.json \(2 of 4 parameters differ\)"):
        orbax_io.restore_params(target)


def test_damaged_digest_file_is_named(tmp_path):
    target = orbax_io.save_params(tmp_path / "ckpt", checkpoint_params(), CONFIG)
    (target / orbax_io.DIGEST_FILE).write_text("{not json")
    with pytest.raises(orbax_io.CheckpointError, match="params.sha256.json: not a readable"):
        orbax_io.restore_params(target)
    (target / orbax_io.DIGEST_FILE).write_text(json.dumps({"format": "other", "leaves": {}}))
    with pytest.raises(orbax_io.CheckpointError, match="field 'format' is 'other'"):
        orbax_io.restore_params(target)


def test_non_finite_parameters_are_never_written(tmp_path):
    params = checkpoint_params()
    params["encoder"]["bias"][17] = np.nan
    with pytest.raises(orbax_io.CheckpointError,
                       match=r"parameter 'encoder/bias' float32 \(256,\) holds 1 non-finite "
                             r"value\(s\), the first at \[17\]"):
        orbax_io.save_params(tmp_path / "ckpt", params, CONFIG)
    assert list(tmp_path.iterdir()) == []


def write_without_digest(directory: pathlib.Path, params) -> None:
    """A checkpoint as written before digests: params/, model.yaml and extra.json."""
    directory.mkdir()
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(directory / orbax_io.PARAMS_DIR, params)
    (directory / orbax_io.MODEL_FILE).write_text(yaml.safe_dump(to_dict(CONFIG)))
    (directory / orbax_io.EXTRA_FILE).write_text("{}\n")


def test_non_finite_parameters_are_refused_on_load(tmp_path):
    params = jax.tree.map(lambda leaf: np.full_like(leaf, np.nan)
                          if leaf.dtype.kind == "f" else leaf, checkpoint_params())
    write_without_digest(tmp_path / "nan", params)
    with pytest.raises(orbax_io.CheckpointError, match=r"nan/params: parameter 'bin_score' "
                                                       r"float32 \(\) holds 1 non-finite"):
        orbax_io.restore_params(tmp_path / "nan")


def test_checkpoint_without_digest_loads_with_a_notice(tmp_path, capsys):
    params = checkpoint_params()
    write_without_digest(tmp_path / "old", params)
    capsys.readouterr()
    restored, config, extra = orbax_io.restore_params(tmp_path / "old")
    assert_identical(restored, params)
    assert (config, extra) == (CONFIG, {})
    lines = [line for line in capsys.readouterr().err.splitlines() if "notice" in line]
    assert len(lines) == 1 and str(tmp_path / "old") in lines[0]
    assert "params.sha256.json" in lines[0]


@pytest.mark.parametrize("name", ["a2gnn", "gomatch"])
def test_shipped_weights_are_verified_and_unchanged(name, tmp_path, capsys, monkeypatch):
    """The shipped weights carry a digest file; every digest equals the sha256 of the
    array loaded (computed here with hashlib), they load without a notice, and a copy
    without the digest file (how they shipped before) loads bit-identical arrays with
    the one-line notice."""
    monkeypatch.setattr(orbax_io, "_UNVERIFIED_NOTICED", set())
    directory = REPO_ROOT / "weights" / name
    params, config, extra = orbax_io.restore_params(directory)
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    leaves = json.loads((directory / orbax_io.DIGEST_FILE).read_text())["leaves"]
    assert {"/".join(str(k.key) for k in path): sha256_of(np.asarray(leaf))
            for path, leaf in flat} == leaves
    assert "notice" not in capsys.readouterr().err

    plain = tmp_path / name
    shutil.copytree(directory, plain, ignore=shutil.ignore_patterns(
        orbax_io.DIGEST_FILE, "*.png", "metrics.jsonl"))
    unverified, plain_config, plain_extra = orbax_io.restore_params(plain)
    assert_identical(unverified, params)
    assert (plain_config, plain_extra) == (config, extra)
    notices = [line for line in capsys.readouterr().err.splitlines() if "notice" in line]
    assert len(notices) == 1 and str(plain) in notices[0]


# ------------------------------------------------------------------------ database cache
BUCKETS = (16, 32)


@pytest.fixture(scope="module")
def matcher():
    return A2GNN_SMALL, random_params(A2GNN_SMALL)


def cache_images(seed: int = 1, sizes=(15, 11, 27)):
    rng = np.random.default_rng(seed)
    return [(s["pts3d"], s["color3d"]) for s in (make_sample(rng, 12, n) for n in sizes)]


@pytest.fixture(scope="module")
def computed_cache(matcher, tmp_path_factory):
    """A cache of `cache_images()` and the bytes of its file (computed once)."""
    config, params = matcher
    cache = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    cache.ensure(cache_images())
    path = cache.save(cache_lib.cache_file(tmp_path_factory.mktemp("cache"), cache.key))
    return cache, path.name, path.read_bytes()


@pytest.fixture
def saved_cache(computed_cache, tmp_path):
    """(the cache, its file in this test's folder)."""
    cache, name, data = computed_cache
    path = tmp_path / name
    path.write_bytes(data)
    return cache, path


def fresh(matcher) -> cache_lib.DatabaseCache:
    config, params = matcher
    return cache_lib.DatabaseCache(params, config, buckets=BUCKETS)


def assert_states_equal(cache, reference, imgs):
    """`states` of a batch of `imgs` equal those of a cache computed from scratch."""
    slots = 32
    batch = {"pts3d": np.zeros((len(imgs), slots, 2), np.float32),
             "mask3d": np.zeros((len(imgs), slots), bool),
             "color3d": np.zeros((len(imgs), slots, 3), np.float32)}
    for b, (pts, color) in enumerate(imgs):
        batch["pts3d"][b, :len(pts)], batch["color3d"][b, :len(pts)] = pts, color
        batch["mask3d"][b, :len(pts)] = True
    got, expected = cache.states(batch), reference.states(batch)
    # Entries computed at another padding and batch differ by float round-off only.
    np.testing.assert_allclose(got["desc3d"], expected["desc3d"], atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(got["knn_idx"], expected["knn_idx"])
    np.testing.assert_array_equal(got["knn_valid"], expected["knn_valid"])


def test_saved_cache_entries_are_in_range(saved_cache):
    """The entries a model computes pass the checks a file's entries must pass: finite,
    not zero, neighbour indices in -1..n-1 (checked here with numpy, independently)."""
    cache, _ = saved_cache
    for pts, color in cache_images():
        entry = cache.entries[cache_lib.inputs_digest(pts, color)]
        assert np.isfinite(entry.desc3d).all() and entry.desc3d.any()
        assert entry.knn_idx.min() >= -1 and entry.knn_idx.max() < len(pts)


@pytest.mark.parametrize("seed", FLIP_SEEDS)
def test_byte_flips_in_a_cache_entry_are_refused(matcher, saved_cache, seed):
    cache, path = saved_cache
    digest = sorted(cache.entries)[1]
    entry = cache.entries[digest]
    data = path.read_bytes()
    regions = [(data.index(entry.desc3d.tobytes()), entry.desc3d.nbytes),
               (data.index(entry.knn_idx.tobytes()), entry.knn_idx.nbytes)]
    rng = np.random.default_rng(seed)
    start, size = regions[seed % 2]
    flip(path, start + int(rng.integers(size)), count=4)

    loaded = fresh(matcher)
    assert loaded.load(path) == "corrupt"
    assert digest not in loaded.entries                     # never used
    assert str(path) in loaded.problems[0]
    _, _, message = cache_lib.open_in_folder(path.parent, matcher[1], matcher[0])
    assert message.startswith(f"database cache {path}: corrupt")
    if seed == 0:   # rebuilt: the states of a cache computed from scratch; saved anew
        kept = len(loaded.entries)
        assert loaded.ensure(cache_images()) == 3 - kept
        assert_states_equal(loaded, fresh(matcher), cache_images())
        loaded.save(path)
        assert fresh(matcher).load(path) == "loaded"


def rewrite(path: pathlib.Path, edit, *, consistent: bool) -> None:
    """Rewrites the cache file after `edit(arrays)`; with `consistent`, with the entry
    digests recomputed (a file that is well-formed but wrong)."""
    with np.load(path) as stored:
        arrays = {name: stored[name] for name in stored.files}
    edit(arrays)
    if consistent:
        offsets = np.concatenate([[0], np.cumsum(arrays["counts"])])
        sums = [cache_lib.entry_digest(str(d), cache_lib.Entry(
                    arrays["desc3d"][offsets[i]:offsets[i + 1]],
                    arrays["knn_idx"][offsets[i]:offsets[i + 1]]))
                for i, d in enumerate(arrays["digests"])]
        arrays["entry_sha256"] = np.array(sums)
        arrays["entries_sha256"] = np.array(cache_lib.entries_digest(
            [str(d) for d in arrays["digests"]], sums))
    np.savez(path, **arrays)


DAMAGED = 0     # the entry damaged: the file's first (its keys are sorted)


def _rows(arrays, entry):
    offsets = np.concatenate([[0], np.cumsum(arrays["counts"])])
    return slice(offsets[entry], offsets[entry + 1])


def _zero(arrays):
    arrays["desc3d"][_rows(arrays, DAMAGED)] = 0


def _nan(arrays):
    arrays["desc3d"][_rows(arrays, DAMAGED).start + 3, 5] = np.nan


def _far_neighbour(arrays):
    arrays["knn_idx"][_rows(arrays, DAMAGED).start + 2, 0] = 500


def _low_neighbour(arrays):
    arrays["knn_idx"][_rows(arrays, DAMAGED).start, 1] = -4


ENTRY_CORRUPTIONS = {
    "zeroed": (_zero, "desc3d is all zeros"),
    "nan": (_nan, "desc3d row 3 is not finite"),
    "far neighbour": (_far_neighbour, "knn_idx row 2 holds [500], outside -1..{last}"),
    "negative neighbour": (_low_neighbour, "knn_idx row 0 holds [-4], outside -1..{last}"),
}


@pytest.mark.parametrize("consistent", [False, True], ids=["digest", "content"])
@pytest.mark.parametrize("corruption", sorted(ENTRY_CORRUPTIONS))
def test_corrupt_entry_is_refused_and_the_others_kept(matcher, saved_cache, corruption,
                                                      consistent):
    """The file's first entry is damaged: with its stored digest kept the digest refuses
    it; with a recomputed digest the content check does."""
    cache, path = saved_cache
    edit, reason = ENTRY_CORRUPTIONS[corruption]
    rewrite(path, edit, consistent=consistent)
    digests = sorted(cache.entries)
    damaged = digests[DAMAGED]
    loaded = fresh(matcher)
    assert loaded.load(path) == "corrupt"
    assert sorted(loaded.entries) == [d for d in digests if d != damaged]
    expected = (reason.format(last=len(cache.entries[damaged].desc3d) - 1) if consistent
                else "does not match its sha256 (changed or damaged after it was written)")
    assert loaded.problems == [f"{path}: entry {DAMAGED} ({damaged[:12]}...) {expected}"]
    if corruption == "zeroed":      # rebuilt: the states of a cache computed from scratch
        assert loaded.ensure(cache_images()) == 1
        assert_states_equal(loaded, fresh(matcher), cache_images())


def _counts_disagree(arrays):
    arrays["counts"][0] += 1


def _short_knn(arrays):
    arrays["knn_idx"] = arrays["knn_idx"][:-1]


def _bad_key(arrays):
    arrays["digests"] = np.array(["zz" * 20] + [str(d) for d in arrays["digests"][1:]])


def _wrong_dim(arrays):
    arrays["desc3d"] = arrays["desc3d"][:, :-1]


def _drop_digests(arrays):
    del arrays["entry_sha256"]


STRUCTURE_CORRUPTIONS = {
    "counts disagree": (_counts_disagree, "array 'counts' adds up to 54 rows; 'desc3d' has 53"),
    "short knn_idx": (_short_knn, "'desc3d' has 53, 'knn_idx' 52"),
    "malformed key": (_bad_key, "array 'digests' holds malformed or repeated keys"),
    "wrong dimension": (_wrong_dim, "array 'desc3d' is float32 (53, 15), expected float32 (n, 16)"),
    "no entry digests": (_drop_digests, "no array(s) ['entry_sha256']"),
}


@pytest.mark.parametrize("corruption", sorted(STRUCTURE_CORRUPTIONS))
def test_cache_file_with_broken_structure_is_not_used(matcher, saved_cache, corruption):
    _, path = saved_cache
    edit, reason = STRUCTURE_CORRUPTIONS[corruption]
    rewrite(path, edit, consistent=False)
    loaded = fresh(matcher)
    assert loaded.load(path) == "corrupt" and not loaded.entries
    assert loaded.problems[0].startswith(f"{path}: ") and reason in loaded.problems[0]


@pytest.mark.parametrize("keep", [0.3, 0.9])
def test_truncated_cache_is_refused_naming_the_file(matcher, saved_cache, keep):
    _, path = saved_cache
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])
    loaded = fresh(matcher)
    with pytest.raises(cache_lib.NotACacheError, match=f"{path.name}: not a database cache"):
        loaded.load(path)
    truncated = path.read_bytes()
    with pytest.raises(cache_lib.NotACacheError, match=path.name):
        loaded.save(path)
    assert path.read_bytes() == truncated                  # never overwritten


def test_cache_key_covers_the_code_and_the_format(matcher, saved_cache, monkeypatch):
    cache, path = saved_cache
    digest = hashlib.sha256()
    for module in cache_lib.ENTRY_CODE:
        digest.update(f"{module.__name__}:".encode() + pathlib.Path(module.__file__).read_bytes())
    assert cache.key["code_sha256"] == digest.hexdigest()
    assert {"a2gnn_jax.network.model", "a2gnn_jax.network.layers", "a2gnn_jax.network.graph"} <= {
        module.__name__ for module in cache_lib.ENTRY_CODE}
    monkeypatch.setattr(cache_lib, "_CODE_DIGEST", ["another version of the code"])
    assert fresh(matcher).load(path) == "stale"
    monkeypatch.undo()
    # A file of the previous format version is stale too (rebuilt, then replaced).
    with np.load(path) as stored:
        arrays = {name: stored[name] for name in stored.files}
    arrays["format"] = np.array(f"{cache_lib.FORMAT_FAMILY} v1")
    np.savez(path, **arrays)
    assert fresh(matcher).load(path) == "stale"


# ----------------------------------------------------------------------------- map.npz
def small_map() -> mapfile.MapFile:
    rng = np.random.default_rng(0)
    rotations = np.stack([axis_angle_rotation([0, 1, 0], a) for a in (0.0, 0.3, -0.4)])
    offsets = np.array([0, 5, 9, 14])
    return mapfile.MapFile(
        detection={field: None for field in mapfile.colmap.DETECTION_FIELDS},
        cameras=[dict(model="SIMPLE_RADIAL", width=640, height=480,
                      params=[500.0, 320.0, 240.0, 0.01]),
                 dict(model="PINHOLE", width=320, height=240,
                      params=[250.0, 251.0, 160.0, 120.0])],
        image_names=["a.jpg", "b.jpg", "c.jpg"],
        point_ids=np.arange(10, 30, dtype=np.int64),
        point_xyz=rng.normal(size=(20, 3)),
        point_rgb=rng.integers(0, 256, (20, 3)).astype(np.uint8),
        image_camera=np.array([0, 1, 0], np.int32),
        image_R=rotations, image_t=rng.normal(size=(3, 3)),
        tie_offsets=offsets.astype(np.int64),
        tie_xy=rng.uniform(0, 300, (14, 2)).astype(np.float32),
        tie_point=rng.integers(0, 20, 14).astype(np.int32))


def write_raw(path: pathlib.Path, map_file: mapfile.MapFile) -> pathlib.Path:
    """The arrays of `map_file` saved as the writer would, without its checks."""
    header = dict(format=mapfile.FORMAT, version=mapfile.VERSION,
                  detection=map_file.detection, cameras=map_file.cameras,
                  image_names=map_file.image_names)
    arrays = {name: getattr(map_file, name) for name in mapfile.ARRAYS if name != "header"}
    np.savez_compressed(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8),
                        **arrays)
    return path


def _set_array(name, index, value):
    def edit(m):
        getattr(m, name)[index] = value
    return edit


def _set_camera(field, value):
    def edit(m):
        m.cameras[0][field] = value
    return edit


MAP_CORRUPTIONS = {
    "nan point": (_set_array("point_xyz", (17, 1), np.nan),
                  "field 'point_xyz' row 17 is not finite"),
    "nan rotation": (_set_array("image_R", (1, 0, 2), np.nan),
                     "field 'image_R' row 1 is not finite"),
    "scaled rotation": (_set_array("image_R", 2, 3 * np.eye(3)),
                        "field 'image_R' row 2 is not a rotation"),
    "reflection": (_set_array("image_R", 0, np.diag([1.0, 1.0, -1.0])),
                   "field 'image_R' row 0 is not a rotation"),
    "infinite translation": (_set_array("image_t", (2, 0), np.inf),
                             "field 'image_t' row 2 is not finite"),
    "nan keypoint": (_set_array("tie_xy", (6, 0), np.nan), "field 'tie_xy' row 6 is not finite"),
    "few camera params": (_set_camera("params", [500.0, 320.0, 240.0]),
                          "cameras[0]' params has 3 values; the SIMPLE_RADIAL model takes 4"),
    "nan camera param": (_set_camera("params", [500.0, float("nan"), 240.0, 0.0]),
                         "cameras[0]' params is not finite"),
    "unknown model": (_set_camera("model", "FISHEYE_9000"),
                      "model 'FISHEYE_9000' is not a COLMAP camera model"),
    "zero width": (_set_camera("width", 0), "cameras[0]' width must be a positive integer"),
    "tie point out of range": (_set_array("tie_point", 4, 20),
                               "field 'tie_point' row 4 is 20, outside 0..19"),
    "camera out of range": (_set_array("image_camera", 1, 2),
                            "field 'image_camera' row 1 is 2, outside 0..1"),
    "repeated point id": (_set_array("point_ids", 3, 10), "field 'point_ids' repeats an id"),
    "repeated image name": (lambda m: m.image_names.__setitem__(2, "a.jpg"),
                            "'image_names' repeats ['a.jpg']"),
}


def test_map_round_trip(tmp_path):
    expected = small_map()
    mapfile.write(tmp_path / "map.npz", expected)
    got = mapfile.read(tmp_path)
    assert (got.cameras, got.image_names) == (expected.cameras, expected.image_names)
    for name in mapfile.ARRAYS:
        if name != "header":
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))


@pytest.mark.parametrize("corruption", sorted(MAP_CORRUPTIONS))
def test_map_with_senseless_values_is_refused(tmp_path, corruption):
    edit, needle = MAP_CORRUPTIONS[corruption]
    broken = small_map()
    edit(broken)
    path = write_raw(tmp_path / "map.npz", broken)
    with pytest.raises(mapfile.MapFormatError) as info:
        mapfile.read(path)
    assert str(info.value).startswith(f"{path}: ") and needle in str(info.value)
    with pytest.raises(mapfile.MapFormatError, match="map.npz"):
        mapfile.write(tmp_path / "again" / "map.npz", broken)
    assert not (tmp_path / "again" / "map.npz").exists()


@pytest.mark.parametrize("seed", FLIP_SEEDS)
def test_damaged_map_file_is_refused_naming_it(tmp_path, seed):
    path = mapfile.write(tmp_path / "map.npz", small_map())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("point_xyz.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    flip(path, start + int(np.random.default_rng(seed).integers(info.compress_size)), 4)
    with pytest.raises(mapfile.MapFormatError, match=f"{path}: not a readable map file"):
        mapfile.read(path)


# ------------------------------------------------------------------------ released data
def released_scene() -> Scene:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-1, 1, (60, 3)) + [0, 0, 5]
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    images = {}
    for image_id in range(3):
        R, t = axis_angle_rotation([0, 1, 0], 0.05 * image_id), np.zeros(3)
        cam = xyz @ R.T + t
        uv = cam[:, :2] / cam[:, 2:] * 300 + [160, 120]
        images[image_id] = ImageRecord(
            image_id=image_id, name=f"im{image_id}.jpg", K=K, R=R, t=t, width=320, height=240,
            keypoints=np.unique(uv, axis=0), colors=rng.integers(0, 256, (60, 3)).astype(np.uint8),
            observed_point_ids=np.arange(60, dtype=np.int64) + 100,
            descriptors=rng.normal(size=(60, 8)).astype(np.float32),
            topk=np.array([1, 2], np.int64) if image_id == 0 else None)
    return Scene(name="site", point_ids=np.arange(60, dtype=np.int64) + 100, point_xyz=xyz,
                 point_rgb=rng.integers(0, 256, (60, 3)).astype(np.uint8), images=images,
                 query_ids=[0])


def _features_path(root):
    return root / "data_processed" / "desc_cache" / "SIFT1024" / "site.npy"


def _edit_features(root, edit):
    features = np.load(_features_path(root), allow_pickle=True).item()
    edit(features)
    np.save(_features_path(root), np.asarray(features, dtype=object), allow_pickle=True)


def _edit_image(root, field, value):
    path = root / "data_processed" / "rel_2d3d.npy"
    data = np.load(path, allow_pickle=True).item()
    setattr(data["site"]["ims"][1], field, value)
    np.save(path, np.asarray(data, dtype=object), allow_pickle=True)


def _nan_color(features):
    features[1]["color"] = features[1]["color"].astype(np.float64)
    features[1]["color"][7, 2] = np.nan


def _short_descs(features):
    features[1]["descs"] = features[1]["descs"][:-2]


def _nan_descs(features):
    features[1]["descs"][4, 0] = np.inf


RELEASED_CORRUPTIONS = {
    "nan colour": (lambda root: _edit_features(root, _nan_color),
                   "site.npy: image 1: field color row 7 has non-finite values"),
    "descriptor count": (lambda root: _edit_features(root, _short_descs),
                         "site.npy: image 1: field descs has shape (58, 8), expected (60, D)"),
    "infinite descriptor": (lambda root: _edit_features(root, _nan_descs),
                            "site.npy: image 1: field descs row 4 has non-finite values"),
    "negative focal": (lambda root: _edit_image(root, "K", np.diag([-300.0, 300.0, 1.0])),
                       "rel_2d3d.npy: scene 'site' image 1: field K is not an intrinsic matrix"),
    "projective K": (lambda root: _edit_image(
        root, "K", np.array([[300.0, 0, 160], [0, 300.0, 120], [0.1, 0, 1]])),
        "image 1: field K is not an intrinsic matrix"),
    "name not a string": (lambda root: _edit_image(root, "name", 17),
                          "image 1: field name must be a non-empty string, got 17"),
}


@pytest.fixture
def released(tmp_path):
    scene = released_scene()
    gf.write_released_format(tmp_path, "rel", [scene], "test")
    return tmp_path, scene


def test_released_round_trip_is_unchanged(released):
    root, scene = released
    config = gf.read_dataset_config(root / "datasets.yml", "rel")
    (read,) = gf.load_scenes(root, config, "test", load_descriptors=True)
    for image_id, record in scene.images.items():
        got = read.images[image_id]
        np.testing.assert_array_equal(got.keypoints, record.keypoints)
        order = np.lexsort(record.keypoints.T[::-1])        # np.unique's order: by (x, y)
        np.testing.assert_array_equal(got.colors, record.colors[order])
        np.testing.assert_array_equal(got.descriptors, record.descriptors[order])


@pytest.mark.parametrize("corruption", sorted(RELEASED_CORRUPTIONS))
def test_released_data_without_sense_is_refused(released, corruption):
    root, _ = released
    edit, needle = RELEASED_CORRUPTIONS[corruption]
    edit(root)
    config = gf.read_dataset_config(root / "datasets.yml", "rel")
    with pytest.raises(BadSampleError) as info:
        gf.load_scenes(root, config, "test", load_descriptors=True)
    assert needle in str(info.value)
    skipped = gf.SkipCounter()
    (scene,) = gf.load_scenes(root, config, "test", load_descriptors=True, on_bad="skip",
                              skipped=skipped)
    assert 1 not in scene.images and skipped.counts["bad image"] == 1


# ------------------------------------------------------------- training checkpoints
def saved_training_step(root: pathlib.Path, step: int = 5) -> tuple[pathlib.Path, dict]:
    """One training checkpoint of `checkpoint_params` as the state (written at once)."""
    state = checkpoint_params()
    with orbax_io.make_checkpoint_manager(root, async_save=False) as manager:
        assert orbax_io.save_train_state(manager, step, state, {"position": 3})
    return root / str(step), state


def restore_training_step(root: pathlib.Path, step: int = 5):
    with orbax_io.make_checkpoint_manager(root, async_save=False) as manager:
        template = jax.tree.map(np.asarray, checkpoint_params(1))   # 0-d arrays, not scalars
        return orbax_io.restore_step(manager, step, template)


def test_a_training_step_keeps_its_arrays_digests_and_reads_back_whole(tmp_path):
    _, state = saved_training_step(tmp_path / "run")
    restored, data_state = restore_training_step(tmp_path / "run")
    assert_identical(restored, state)
    assert data_state == {"position": 3}         # the digests are not the loader's state


@pytest.mark.parametrize("seed", FLIP_SEEDS)
def test_byte_flips_in_a_training_step_are_refused(tmp_path, seed):
    step_dir, _ = saved_training_step(tmp_path / "run")
    files = [path for path in (step_dir / "state").rglob("*") if path.is_file()]
    blob = max(files, key=lambda path: path.stat().st_size)
    flip(blob, int(np.random.default_rng(seed).integers(blob.stat().st_size)))
    with pytest.raises(orbax_io.CheckpointError) as info:
        restore_training_step(tmp_path / "run")
    message = str(info.value)
    assert str(step_dir) in message and len(message) < 600
    assert "cannot restore the training state" in message or "'encoder/kernel'" in message
    assert "Unsupported type" not in message            # refused for the damage, not the template


def test_a_training_step_whose_values_differ_from_their_digest_is_refused(tmp_path):
    """The values read back whole but are not the ones saved (the digest edited stands in
    for a silent change of the values): the first differing array is named."""
    step_dir, _ = saved_training_step(tmp_path / "run")
    (json_file,) = [path for path in (step_dir / "data_state").rglob("*")
                    if path.is_file() and "sha256" in path.read_text(errors="ignore")]
    stored = json.loads(json_file.read_text())
    stored["_state_sha256"]["encoder/bias"] = "0" * 64
    json_file.write_text(json.dumps(stored))
    with pytest.raises(orbax_io.CheckpointError, match=r"'encoder/bias' does not match"):
        restore_training_step(tmp_path / "run")
