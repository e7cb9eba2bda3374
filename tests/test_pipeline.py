"""data.pipeline: the global order against `SampleLoader` and a numpy permutation, shares
that stack into the global batch (2 and 4 shares, a fake collective over threads), each
share reading only its block, bad samples as fillers in place, resumption (from its own
state and from a `SampleLoader` checkpoint state).
"""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from a2gnn_jax.data.batching import SampleLoader
from a2gnn_jax.data.pipeline import BatchPlan, TrainPipeline
from helpers import ToySource, assert_same_batches, run_batches


class RecordingSource(ToySource):
    """ToySource that records every index asked for (thread-safe)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.asked, self._lock = [], threading.Lock()

    def get(self, index, rng):
        with self._lock:
            self.asked.append(int(index))
        return super().get(index, rng)


def expected_indices(num_samples, batch_size, seed, count, bad=lambda i: False):
    """Global batches' indices from a numpy permutation per epoch, -1 for bad ones."""
    batches, epoch = [], 0
    while len(batches) < count:
        order = np.random.default_rng([seed, epoch]).permutation(num_samples)
        for start in range(0, num_samples - batch_size + 1, batch_size):
            batches.append([-1 if bad(i) else int(i) for i in order[start:start + batch_size]])
        epoch += 1
    return batches[:count]


def run_shares(make, num_shares, count):
    """Each share's first `count` local batches, the shares iterated in parallel threads
    whose `agree_sizes` is a max over all of them (a collective, as across processes)."""
    barrier = threading.Barrier(num_shares)
    posted = [None] * num_shares

    def agree(share):
        def max_over_shares(sizes):
            posted[share] = np.asarray(sizes)
            barrier.wait()
            result = np.max(posted, axis=0)
            barrier.wait()
            return result
        return max_over_shares

    results = [None] * num_shares

    def run(share):
        results[share] = run_batches(make(share, agree(share)), count)

    threads = [threading.Thread(target=run, args=(share,)) for share in range(num_shares)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return results


@pytest.mark.parametrize("prefetch,threads", [(0, 1), (3, 2)])
def test_one_share_gives_sample_loader_batches(prefetch, threads):
    loader = SampleLoader(ToySource(bad_every=0), batch_size=4, seed=11)
    pipeline = TrainPipeline(ToySource(bad_every=0), batch_size=4, seed=11,
                             prefetch=prefetch, threads=threads)
    ours = run_batches(pipeline, 12)                  # 23 samples: 5 batches an epoch, 3 epochs
    assert_same_batches(ours, run_batches(loader, 12))
    assert [b["index"].tolist() for b in ours] == expected_indices(23, 4, 11, 12)
    assert pipeline.state() == loader.state()


@pytest.mark.parametrize("num_shares", [2, 4])
def test_shares_stack_into_the_global_batch_and_read_only_their_block(num_shares):
    batch_size, count = 8, 7
    sources = [RecordingSource(size=29, bad_every=0) for _ in range(num_shares)]
    make = lambda share, agree: TrainPipeline(  # noqa: E731
        sources[share], batch_size, seed=3, share=share, num_shares=num_shares, prefetch=2,
        threads=2, agree_sizes=agree)
    shares = run_shares(make, num_shares, count)
    global_batches = run_batches(SampleLoader(ToySource(size=29, bad_every=0), batch_size, 3),
                                 count)
    for k, expected in enumerate(global_batches):
        stacked = {key: np.concatenate([shares[s][k][key] for s in range(num_shares)])
                   for key in expected}
        assert_same_batches([stacked], [expected])
    # What each share read (prefetch included) lies in its own block of some batch.
    block = batch_size // num_shares
    blocks = expected_indices(29, batch_size, 3, count + 8)
    for share, source in enumerate(sources):
        own = {i for batch in blocks for i in batch[share * block:(share + 1) * block]}
        assert source.asked and set(source.asked) <= own
        first_batches = [i for batch in blocks[:count]
                         for i in batch[share * block:(share + 1) * block]]
        assert set(first_batches) <= set(source.asked)   # (threads read out of order)


def test_bad_samples_become_fillers_in_place():
    bad = lambda i: i % 7 == 0  # noqa: E731 - ToySource's default unusable indices
    pipeline = TrainPipeline(ToySource(), batch_size=4, seed=5, prefetch=2)
    batches = run_batches(pipeline, 10)
    expected = expected_indices(23, 4, 5, 10, bad)
    assert [b["index"].tolist() for b in batches] == expected
    for batch, indices in zip(batches, expected):
        np.testing.assert_array_equal(batch["sample_valid"], np.asarray(indices) >= 0)
        assert not batch["mask2d"][~batch["sample_valid"]].any()
    assert pipeline.skipped.total == sum(i < 0 for b in expected for i in b)


@pytest.mark.parametrize("stop_after", [1, 4, 6])
def test_resumed_pipeline_sees_the_uninterrupted_batches(stop_after):
    make = lambda: TrainPipeline(ToySource(), batch_size=4, seed=2, prefetch=2)  # noqa: E731
    uninterrupted = run_batches(make(), 12)
    first = make()
    head = run_batches(first, stop_after)
    saved = json.loads(json.dumps(first.state()))
    resumed = make()
    resumed.restore(saved)
    assert_same_batches(head + run_batches(resumed, 12 - stop_after), uninterrupted)


def test_restores_a_sample_loader_checkpoint_state():
    """A state saved by the previous loader (checkpoints of earlier runs) continues with
    the batches that loader would have produced (no bad samples)."""
    loader = SampleLoader(ToySource(bad_every=0), batch_size=4, seed=9)
    run_batches(loader, 7)
    saved = json.loads(json.dumps(loader.state()))
    assert set(saved) == {"epoch", "cursor", "seed", "batch_size", "num_samples", "shuffle",
                          "drop_last"}
    pipeline = TrainPipeline(ToySource(bad_every=0), batch_size=4, seed=9, prefetch=0)
    pipeline.restore(saved)
    assert_same_batches(run_batches(pipeline, 6), run_batches(loader, 6))
    with pytest.raises(ValueError, match="seed"):
        TrainPipeline(ToySource(), batch_size=4, seed=1).restore(saved)


@pytest.mark.parametrize("num_samples,batch_size,drop_last,start", [
    (23, 4, True, (0, 0)), (23, 4, False, (2, 0)), (23, 4, True, (1, 21)),
    (8, 4, True, (0, 5))])
def test_batch_plan_walks_epochs(num_samples, batch_size, drop_last, start):
    plan = BatchPlan(num_samples, batch_size, drop_last, *start)
    # Brute force: walk positions one batch at a time.
    epoch, cursor, walked = start[0], start[1], []
    while len(walked) < 15:
        fits = num_samples - cursor >= batch_size or (not drop_last and cursor < num_samples)
        if not fits:
            epoch, cursor = epoch + 1, 0
            continue
        walked.append((epoch, cursor))
        cursor += batch_size
    assert [plan.locate(k) for k in range(15)] == walked
    # Resuming from the position after batch k starts at batch k + 1.
    for k in range(14):
        resumed = BatchPlan(num_samples, batch_size, drop_last, *plan.after(k))
        assert resumed.locate(0) == walked[k + 1]


def test_rejects_uneven_shares():
    with pytest.raises(ValueError, match="num_shares=3"):
        TrainPipeline(ToySource(), batch_size=4, seed=0, num_shares=3)
    with pytest.raises(ValueError, match="share=2"):
        TrainPipeline(ToySource(), batch_size=4, seed=0, share=2, num_shares=2)
