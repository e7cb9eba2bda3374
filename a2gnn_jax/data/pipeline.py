"""The training input pipeline: one global order of batches, each process loading its share.

Global order (the same as `batching.SampleLoader`'s): epoch e visits the source in the
order `default_rng([seed, e]).permutation(n)` (index order without shuffling); its
batches are consecutive runs of `batch_size` positions from the epoch's start (or from
a restored cursor), a last partial run dropped (`drop_last`) or completed with fillers;
sample `index` of epoch e is built with the generator `default_rng([seed, e, index])`.
None of this depends on the number of processes or devices.

Sharding: global batch k is split into `num_shares` equal consecutive blocks of
`batch_size / num_shares` positions; share s (a process, whose devices hold that block
of the batch axis) builds only block s. A sample whose source raises `BadSampleError`
becomes a filler (`sample_valid` false, counted in `skipped`) instead of being replaced
by the next one (what `SampleLoader` does): the slots of every other sample, and so the
work of every other process, stay where they are. Without bad samples the batches are
exactly `SampleLoader`'s.

Padding: every share pads to the bucket of the largest sample of the whole global batch
(`agree_sizes`, a max over processes), so the local blocks stack into one global array.

Position: (epoch, cursor) of the next global batch, JSON-able in `SampleLoader`'s state
format, so checkpoints written by either restore into the other, with any number of
processes. (Grain's own iterator state counts this process's elements since the dataset
was built: it would not carry over to another process count, hence our own position.)

Loading runs in Grain (`grain.MapDataset` over this share's slots, batched, read by
`ReadOptions(num_threads)` threads `prefetch` batches ahead, optionally in worker
processes), which keeps the order whatever the thread count.
"""
from __future__ import annotations

import functools
import sys
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from a2gnn_jax.data.batching import DEFAULT_BUCKETS, pad_batch
from a2gnn_jax.data.gomatch_format import SkipCounter
from a2gnn_jax.data.records import BadSampleError

_STATE_KEYS = ("seed", "batch_size", "num_samples", "shuffle", "drop_last")


class BatchPlan:
    """Where global batch k (counted from a start position) lies: (epoch, first cursor).

    The first epoch starts at `start_cursor`; every later epoch at 0. With `drop_last`
    an epoch holds as many whole batches as fit; without, one more partial batch.
    """

    def __init__(self, num_samples: int, batch_size: int, drop_last: bool,
                 start_epoch: int = 0, start_cursor: int = 0):
        if num_samples < 1:
            raise ValueError(f"BatchPlan: num_samples={num_samples}: expected >= 1")
        self.num_samples, self.batch_size, self.drop_last = num_samples, batch_size, drop_last
        self.per_epoch = self._batches_from(0)
        if self.per_epoch == 0:
            raise ValueError(f"BatchPlan: {num_samples} samples hold no batch of {batch_size} "
                             "with drop_last")
        self.start_epoch, self.start_cursor = int(start_epoch), int(start_cursor)
        self.first_epoch_batches = self._batches_from(self.start_cursor)

    def _batches_from(self, cursor: int) -> int:
        left = max(self.num_samples - cursor, 0)
        full, rest = divmod(left, self.batch_size)
        return full + (1 if rest and not self.drop_last else 0)

    def locate(self, k: int) -> tuple[int, int]:
        """(epoch, cursor of its first position) of global batch k >= 0."""
        if k < self.first_epoch_batches:
            return self.start_epoch, self.start_cursor + k * self.batch_size
        later, within = divmod(k - self.first_epoch_batches, self.per_epoch)
        return self.start_epoch + 1 + later, within * self.batch_size

    def after(self, k: int) -> tuple[int, int]:
        """The position (epoch, cursor) once global batch k has been consumed."""
        epoch, cursor = self.locate(k)
        cursor += self.batch_size
        return (epoch, cursor) if cursor < self.num_samples else (epoch + 1, 0)


class _ShareSlots:
    """Grain's random-access source: element i is this share's i-th slot (epoch, index),
    index -1 for a filler past the end of an epoch (partial batch)."""

    def __init__(self, plan: BatchPlan, order: Callable[[int], np.ndarray], share: int,
                 share_size: int):
        self.plan, self.order, self.share, self.share_size = plan, order, share, share_size

    def __len__(self) -> int:
        return sys.maxsize   # endless: the loop decides how many steps it takes

    def __getitem__(self, i: int) -> tuple[int, int]:
        k, j = divmod(int(i), self.share_size)
        epoch, cursor = self.plan.locate(k)
        position = cursor + self.share * self.share_size + j
        if position >= self.plan.num_samples:
            return epoch, -1
        return epoch, int(self.order(epoch)[position])


class _LoadSlot:
    """(index, Sample or None, error message or None) of one slot (picklable for workers)."""

    def __init__(self, source, seed: int):
        self.source, self.seed = source, seed

    def __call__(self, slot: tuple[int, int]):
        epoch, index = slot
        if index < 0:
            return index, None, None
        try:
            sample = self.source.get(index, np.random.default_rng([self.seed, epoch, index]))
        except BadSampleError as err:
            return index, None, str(err)
        return index, sample, None


def _over_processes(values: np.ndarray, reduce) -> np.ndarray:
    """`reduce` (axis 0) of a small int vector over all JAX processes (a collective:
    every process calls it at the same point)."""
    import jax
    values = np.asarray(values, np.int64)
    if jax.process_count() == 1:
        return values
    from jax.experimental import multihost_utils
    gathered = multihost_utils.process_allgather(values.astype(np.int32))
    return reduce(np.asarray(gathered).reshape(jax.process_count(), -1), axis=0)


