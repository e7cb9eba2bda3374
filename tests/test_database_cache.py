"""The per-map database cache: states equal `encode_database`, matching with the cache
equals matching without, stale or changed entries are rebuilt, foreign files kept."""
import dataclasses

import chex
import jax
import numpy as np
import pytest

from a2gnn_jax.inference import database_cache as cache_lib
from a2gnn_jax import evaluation
from a2gnn_jax.network import model as model_lib
from helpers import A2GNN_SMALL, make_sample, one_query_against_three, pad_batch, random_params

BUCKETS = (16, 32)


@pytest.fixture(scope="module")
def matcher():
    return A2GNN_SMALL, random_params(A2GNN_SMALL)


def images(seed: int, sizes=(15, 11, 27)) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(s["pts3d"], s["color3d"]) for s in (make_sample(rng, 12, n) for n in sizes)]


def database_batch(imgs, slots: int, fillers: int = 1) -> dict:
    """The images' 3D side padded to `slots` (garbage in the padding), then fillers."""
    samples = [{"pts2d": pts[:10], "pts3d": pts, "color2d": color[:10], "color3d": color}
               for pts, color in imgs]
    batch = pad_batch(samples, 16, slots, filler=fillers > 0)
    return {key: batch[key] for key in ("pts3d", "color3d", "mask3d")}


def test_states_equal_encode_database_at_another_padding(matcher):
    """Entries computed at their own bucket (16 or 32 slots), read back padded to 32
    beside a filler: `encode_database` of that batch, padding rows included."""
    config, params = matcher
    cache = cache_lib.DatabaseCache(params, config, batch_size=2, buckets=BUCKETS)
    imgs = images(0)
    assert cache.ensure(imgs) == 3 and cache.computed == 3
    batch = database_batch(imgs, 32)
    expected = jax.device_get(jax.jit(lambda p, b: model_lib.A2GNN(config).apply(
        {"params": p}, b, method="encode_database"))(params, batch))
    got = cache.states(batch)
    assert cache.computed == 3                                  # all hits
    chex.assert_shape(got["desc3d"], (4, 32, config.feature_dim))
    np.testing.assert_allclose(got["desc3d"], expected["desc3d"], atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(got["knn_valid"], expected["knn_valid"])
    np.testing.assert_array_equal(got["knn_idx"], expected["knn_idx"])
    bytes_per_point = (config.feature_dim + config.num_neighbors) * 4   # desc3d + knn_idx
    assert cache.nbytes == sum(len(pts) for pts, _ in imgs) * bytes_per_point


def test_network_matcher_with_cache_equals_without(matcher):
    """evaluation.NetworkMatcher on one query against three images and a filler (the
    shared-query path), with a cold and then a warm cache: the same accepted cells."""
    config, params = matcher
    repeated, _ = one_query_against_three(3, 12)
    plain = evaluation.NetworkMatcher(params, config, "plain", threshold=0.0)
    cache = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    cached = evaluation.NetworkMatcher(params, config, "cached", threshold=0.0,
                                       database_cache=cache)
    expected_cells, expected_scores = plain.match(repeated)
    for round_ in range(2):
        cells, scores = cached.match(repeated)
        np.testing.assert_array_equal(cells, expected_cells)
        np.testing.assert_allclose(scores, expected_scores, atol=1e-5, rtol=1e-5)
        assert cache.computed == 3                              # computed once, then hits
    assert expected_cells.any()
    other = dataclasses.replace(config, match_threshold=0.3)
    with pytest.raises(ValueError, match="another model config"):
        evaluation.NetworkMatcher(params, other, "x", database_cache=cache)


def test_file_round_trip_stale_key_and_changed_data(matcher, tmp_path):
    config, params = matcher
    first = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    first.ensure(images(1))
    path = cache_lib.cache_file(tmp_path, first.key)
    first.save(path)

    again = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    assert again.load(path) == "loaded"
    assert again.ensure(images(1)) == 0 and not again.dirty     # nothing new to write
    for digest, entry in first.entries.items():
        np.testing.assert_array_equal(again.entries[digest].desc3d, entry.desc3d)
        np.testing.assert_array_equal(again.entries[digest].knn_idx, entry.knn_idx)

    # Another checkpoint: another file; its key in that file is checked, not trusted.
    moved = jax.tree.map(lambda x: x + np.float32(0.01), params)
    other = cache_lib.DatabaseCache(moved, config, buckets=BUCKETS)
    other_path = cache_lib.cache_file(tmp_path, other.key)
    assert other_path != path
    other_path.write_bytes(path.read_bytes())                   # a stale file under its name
    assert other.load(other_path) == "stale" and not other.entries
    assert other.ensure(images(1)) == 3
    other.save(other_path)
    check = cache_lib.DatabaseCache(moved, config, buckets=BUCKETS)
    assert check.load(other_path) == "loaded"
    digest = next(iter(check.entries))
    assert not np.allclose(check.entries[digest].desc3d, first.entries[digest].desc3d)

    # Another precision is another key too.
    bf16 = dataclasses.replace(config, compute_dtype="bfloat16")
    assert cache_lib.cache_key(params, bf16) != first.key

    # Changed data misses and is recomputed; entries no image asked for are dropped.
    changed = images(1)
    changed[0] = (changed[0][0] + np.float32(1e-3), changed[0][1])
    fresh = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    assert fresh.load(path) == "loaded" and len(fresh.entries) == 3
    assert fresh.ensure(changed[:1]) == 1 and fresh.dirty
    fresh.save(path)
    reread = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    reread.load(path)
    assert set(reread.entries) == fresh.used and len(reread.entries) == 1


def test_foreign_file_is_refused_not_overwritten(matcher, tmp_path):
    config, params = matcher
    cache = cache_lib.DatabaseCache(params, config, buckets=BUCKETS)
    path = cache_lib.cache_file(tmp_path, cache.key)
    for content in (b"not numpy", None):
        if content is None:
            np.savez(path.with_suffix(".tmp.npz"), x=np.zeros(3))
            path.with_suffix(".tmp.npz").replace(path)
        else:
            path.write_bytes(content)
        before = path.read_bytes()
        with pytest.raises(cache_lib.NotACacheError, match="not a database cache"):
            cache.load(path)
        with pytest.raises(cache_lib.NotACacheError, match="not a database cache"):
            cache.save(path)
        assert path.read_bytes() == before
