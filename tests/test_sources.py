"""sources: the weighted mix and the concatenation (against brute force), the query
filters (against the --query-every rule written out here), released scenes on fox,
source roots against data.root and list-index overrides."""
from __future__ import annotations

import copy
import pathlib

import numpy as np
import pytest

from a2gnn_jax.config import ConfigError
from a2gnn_jax.data import gomatch_format, samples, sources
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax.data.samples import build_sample
from a2gnn_jax.experiment import DataConfig, SourceConfig, load_experiment
from conftest import REPO_ROOT, require_shared

SHIP_CONFIG = REPO_ROOT / "configs" / "synthetic_ship.yaml"


class CountingSource:
    """`get` returns what it was asked for and the next draw of the generator."""

    def __init__(self, name: str, length: int):
        self.name, self.length = name, length

    def __len__(self):
        return self.length

    def get(self, index, rng=None):
        assert 0 <= index < self.length
        return self.name, index, int(rng.integers(1 << 30)) if rng is not None else None


@pytest.mark.parametrize("weights", [(3.0, 1.0), (1.0, 1.0, 2.0)])
def test_mix_follows_the_weights_and_is_deterministic(weights):
    parts = [CountingSource(f"s{k}", 5 + 7 * k) for k in range(len(weights))]
    mix = sources.MixedSource(parts, weights, num_samples=4000, seed=11)
    located = [mix.locate(i) for i in range(len(mix))]
    again = sources.MixedSource(parts, weights, num_samples=4000, seed=11)
    assert located == [again.locate(i) for i in range(len(again))]
    other_seed = sources.MixedSource(parts, weights, num_samples=4000, seed=12)
    assert located != [other_seed.locate(i) for i in range(len(other_seed))]
    positions = np.array([p for p, _ in located])
    expected = np.asarray(weights) / np.sum(weights)
    for k, share in enumerate(expected):
        std = np.sqrt(len(mix) * share * (1 - share))
        assert abs(np.sum(positions == k) - len(mix) * share) < 5 * std
        items = {item for p, item in located if p == k}
        assert items == set(range(len(parts[k])))   # every item reachable, none outside


def test_mix_get_delegates_with_the_callers_generator():
    parts = [CountingSource("a", 3), CountingSource("b", 4)]
    mix = sources.MixedSource(parts, (1.0, 1.0), seed=0)
    assert len(mix) == 7
    for index in range(len(mix)):
        position, item = mix.locate(index)
        got = mix.get(index, np.random.default_rng([5, index]))
        want = parts[position].get(item, np.random.default_rng([5, index]))
        assert got == want


@pytest.mark.parametrize("weights,message", [((1.0,), "1 weights for 2"), ((1.0, 0.0), "> 0")])
def test_mix_rejects_bad_weights(weights, message):
    with pytest.raises(ConfigError, match=message):
        sources.MixedSource([CountingSource("a", 1), CountingSource("b", 1)], weights)


def test_concat_visits_every_item_once_in_order():
    lengths = (3, 1, 5)
    parts = [CountingSource(f"s{k}", n) for k, n in enumerate(lengths)]
    concat = sources.ConcatSource(parts)
    brute = [(k, item) for k, n in enumerate(lengths) for item in range(n)]
    assert len(concat) == len(brute)
    assert [concat.locate(i) for i in range(len(concat))] == brute
    with pytest.raises(IndexError):
        concat.locate(len(brute))


# ---------------------------------------------------------------------------- fox
@pytest.fixture(scope="module")
def fox_root() -> pathlib.Path:
    return require_shared("released_format/fox")


@pytest.fixture(scope="module")
def fox_scene(fox_root):
    config = gomatch_format.read_dataset_config(fox_root / "datasets.yml", "fox")
    (scene,) = gomatch_format.load_scenes(fox_root, config, "test")
    return scene


@pytest.mark.parametrize("every", [3, 8])
def test_query_every_filters_split_the_queries(fox_scene, every):
    names = sorted(record.name for record in fox_scene.images.values())
    held_out_names = set(names[::every])          # positions 0, N, 2N, ... by name
    held_out = sources.select_queries(fox_scene, only_query_every=every)
    kept = sources.select_queries(fox_scene, exclude_query_every=every)
    assert {fox_scene.images[q].name for q in held_out} == \
        {fox_scene.images[q].name for q in fox_scene.query_ids} & held_out_names
    assert set(held_out).isdisjoint(kept)
    assert sorted(held_out + kept, key=fox_scene.query_ids.index) == fox_scene.query_ids
    assert held_out and kept


