"""Padded batches of samples, a background prefetcher, and a resumable seeded loader.

`pad_batch` turns `Sample`s into the shared array interface: each side padded to the
smallest bucket that holds the largest sample of the batch (few distinct shapes, so few
jit compilations), valid entries first, padding masked out, dustbins of `matches_bin` at
the last index of the padded axes.

`SampleLoader` draws samples from any `source` with `__len__` and
`get(index, rng) -> Sample`. Everything random is a function of (seed, epoch, index): the
epoch's order comes from (seed, epoch), each sample's generator from (seed, epoch, index).
Its position (epoch, cursor) is therefore all a resumed run needs to see exactly the
batches an uninterrupted run would.
"""
from __future__ import annotations

import queue
import threading
from typing import Any, Iterable, Iterator, Optional, Sequence

import numpy as np

from a2gnn_jax.data.gomatch_format import SkipCounter
from a2gnn_jax.data.records import BadSampleError, Sample

DEFAULT_BUCKETS = (128, 256, 512, 1024)


def bucket_size(count: int, buckets: Sequence[int]) -> Optional[int]:
    """The smallest bucket >= count, or None when count is above the largest."""
    for size in sorted(buckets):
        if count <= size:
            return int(size)
    return None


def pad_batch(samples: Sequence[Optional[Sample]], buckets: Sequence[int] = DEFAULT_BUCKETS,
              batch_size: Optional[int] = None,
              indices: Optional[Sequence[int]] = None,
              sizes: Optional[tuple[int, int]] = None) -> dict[str, np.ndarray]:
    """Stacks samples into padded numpy arrays (B = batch_size or len(samples)).

    A `None` entry is a filler slot (as are the slots past the samples up to
    `batch_size`). `sizes` (2D, 3D counts): pad to at least the buckets of these (the
    largest sample of a global batch split over processes), so that every process's
    block has the same shape.

    Returns, with M / N the 2D / 3D bucket:
      pts2d (B, M, 2), pts2d_pix (B, M, 2), color2d (B, M, 3) float32; mask2d (B, M) bool;
      pts3d (B, N, 2), pts3d_world (B, N, 3), color3d (B, N, 3) float32; mask3d (B, N) bool;
      matches_bin (B, N + 1, M + 1) bool, dustbins at row N / column M;
      R (B, 3, 3), t (B, 3), K (B, 3, 3) float32 (identity / zero for fillers);
      db_index (B, N) int32 (-1 padding); index (B,) int32 (`indices`, -1 for fillers);
      sample_valid (B,) bool, false for the filler samples that complete `batch_size`.
    Padded entries are zero (masks and matches false).
    """
    samples = list(samples)
    present = [sample for sample in samples if sample is not None]
    if not present and sizes is None:
        raise ValueError("pad_batch: no samples")
    if batch_size is not None and len(samples) > batch_size:
        raise ValueError(f"pad_batch: {len(samples)} samples, more than "
                         f"batch_size={batch_size}")
    padded = []
    for side, count_of, at_least in (("2D keypoints", lambda s: s.num_2d, sizes and sizes[0]),
                                     ("3D points", lambda s: s.num_3d, sizes and sizes[1])):
        largest = max(present, key=count_of, default=None)
        count = max(count_of(largest) if largest is not None else 0, at_least or 0)
        size = bucket_size(count, buckets)
        if size is None:
            what = f"sample {largest.name!r}" if largest is not None and \
                count_of(largest) == count else "the global batch's largest sample"
            raise ValueError(f"pad_batch: {what} has {count} {side}, more than the largest "
                             f"bucket {max(buckets)}")
        padded.append(size)
    M, N = padded
    B = batch_size or len(samples)

    batch = dict(
        pts2d=np.zeros((B, M, 2), np.float32), pts2d_pix=np.zeros((B, M, 2), np.float32),
        color2d=np.zeros((B, M, 3), np.float32), mask2d=np.zeros((B, M), bool),
        pts3d=np.zeros((B, N, 2), np.float32), pts3d_world=np.zeros((B, N, 3), np.float32),
        color3d=np.zeros((B, N, 3), np.float32), mask3d=np.zeros((B, N), bool),
        matches_bin=np.zeros((B, N + 1, M + 1), bool),
        R=np.tile(np.eye(3, dtype=np.float32), (B, 1, 1)), t=np.zeros((B, 3), np.float32),
        K=np.tile(np.eye(3, dtype=np.float32), (B, 1, 1)),
        db_index=np.full((B, N), -1, np.int32), index=np.full((B,), -1, np.int32),
        sample_valid=np.zeros((B,), bool),
    )
    for b, sample in enumerate(samples):
        if sample is None:
            continue
        m, n = sample.num_2d, sample.num_3d
        if sample.matches_bin.shape != (n + 1, m + 1):
            raise ValueError(f"pad_batch: sample {sample.name!r}: matches_bin has shape "
                             f"{sample.matches_bin.shape}, expected {(n + 1, m + 1)}")
        batch["pts2d"][b, :m] = sample.pts2d
        batch["pts2d_pix"][b, :m] = sample.pts2d_pix
        batch["color2d"][b, :m] = sample.color2d
        batch["mask2d"][b, :m] = True
        batch["pts3d"][b, :n] = sample.pts3d
        batch["pts3d_world"][b, :n] = sample.pts3d_world
        batch["color3d"][b, :n] = sample.color3d
        batch["mask3d"][b, :n] = True
        batch["matches_bin"][b, :n, :m] = sample.matches_bin[:-1, :-1]
        batch["matches_bin"][b, :n, M] = sample.matches_bin[:-1, -1]
        batch["matches_bin"][b, N, :m] = sample.matches_bin[-1, :-1]
        batch["R"][b], batch["t"][b], batch["K"][b] = sample.R, sample.t, sample.K
        batch["db_index"][b, :n] = sample.db_index
        batch["sample_valid"][b] = True
    if indices is not None:
        batch["index"][:len(samples)] = np.where(batch["sample_valid"][:len(samples)],
                                                 np.asarray(indices, np.int32), -1)
    return batch


