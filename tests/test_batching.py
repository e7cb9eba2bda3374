"""Padded batches, the prefetcher and the resumable seeded loader."""
from __future__ import annotations

import json
import threading

import chex
import numpy as np
import pytest

from a2gnn_jax.data.batching import Prefetcher, SampleLoader, pad_batch
from helpers import ToySource, assert_same_batches, random_sample, run_batches


@pytest.mark.parametrize("sizes,bucket2d,bucket3d", [
    ([(10, 20)], 128, 128), ([(129, 5), (3, 256)], 256, 256),
    ([(500, 1000), (10, 10)], 512, 1024), ([(1024, 1)], 1024, 128)])
@pytest.mark.parametrize("batch_size", [None, 4])
def test_pad_batch_layout(sizes, bucket2d, bucket3d, batch_size):
    rng = np.random.default_rng(0)
    samples = [random_sample(rng, m, n) for m, n in sizes]
    batch = pad_batch(samples, batch_size=batch_size)
    B = batch_size or len(samples)
    M, N = bucket2d, bucket3d
    chex.assert_shape([batch["pts2d"], batch["pts2d_pix"]], (B, M, 2))
    chex.assert_shape([batch["pts3d"]], (B, N, 2))
    chex.assert_shape([batch["color2d"]], (B, M, 3))
    chex.assert_shape([batch["color3d"], batch["pts3d_world"]], (B, N, 3))
    chex.assert_shape([batch["mask2d"]], (B, M))
    chex.assert_shape([batch["mask3d"], batch["db_index"]], (B, N))
    chex.assert_shape([batch["matches_bin"]], (B, N + 1, M + 1))
    chex.assert_shape([batch["R"], batch["K"]], (B, 3, 3))
    chex.assert_shape([batch["t"]], (B, 3))
    assert batch["sample_valid"].tolist() == [True] * len(samples) + [False] * (B - len(samples))
    for b, sample in enumerate(samples):
        m, n = sample.num_2d, sample.num_3d
        assert batch["mask2d"][b].tolist() == [True] * m + [False] * (M - m)
        assert batch["mask3d"][b].tolist() == [True] * n + [False] * (N - n)
        np.testing.assert_array_equal(batch["pts2d"][b, :m], sample.pts2d)
        np.testing.assert_array_equal(batch["color3d"][b, :n], sample.color3d)
        assert not batch["pts2d"][b, m:].any() and not batch["pts3d"][b, n:].any()
        padded = batch["matches_bin"][b]
        # Rebuild the unpadded matrix by dropping the padded rows / columns.
        rows = list(range(n)) + [N]
        cols = list(range(m)) + [M]
        np.testing.assert_array_equal(padded[np.ix_(rows, cols)], sample.matches_bin)
        assert padded.sum() == sample.matches_bin.sum()
    for b in range(len(samples), B):
        assert not batch["mask2d"][b].any() and not batch["matches_bin"][b].any()
        np.testing.assert_array_equal(batch["K"][b], np.eye(3))


def test_pad_batch_errors():
    rng = np.random.default_rng(1)
    big = random_sample(rng, 20, 1025, name="scene/too_big.jpg")
    with pytest.raises(ValueError, match="'scene/too_big.jpg' has 1025 3D points"):
        pad_batch([random_sample(rng, 5, 5), big])
    with pytest.raises(ValueError, match="more than batch_size=1"):
        pad_batch([random_sample(rng, 5, 5)] * 2, batch_size=1)


@pytest.mark.parametrize("prefetch", [0, 2])
@pytest.mark.parametrize("shuffle,drop_last", [(True, True), (False, False)])
@pytest.mark.parametrize("stop_after", [1, 3, 5])
def test_resumed_loader_sees_the_uninterrupted_batches(prefetch, shuffle, drop_last,
                                                       stop_after):
    make = lambda: SampleLoader(ToySource(), batch_size=4, seed=11, shuffle=shuffle,  # noqa: E731
                                drop_last=drop_last, num_epochs=3, prefetch=prefetch)
    uninterrupted = list(make())
    per_epoch = 4 if drop_last else 5   # 23 samples, 4 unusable -> 19 usable
    assert len(uninterrupted) == 3 * per_epoch
    first = make()
    head = run_batches(first, stop_after)
    saved = json.loads(json.dumps(first.state()))
    resumed = make()
    resumed.restore(saved)
    assert_same_batches(head + list(resumed), uninterrupted)
    assert resumed.state()["epoch"] == 3
    # Every usable index appears once per epoch, in a seeded order.
    indices = np.concatenate([b["index"][b["sample_valid"]] for b in uninterrupted[:per_epoch]])
    expected = set(range(23)) - {0, 7, 14, 21}
    assert set(indices.tolist()) <= expected and len(set(indices.tolist())) == len(indices)
    if not drop_last:
        assert set(indices.tolist()) == expected
        assert (indices.tolist() == sorted(expected)) != shuffle


def test_loader_seeds_differ_and_skips_are_counted():
    a = SampleLoader(ToySource(), batch_size=4, seed=1, num_epochs=1)
    b = SampleLoader(ToySource(), batch_size=4, seed=2, num_epochs=1)
    first_a, first_b = next(iter(a)), next(iter(b))
    assert not np.array_equal(first_a["index"], first_b["index"])
    list(a)
    assert a.skipped.total >= 1 and set(a.skipped.summary()) == {"bad sample"}


def test_restore_rejects_another_configuration():
    loader = SampleLoader(ToySource(), batch_size=4, seed=1)
    state = loader.state()
    with pytest.raises(ValueError, match="seed"):
        SampleLoader(ToySource(), batch_size=4, seed=2).restore(state)
    with pytest.raises(ValueError, match="num_samples"):
        SampleLoader(ToySource(size=5), batch_size=4, seed=1).restore(state)


def test_prefetcher_reraises_in_consumer_and_shuts_down():
    loader = SampleLoader(ToySource(fail_at=9, bad_every=0), batch_size=2, seed=0,
                          shuffle=False, prefetch=2)
    seen = []
    with pytest.raises(RuntimeError, match="source broke at 9"):
        for batch in loader:
            seen.append(batch["index"].tolist())
    assert seen == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert not [t for t in threading.enumerate() if t.name == "a2gnn-prefetch"]


def test_prefetcher_stops_early_and_stays_bounded():
    source = ToySource(size=200, bad_every=0, delay=0.001)
    loader = SampleLoader(source, batch_size=1, seed=0, prefetch=3, num_epochs=1)
    taken = run_batches(loader, 2)
    assert len(taken) == 2
    assert not [t for t in threading.enumerate() if t.name == "a2gnn-prefetch"]
    # The producer ran at most the queue size (plus the item in hand) ahead.
    assert source.calls <= 2 + 3 + 2
    with Prefetcher(iter(range(5)), buffer_size=1) as stream:
        assert list(stream) == [0, 1, 2, 3, 4]