def process_max(values: np.ndarray) -> np.ndarray:
    """The element-wise max of `values` over all JAX processes (itself with one)."""
    return _over_processes(values, np.max)


def process_sum(values: np.ndarray) -> np.ndarray:
    """The element-wise sum of `values` over all JAX processes (itself with one)."""
    return _over_processes(values, np.sum)


class TrainPipeline:
    """Endless seeded batches of this share of the global batch, resumable.

    Args:
      source: `__len__` and `get(index, rng) -> Sample` (picklable for `workers` > 0).
      batch_size: samples per global batch; `num_shares` must divide it.
      seed, shuffle, drop_last: the global order (module doc).
      share, num_shares: which block of each global batch this process builds.
      buckets: pad sizes (`batching.pad_batch`).
      prefetch: local batches built ahead (0: none, built on demand in this thread).
      threads: Grain reader threads (with prefetch > 0).
      workers: Grain worker processes (0: none).
      skipped: counts the bad samples.
      agree_sizes: (2,) local max (2D, 3D) counts -> the max over all shares; default
        `process_max` (a collective when there are several processes).

    Iterating yields (batch_size / num_shares)-sample padded batches; `state()` is the
    position after the last one handed out, `restore(state)` returns to it.
    """

    def __init__(self, source, batch_size: int, seed: int, *, share: int = 0,
                 num_shares: int = 1, shuffle: bool = True, drop_last: bool = True,
                 buckets: Sequence[int] = DEFAULT_BUCKETS, prefetch: int = 2,
                 threads: int = 2, workers: int = 0, skipped: Optional[SkipCounter] = None,
                 agree_sizes: Optional[Callable[[np.ndarray], np.ndarray]] = None):
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: must be >= 1")
        if num_shares < 1 or batch_size % num_shares:
            raise ValueError(f"batch_size={batch_size} does not split into num_shares="
                             f"{num_shares} equal blocks")
        if not 0 <= share < num_shares:
            raise ValueError(f"share={share}: expected 0..{num_shares - 1}")
        self.source = source
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.share, self.num_shares = int(share), int(num_shares)
        self.share_size = self.batch_size // self.num_shares
        self.shuffle, self.drop_last = shuffle, drop_last
        self.buckets = tuple(buckets)
        self.prefetch, self.threads, self.workers = int(prefetch), int(threads), int(workers)
        self.skipped = skipped if skipped is not None else SkipCounter()
        self.agree_sizes = agree_sizes or process_max
        self._epoch, self._cursor = 0, 0

    # ------------------------------------------------------------------ order, position
    def epoch_order(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(len(self.source))
        return np.random.default_rng([self.seed, epoch]).permutation(len(self.source))

    def state(self) -> dict[str, Any]:
        return dict(epoch=self._epoch, cursor=self._cursor, seed=self.seed,
                    batch_size=self.batch_size, num_samples=len(self.source),
                    shuffle=self.shuffle, drop_last=self.drop_last)

    def restore(self, state: dict[str, Any]) -> None:
        """Returns to a position of `state()` (or of `SampleLoader.state()`)."""
        mine = self.state()
        for key in _STATE_KEYS:
            if key in state and state[key] != mine[key]:
                raise ValueError(f"TrainPipeline.restore: saved {key}={state[key]!r} but this "
                                 f"pipeline has {key}={mine[key]!r}")
        epoch, cursor = int(state["epoch"]), int(state["cursor"])
        if not 0 <= cursor <= len(self.source):
            raise ValueError(f"TrainPipeline.restore: cursor={cursor} outside "
                             f"0..{len(self.source)}")
        self._epoch, self._cursor = epoch, cursor

    # ------------------------------------------------------------------------ batches
    def _dataset(self, plan: BatchPlan):
        import grain
        order = functools.lru_cache(maxsize=2)(self.epoch_order)
        dataset = (grain.MapDataset.source(_ShareSlots(plan, order, self.share,
                                                       self.share_size))
                   .map(_LoadSlot(self.source, self.seed))
                   .batch(self.share_size, batch_fn=tuple))
        if self.prefetch <= 0:
            return dataset
        # More threads than buffered batches would idle (Grain warns about it).
        stream = dataset.to_iter_dataset(grain.ReadOptions(
            num_threads=max(min(self.threads, self.prefetch), 1),
            prefetch_buffer_size=self.prefetch))
        if self.workers > 0:
            stream = stream.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.workers))
        return stream

    def _padded(self, slots: Sequence[tuple]) -> dict[str, np.ndarray]:
        samples, indices = [], []
        for index, sample, error in slots:
            if error is not None:
                self.skipped.add("bad sample", f"index {index}: {error}")
            samples.append(sample)
            indices.append(index if sample is not None else -1)
        present = [sample for sample in samples if sample is not None]
        local = np.array([max((s.num_2d for s in present), default=0),
                          max((s.num_3d for s in present), default=0)], np.int64)
        sizes = np.asarray(self.agree_sizes(local)).reshape(2)
        return pad_batch(samples, self.buckets, self.share_size, indices,
                         sizes=(int(sizes[0]), int(sizes[1])))

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        plan = BatchPlan(len(self.source), self.batch_size, self.drop_last,
                         self._epoch, self._cursor)
        dataset = self._dataset(plan)
        stream = iter(dataset) if self.prefetch > 0 else (dataset[k] for k in
                                                          range(sys.maxsize))
        try:
            for k, slots in enumerate(stream):
                batch = self._padded(slots)
                self._epoch, self._cursor = plan.after(k)
                yield batch
        finally:
            close = getattr(stream, "close", None)
            if close is not None:
                close()