def test_query_name_filters_take_file_names(fox_scene):
    first, second = fox_scene.query_ids[:2]
    file_name = pathlib.PurePosixPath(fox_scene.images[first].name).name
    assert sources.select_queries(fox_scene, query_names=[file_name]) == [first]
    dropped = sources.select_queries(fox_scene, exclude_names=[fox_scene.images[second].name])
    assert second not in dropped and len(dropped) == len(fox_scene.query_ids) - 1


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_released_source_builds_the_reference_sample(fox_scene, mode):
    npts, rate = ((100, 1024), (0.5, 0.5)) if mode == "train" else ((10, 1024), (0.0, 1.0))
    source = sources.ReleasedSource([fox_scene], mode, npts=npts, outlier_rate=rate)
    assert len(source) == len(fox_scene.query_ids)
    index = 3
    got = source.get(index, np.random.default_rng(7))
    want = build_sample(fox_scene, fox_scene.query_ids[index], topk=1, npts=npts,
                        outlier_rate=rate, inls2d_thres=0.001, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(got.matches_bin, want.matches_bin)
    np.testing.assert_array_equal(got.pts2d, want.pts2d)
    np.testing.assert_array_equal(got.point_ids, want.point_ids)


def test_build_source_from_config_on_fox(fox_root, fox_scene):
    held_out = SourceConfig(kind="released", root=str(fox_root), dataset="fox", split="test",
                            only_query_every=8)
    training_part = SourceConfig(kind="released", root=str(fox_root), dataset="fox",
                                 split="test", exclude_query_every=8)
    data = DataConfig(train=(training_part,), val=(held_out,))
    val = sources.build_source(data.val, data, "eval", seed=0)
    train = sources.build_source(data.train, data, "train", seed=0)
    assert len(val) + len(train) == len(fox_scene.query_ids)
    val_names = {fox_scene.images[q].name for _, q in val.items}
    train_names = {fox_scene.images[q].name for _, q in train.items}
    assert val_names.isdisjoint(train_names)
    sample = val.get(0, np.random.default_rng(0))
    query = fox_scene.images[val.items[0][1]]
    assert sample.num_2d == min(len(query.keypoints), 1024)   # evaluation keeps every keypoint


def test_missing_released_dataset_names_the_file(tmp_path):
    config = SourceConfig(kind="released", root=str(tmp_path), dataset="nowhere")
    with pytest.raises(FileNotFoundError, match="datasets.yml"):
        sources.build_source([config], DataConfig(), "train", seed=0)


def test_source_roots_resolve_against_data_root(fox_root, fox_scene):
    """The ship config's held-out fox source (data.val.1): a relative root joins
    data.root, an absolute one set by a list-index override ignores it."""
    relative = load_experiment(SHIP_CONFIG, [f"data.root={fox_root.parent}",
                                             f"data.val.1.root={fox_root.name}"])
    absolute = load_experiment(SHIP_CONFIG, ["data.root=elsewhere", f"data.val.1.root={fox_root}"])
    for config in (relative, absolute):
        source = sources.build_one_source(config.data.val[1], config.data, "eval")
        assert len(source) == len(fox_scene.query_ids)
    unmoved = load_experiment(SHIP_CONFIG, [f"data.root={fox_root.parent}"])
    with pytest.raises(FileNotFoundError, match=r"datasets\.yml .*fox_heldout"):
        sources.build_one_source(unmoved.data.val[1], unmoved.data, "eval", where="data.val[1]")


def test_per_source_sampling_overrides(fox_root, fox_scene):
    """A source's own topk / random_topk / outlier_rate replace data's, in training only:
    one database image drawn from the query's retrieved list (not always the first), and
    the outlier rate kept within the source's range."""
    weak = SourceConfig(kind="released", root=str(fox_root), dataset="fox", split="test",
                        topk=1, random_topk=True, outlier_rate=(0.6, 0.9))
    data = DataConfig(npts=(10, 1024), outlier_rate=(0.5, 0.5))
    train = sources.build_one_source(weak, data, "train")
    assert (train.topk, train.random_topk, train.outlier_rate) == (1, True, (0.6, 0.9))
    evaluation = sources.build_one_source(weak, data, "eval")
    assert evaluation.outlier_rate == tuple(data.val_outlier_rate)
    owner_sets = set()
    for seed in range(20):
        sample = train.get(0, np.random.default_rng(seed))
        n_in = int(sample.matches_bin[:-1, :-1].sum())
        rate_3d = 1 - n_in / sample.num_3d
        assert 0.6 - 1e-9 <= rate_3d <= 0.9 + 0.02, rate_3d   # int truncation of the counts
        query = fox_scene.images[train.items[0][1]]
        # The sample's 3D points are the points of one retrieved image.
        owners = [image_id for image_id in query.topk.tolist()
                  if set(sample.point_ids) <= set(fox_scene.images[image_id].point_ids)]
        assert owners
        owner_sets.add(frozenset(owners))
    assert len(owner_sets) >= 3          # drawn from the list, not always the same image


def test_per_source_npts_replaces_data_npts_in_training(fox_root):
    """A sparse map's source with its own [min, max] points: training samples obey it
    (at most max per side), evaluation keeps data.val_npts; a query with 40 inliers is
    kept at a minimum of 16 and rejected at the paper's 100 (40 + 40 outliers < 100)."""
    sparse = SourceConfig(kind="released", root=str(fox_root), dataset="fox", split="test",
                          npts=(16, 64))
    data = DataConfig(npts=(100, 1024), outlier_rate=(0.5, 0.5))
    train = sources.build_one_source(sparse, data, "train")
    assert tuple(train.npts) == (16, 64)
    assert tuple(sources.build_one_source(sparse, data, "eval").npts) == tuple(data.val_npts)
    for seed in range(3):
        sample = train.get(seed % len(train), np.random.default_rng(seed))
        assert 16 <= min(sample.num_2d, sample.num_3d) and max(sample.num_2d, sample.num_3d) <= 64
    assert samples.outlier_controlled_counts(40, 700, 200, 0.5, (16, 256)) == (40, 40, 40)
    assert samples.outlier_controlled_counts(40, 700, 200, 0.5, (100, 256)) == (0, 0, 0)


@pytest.mark.parametrize("rank", [1, 2, 3])
def test_retrieval_rank_matches_the_query_against_that_image(fox_scene, rank):
    """Rank r: the sample's 3D side is built from the r-th retrieved image alone, as the
    sample of the same query whose retrieval list holds only that image."""
    source = sources.ReleasedSource([fox_scene], "eval", npts=(10, 1024),
                                    outlier_rate=(0.0, 1.0), retrieval_rank=rank)
    query_id = source.items[2][1]
    query = fox_scene.images[query_id]
    ranked_image = query.topk[rank - 1]
    by_hand = copy.copy(fox_scene)
    by_hand.images = dict(fox_scene.images)
    by_hand.images[query_id] = copy.copy(query)
    by_hand.images[query_id].topk = np.asarray([ranked_image])
    got = source.get(2, np.random.default_rng(3))
    want = build_sample(by_hand, query_id, topk=1, npts=(10, 1024), outlier_rate=(0.0, 1.0),
                        rng=np.random.default_rng(3))
    np.testing.assert_array_equal(got.point_ids, want.point_ids)
    np.testing.assert_array_equal(got.matches_bin, want.matches_bin)
    assert set(got.point_ids) <= set(fox_scene.images[ranked_image].point_ids)
    assert fox_scene.images[query_id].topk[0] == query.topk[0]     # the scene is not changed


def test_retrieval_rank_beyond_the_list_names_the_query(fox_scene):
    query_id = fox_scene.query_ids[0]
    retrieved = len(fox_scene.images[query_id].topk)
    with pytest.raises(BadSampleError, match=rf"topk holds {retrieved} .*rank {retrieved + 1}"):
        samples.from_retrieval_rank(fox_scene, query_id, retrieved + 1)


@pytest.mark.parametrize("fields, message", [
    (dict(kind="released", root="r", dataset="d", retrieval_rank=-1), "retrieval_rank"),
    (dict(kind="synthetic", retrieval_rank=2), "retrieval_rank"),
    (dict(kind="released", root="r", dataset="d", retrieval_rank=2, random_topk=True),
     "retrieval_rank"),
])
def test_retrieval_rank_settings_are_checked(fields, message):
    with pytest.raises(ConfigError, match=message):
        SourceConfig(**fields)


@pytest.mark.parametrize("fields, message", [
    (dict(npts=(64, 16)), "npts"),
    (dict(npts=(0, 16)), "npts"),
    (dict(outlier_rate=(0.9, 0.5)), "outlier_rate"),
    (dict(outlier_rate=(0.5,)), "outlier_rate"),
    (dict(topk=-1), "topk"),
])
def test_source_override_values_are_checked(fields, message):
    with pytest.raises(ConfigError, match=message):
        SourceConfig(kind="released", root="r", dataset="d", **fields)


def test_random_topk_is_refused_for_synthetic_sources():
    with pytest.raises(ConfigError, match="random_topk"):
        sources.build_one_source(SourceConfig(kind="synthetic", random_topk=True), DataConfig(),
                                 "train")
