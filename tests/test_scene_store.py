"""scene_store: lazily read samples equal those of the scenes loaded whole (fox, both
modes, top-1 and random top-3), the store is reused while its files are unchanged and
rebuilt when one changes, few scenes stay mapped, the store pickles (worker processes),
and a released source from a config reads through it."""
from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from a2gnn_jax.data import gomatch_format, scene_store, sources
from a2gnn_jax.experiment import DataConfig, SourceConfig
from conftest import require_shared


@pytest.fixture(scope="module")
def fox():
    root = require_shared("released_format/fox")
    config = gomatch_format.read_dataset_config(root / "datasets.yml", "fox")
    return root, config


@pytest.fixture(scope="module")
def fox_store(fox, tmp_path_factory):
    root, config = fox
    folder = scene_store.build_store(root, config, "test", on_bad="skip",
                                     cache_dir=tmp_path_factory.mktemp("cache"))
    return scene_store.SceneStore(folder)


def assert_same_sample(got, want):
    for field in dataclasses.fields(want):
        a, b = getattr(got, field.name), getattr(want, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype, field.name
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name


@pytest.mark.parametrize("mode,topk,random_topk", [("train", 1, False), ("eval", 1, False),
                                                   ("train", 3, True), ("eval", 3, False)])
def test_lazy_samples_equal_whole_scene_samples(fox, fox_store, mode, topk, random_topk):
    root, config = fox
    scenes = gomatch_format.load_scenes(root, config, "test", on_bad="skip")
    settings = dict(topk=topk, random_topk=random_topk,
                    npts=(100, 1024) if mode == "train" else (10, 1024),
                    outlier_rate=(0.5, 0.5) if mode == "train" else (0.0, 1.0))
    whole = sources.ReleasedSource(scenes, mode, **settings)
    lazy = sources.StoredReleasedSource(fox_store, mode, **settings)
    assert lazy.items == whole.items and len(lazy) > 3
    for index in range(len(whole)):
        assert_same_sample(lazy.get(index, np.random.default_rng([5, index])),
                           whole.get(index, np.random.default_rng([5, index])))
    # The lazy scene holds only the query, its retrieved images and their points.
    scene_index, query_id = lazy.items[0]
    part = fox_store.query_scene(scene_index, query_id)
    full = scenes[scene_index]
    assert set(part.images) == {query_id, *full.images[query_id].topk.tolist()}
    assert len(part.point_ids) < len(full.point_ids)


def test_store_is_reused_and_rebuilt_when_a_file_changes(fox, tmp_path):
    root, config = fox
    first = scene_store.build_store(root, config, "test", cache_dir=tmp_path)
    marker = (first / scene_store.STORE_FILE).stat().st_mtime_ns
    assert scene_store.build_store(root, config, "test", cache_dir=tmp_path) == first
    assert (first / scene_store.STORE_FILE).stat().st_mtime_ns == marker
    # A copy of the data with one file touched gets a store of its own.
    copy = tmp_path / "copy"
    import shutil
    shutil.copytree(root / config.data_processed_dir, copy / config.data_processed_dir)
    points = gomatch_format.points_file(copy, config, "test")
    points.write_bytes(points.read_bytes())
    other = scene_store.build_store(copy, config, "test", cache_dir=tmp_path)
    assert other != first and (other / scene_store.STORE_FILE).exists()
    assert not [p for p in tmp_path.glob("scene_store/.*tmp*")]   # no staging left


def test_few_scenes_stay_mapped_and_the_store_pickles(fox, tmp_path):
    root, config = fox
    (scene,) = gomatch_format.load_scenes(root, config, "test", on_bad="skip")
    renamed = [dataclasses.replace(scene, name=name) for name in ("a", "b", "c")]
    gomatch_format.write_released_format(tmp_path / "data", "three", renamed, "train")
    three = gomatch_format.read_dataset_config(tmp_path / "data" / "datasets.yml", "three")
    store = scene_store.SceneStore(scene_store.build_store(
        tmp_path / "data", three, "train", cache_dir=tmp_path / "cache"), open_scenes=2)
    query = scene.query_ids[0]
    for scene_index in (0, 1, 2, 0):
        assert store.query_scene(scene_index, query).name == "abc"[scene_index]
        assert store.num_mapped <= 2
    copy = pickle.loads(pickle.dumps(store))
    assert copy.num_mapped == 0
    np.testing.assert_array_equal(copy.query_scene(1, query).point_xyz,
                                  store.query_scene(1, query).point_xyz)


def test_build_source_reads_released_data_lazily(fox, fox_store):
    root, _ = fox
    source_config = SourceConfig(kind="released", root=str(root), dataset="fox", split="test",
                                 exclude_query_every=8)
    data = DataConfig(train=(source_config,), val=(source_config,))
    built = sources.build_source(data.train, data, "train", seed=0)
    assert isinstance(built, sources.StoredReleasedSource)
    kept = sources.select_queries(
        gomatch_format.load_scenes(root, fox[1], "test", on_bad="skip")[0],
        exclude_query_every=8)
    assert [query for _, query in built.items] == kept