class Prefetcher:
    """Runs an iterable in a background thread, `buffer_size` items ahead.

    An exception raised by the iterable is re-raised in the consumer (at the position it
    happened). `close()` (or leaving the `with` block) stops and joins the thread.
    """

    _DONE = object()

    def __init__(self, iterable: Iterable, buffer_size: int = 2):
        if buffer_size < 1:
            raise ValueError(f"buffer_size={buffer_size}: must be >= 1")
        self._queue: queue.Queue = queue.Queue(maxsize=buffer_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(iterable,), daemon=True,
                                        name="a2gnn-prefetch")
        self._finished = False
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, iterable: Iterable) -> None:
        try:
            for item in iterable:
                if not self._put((True, item)):
                    return
        except BaseException as err:  # noqa: BLE001 - handed to the consumer
            self._put((False, err))
            return
        self._put((True, self._DONE))

    def __iter__(self) -> "Prefetcher":
        return self

    def __next__(self):
        if self._finished:
            raise StopIteration
        ok, item = self._queue.get()
        if not ok:
            self._finished = True
            self.close()
            raise item
        if item is self._DONE:
            self._finished = True
            self.close()
            raise StopIteration
        return item

    def close(self) -> None:
        self._stop.set()
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SampleLoader:
    """Seeded, resumable batches of padded samples.

    Args:
      source: `__len__` and `get(index, rng) -> Sample`; a `BadSampleError` from it skips
        that index (counted in `skipped`), any other exception propagates.
      batch_size: samples per batch; a last partial batch is dropped (`drop_last`) or
        completed with filler samples (`sample_valid` false).
      seed: fixes the order of every epoch and every sample's random generator.
      shuffle: a new order per epoch, else index order.
      num_epochs: iteration stops after this many epochs (None: never).
      buckets: pad sizes of `pad_batch`.
      prefetch: batches built ahead in a background thread (0: none).

    Iterating continues from the current position; `state()` is the position after the
    last batch handed to the consumer (JSON-able), `restore(state)` returns to it.
    """

    def __init__(self, source, batch_size: int, seed: int, *, shuffle: bool = True,
                 drop_last: bool = True, num_epochs: Optional[int] = None,
                 buckets: Sequence[int] = DEFAULT_BUCKETS, prefetch: int = 0,
                 skipped: Optional[SkipCounter] = None):
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: must be >= 1")
        self.source = source
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.num_epochs = num_epochs
        self.buckets = tuple(buckets)
        self.prefetch = prefetch
        self.skipped = skipped if skipped is not None else SkipCounter()
        self._epoch, self._cursor = 0, 0

    def __len__(self) -> int:
        """Batches per epoch when no sample is skipped."""
        full, rest = divmod(len(self.source), self.batch_size)
        return full + (1 if rest and not self.drop_last else 0)

    def epoch_order(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(len(self.source))
        return np.random.default_rng([self.seed, epoch]).permutation(len(self.source))

    def sample_rng(self, epoch: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, epoch, int(index)])

    def state(self) -> dict[str, Any]:
        return dict(epoch=self._epoch, cursor=self._cursor, seed=self.seed,
                    batch_size=self.batch_size, num_samples=len(self.source),
                    shuffle=self.shuffle, drop_last=self.drop_last)

    def restore(self, state: dict[str, Any]) -> None:
        for key in ("seed", "batch_size", "num_samples", "shuffle", "drop_last"):
            if key in state and state[key] != self.state()[key]:
                raise ValueError(f"SampleLoader.restore: saved {key}={state[key]!r} but this "
                                 f"loader has {key}={self.state()[key]!r}")
        epoch, cursor = int(state["epoch"]), int(state["cursor"])
        if not 0 <= cursor <= len(self.source):
            raise ValueError(f"SampleLoader.restore: cursor={cursor} outside "
                             f"0..{len(self.source)}")
        self._epoch, self._cursor = epoch, cursor

    def _positioned_batches(self, epoch: int, cursor: int) -> Iterator[tuple[int, int, dict]]:
        """(epoch, cursor) after each batch, and the batch, from a position onwards."""
        while self.num_epochs is None or epoch < self.num_epochs:
            order = self.epoch_order(epoch)
            samples, indices = [], []
            while cursor < len(order):
                index = int(order[cursor])
                cursor += 1
                try:
                    sample = self.source.get(index, self.sample_rng(epoch, index))
                except BadSampleError as err:
                    self.skipped.add("bad sample", f"index {index}: {err}")
                    continue
                samples.append(sample)
                indices.append(index)
                if len(samples) == self.batch_size:
                    after = (epoch + 1, 0) if cursor == len(order) else (epoch, cursor)
                    yield (*after, pad_batch(samples, self.buckets, self.batch_size, indices))
                    samples, indices = [], []
            if samples and not self.drop_last:
                yield (epoch + 1, 0,
                       pad_batch(samples, self.buckets, self.batch_size, indices))
            epoch, cursor = epoch + 1, 0

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        produced = self._positioned_batches(self._epoch, self._cursor)
        stream = Prefetcher(produced, self.prefetch) if self.prefetch else produced
        try:
            for epoch, cursor, batch in stream:
                self._epoch, self._cursor = epoch, cursor
                yield batch
        finally:
            if isinstance(stream, Prefetcher):
                stream.close()
        # Ran to the end (a dropped partial batch may have left the cursor short of it).
        if self.num_epochs is not None and self._epoch < self.num_epochs:
            self._epoch, self._cursor = self.num_epochs, 0
