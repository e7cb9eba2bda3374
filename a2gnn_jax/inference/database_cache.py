"""A per-map cache of the matcher's database side (`A2GNN.encode_database`).

What a database image contributes before the first cross layer (its 3D encoders, its kNN
graph, the 3D half of the self layers) does not depend on the query, and a map is queried
many times. `DatabaseCache` computes it once per database image and keeps it, unpadded,
as `Entry` (desc3d (n, D) float32, knn_idx (n, k) int32 with -1 at invalid slots); `states`
pads the entries of a batch back into the `database_state` the model takes.

Keys, so that a stale cache is rebuilt and never used:
- the cache's `key`: format version, a digest of the source of the code that computes
  the entries (`code_digest`), a digest of the parameter values, the model config
  (with its compute_dtype, the precision). A file with another key is stale: `load`
  says so and starts empty; `save` then replaces it.
- each entry's key: a digest of that image's 3D inputs (point count, bearing vectors,
  colours), so an image whose data changed misses and is recomputed; entries no image
  asked for since loading are dropped when saving.

Checks, so that a corrupt entry is rebuilt and never used: the file stores a sha256 of
every entry (its key, rows and values) and one of the list of them; `load` checks the
file's structure (arrays, dtypes, row counts that agree), then each entry's digest,
finite and not all-zero descriptors and neighbour indices in -1..n-1. An entry that
fails is left out (status "corrupt", the file and the entry named) and recomputed when
an image asks for it; a file whose structure fails is used for nothing.

Storage: one `.npz` per (checkpoint, precision) in a cache folder (`cache_file`), beside
the prepared map by default; written atomically. A file there that is not a cache (or
is too damaged to tell) is never overwritten: `load` and `save` raise `NotACacheError`
naming it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import re
import tempfile
import zipfile
import zlib
from typing import Any, Iterable, Mapping, Optional, Sequence

import jax
import numpy as np

from a2gnn_jax.network import graph as graph_lib
from a2gnn_jax.network import layers as layers_lib
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.config import ModelConfig, to_dict
from a2gnn_jax.data.batching import DEFAULT_BUCKETS, bucket_size

FORMAT_FAMILY = "a2gnn-jax database cache"
FORMAT = f"{FORMAT_FAMILY} v2"
DEFAULT_BATCH_SIZE = 8
# The modules whose code computes an entry (`A2GNN.encode_database`).
ENTRY_CODE = (model_lib, layers_lib, graph_lib)
_ARRAYS = ("format", "key", "digests", "counts", "desc3d", "knn_idx", "entry_sha256",
           "entries_sha256")
_INPUT_DIGEST = re.compile(r"[0-9a-f]{40}")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One database image's `encode_database` output at its n valid points.

    Attributes:
      desc3d: (n, D) float32 descriptors after the self layers before the first cross layer.
      knn_idx: (n, k) int32 neighbour indices, -1 at invalid slots.
    """

    desc3d: np.ndarray
    knn_idx: np.ndarray

    @property
    def nbytes(self) -> int:
        return self.desc3d.nbytes + self.knn_idx.nbytes


def params_digest(params: Any) -> str:
    """sha256 of the parameter tree (names, dtypes, shapes and values)."""
    digest = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(params),
                             key=lambda item: jax.tree_util.keystr(item[0])):
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}:{array.dtype.str}:{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


_CODE_DIGEST: list[str] = []


def code_digest() -> str:
    """sha256 of the source files of `ENTRY_CODE` (an edit there makes caches stale)."""
    if not _CODE_DIGEST:
        digest = hashlib.sha256()
        for module in ENTRY_CODE:
            path = pathlib.Path(module.__file__)
            digest.update(f"{module.__name__}:".encode())
            digest.update(path.read_bytes())
        _CODE_DIGEST.append(digest.hexdigest())
    return _CODE_DIGEST[0]


def cache_key(params: Any, config: ModelConfig) -> dict:
    """What a cache's entries depend on besides the data: format, code, parameters, config."""
    return {"format": FORMAT, "code_sha256": code_digest(),
            "params_sha256": params_digest(params), "model": to_dict(config)}


def entry_digest(digest: str, entry: "Entry") -> str:
    """sha256 of one entry: its key (the inputs' digest), row count, dtypes and values."""
    hasher = hashlib.sha256(f"{digest};{entry.desc3d.dtype.str}{entry.desc3d.shape};"
                            f"{entry.knn_idx.dtype.str}{entry.knn_idx.shape};".encode())
    hasher.update(np.ascontiguousarray(entry.desc3d).tobytes())
    hasher.update(np.ascontiguousarray(entry.knn_idx).tobytes())
    return hasher.hexdigest()


def entries_digest(digests: Sequence[str], entry_digests: Sequence[str]) -> str:
    """sha256 of the list of (key, entry digest) a file holds."""
    return hashlib.sha256(json.dumps([list(digests), list(entry_digests)]).encode()).hexdigest()


def key_digest(key: Mapping) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def cache_file(folder: str | pathlib.Path, key: Mapping) -> pathlib.Path:
    """The file of `key`'s cache in `folder` (one file per checkpoint and precision)."""
    return pathlib.Path(folder) / f"{key_digest(key)[:16]}.npz"


def default_folder(map_path: str | pathlib.Path) -> pathlib.Path:
    """`MAP` -> `MAP.a2gnn-cache` beside it (a folder or a file map alike)."""
    map_path = pathlib.Path(map_path)
    return map_path.with_name(f"{map_path.name}.a2gnn-cache")


def inputs_digest(pts3d: np.ndarray, color3d: Optional[np.ndarray]) -> str:
    """Digest of one image's valid 3D inputs: pts3d (n, 2), color3d (n, 3) or None."""
    digest = hashlib.blake2b(digest_size=20)
    pts3d = np.ascontiguousarray(pts3d, np.float32)
    digest.update(f"{len(pts3d)};".encode())
    digest.update(pts3d.tobytes())
    if color3d is not None:
        digest.update(np.ascontiguousarray(color3d, np.float32).tobytes())
    return digest.hexdigest()


class NotACacheError(ValueError):
    """A file where a cache file should be that is not one (never overwritten)."""


class DatabaseCache:
    """`encode_database` outputs per database image, computed on first use.

    Args:
      params, config: the matcher (its config's compute_dtype is the cache's precision).
      batch_size: images per `encode_database` call in `ensure`.
    """

    def __init__(self, params: Any, config: ModelConfig, batch_size: int = DEFAULT_BATCH_SIZE,
                 buckets: Sequence[int] = DEFAULT_BUCKETS):
        self.params = params
        self.config = config
        self.key = cache_key(params, config)
        self.batch_size = batch_size
        self.buckets = tuple(buckets)
        self.entries: dict[str, Entry] = {}
        self.used: set[str] = set()     # digests asked for since creation
        self.loaded: set[str] = set()   # digests read by `load`
        self.computed = 0               # images encoded by this object (cache misses)
        self.problems: list[str] = []   # why `load` refused entries or the whole file
        module = model_lib.A2GNN(config)
        self._encode = jax.jit(lambda p, keys: module.apply({"params": p}, keys,
                                                            method="encode_database"))

    # ------------------------------------------------------------------ lookups
    def _digest(self, pts3d: np.ndarray, color3d: Optional[np.ndarray]) -> str:
        return inputs_digest(pts3d, color3d if self.config.use_color_encoder else None)

    def ensure(self, images: Iterable[tuple[np.ndarray, Optional[np.ndarray]]],
               progress=None) -> int:
        """Computes the missing entries of `images` ((pts3d (n, 2), color3d (n, 3) or
        None) each), `batch_size` at a time, padded to their bucket. Returns how many
        were computed. `progress` wraps the iteration over batches (e.g. tqdm)."""
        missing: dict[str, tuple[np.ndarray, Optional[np.ndarray]]] = {}
        for pts3d, color3d in images:
            digest = self._digest(pts3d, color3d)
            self.used.add(digest)
            if digest not in self.entries:
                missing[digest] = (pts3d, color3d)
        by_bucket: dict[int, list[str]] = {}
        for digest, (pts3d, _) in missing.items():
            size = bucket_size(len(pts3d), self.buckets)
            if size is None:
                raise ValueError(f"database cache: an image with {len(pts3d)} 3D points, more "
                                 f"than the largest bucket {max(self.buckets)}")
            by_bucket.setdefault(size, []).append(digest)
        chunks = [(size, digests[start:start + self.batch_size])
                  for size, digests in sorted(by_bucket.items())
                  for start in range(0, len(digests), self.batch_size)]
        for size, digests in (progress(chunks) if progress else chunks):
            keys = self._padded_keys([missing[d] for d in digests], size)
            self._store(digests, keys)
        return len(missing)

    def states(self, batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The `database_state` of a padded batch's 3D side, from the cache.

        Samples whose inputs miss are encoded now (the batch's 3D side in one call) and
        kept; samples without a valid 3D point (fillers) get the padding's state.

        Args:
          batch: `pts3d` (B, N, 2), `mask3d` (B, N), [`color3d` (B, N, 3)].
        Returns:
          `desc3d` (B, N, D) float32, `knn_idx` (B, N, k) int32, `knn_valid` (B, N, k).
        """
        pts3d = np.asarray(batch["pts3d"], np.float32)
        mask3d = np.asarray(batch["mask3d"], bool)
        color3d = (np.asarray(batch["color3d"], np.float32) if self.config.use_color_encoder
                   else None)
        counts = mask3d.sum(axis=1)
        digests = [None if n == 0 else
                   self._digest(pts3d[b, :n], None if color3d is None else color3d[b, :n])
                   for b, n in enumerate(counts)]
        self.used.update(d for d in digests if d is not None)
        missing = [b for b, d in enumerate(digests) if d is not None and d not in self.entries]
        if missing:
            keys = {"pts3d": pts3d, "mask3d": mask3d}
            if color3d is not None:
                keys["color3d"] = color3d
            self._store([digests[b] if b in missing else None for b in range(len(digests))],
                        keys)
        samples, slots = pts3d.shape[:2]
        k, dim = self.config.num_neighbors, self.config.feature_dim
        desc3d = np.zeros((samples, slots, dim), np.float32)
        # Invalid slots point at the point itself, as `graph.knn_graph` leaves them.
        knn_idx = np.broadcast_to(np.arange(slots, dtype=np.int32)[None, :, None],
                                  (samples, slots, k)).copy()
        knn_valid = np.zeros((samples, slots, k), bool)
        for b, digest in enumerate(digests):
            if digest is None:
                continue
            entry, n = self.entries[digest], counts[b]
            desc3d[b, :n] = entry.desc3d
            valid = entry.knn_idx >= 0
            knn_valid[b, :n] = valid
            knn_idx[b, :n] = np.where(valid, entry.knn_idx, knn_idx[b, :n])
        return {"desc3d": desc3d, "knn_idx": knn_idx, "knn_valid": knn_valid}

    def _padded_keys(self, images: Sequence[tuple[np.ndarray, Optional[np.ndarray]]],
                     size: int) -> dict[str, np.ndarray]:
        """`batch_size` samples padded to `size` points (fillers after the images)."""
        keys = {"pts3d": np.zeros((self.batch_size, size, 2), np.float32),
                "mask3d": np.zeros((self.batch_size, size), bool)}
        if self.config.use_color_encoder:
            keys["color3d"] = np.zeros((self.batch_size, size, 3), np.float32)
        for b, (pts3d, color3d) in enumerate(images):
            n = len(pts3d)
            keys["pts3d"][b, :n] = pts3d
            keys["mask3d"][b, :n] = True
            if self.config.use_color_encoder:
                keys["color3d"][b, :n] = color3d
        return keys

    def _store(self, digests: Sequence[Optional[str]], keys: dict[str, np.ndarray]) -> None:
        """Encodes the padded `keys` and keeps sample b's valid rows under digests[b]."""
        state = jax.device_get(self._encode(self.params, keys))
        counts = keys["mask3d"].sum(axis=1)
        for b, digest in enumerate(digests):
            if digest is None:
                continue
            n = counts[b]
            idx = np.where(state["knn_valid"][b, :n], state["knn_idx"][b, :n], -1)
            self.entries[digest] = Entry(np.array(state["desc3d"][b, :n], np.float32),
                                         idx.astype(np.int32))
            self.computed += 1

    # ------------------------------------------------------------------ files
    @property
    def dirty(self) -> bool:
        """Whether `save` would write something else than what was loaded."""
        return self.computed > 0 or self.loaded != (self.used & set(self.entries))

    @property
    def nbytes(self) -> int:
        return sum(entry.nbytes for entry in self.entries.values())

    def load(self, path: str | pathlib.Path) -> str:
        """Adds the entries of the cache file at `path` if its key is this cache's.

        Returns "loaded", "missing" (no file), "stale" (another key or format: not
        used; `save` replaces it) or "corrupt" (what failed the checks is not used and
        `problems` says why; `save` replaces it). Raises NotACacheError (a ValueError)
        for a file that is not a cache.
        """
        path = pathlib.Path(path)
        self.problems = []
        if not path.exists():
            return "missing"
        stored = _read_cache_file(path)
        if stored["format"] != FORMAT:
            return "stale"
        if "corrupt" in stored:
            self.problems.append(stored["corrupt"])
            return "corrupt"
        if stored["key"] != self.key:
            return "stale"
        problem = _structure_problem(stored, self.config, path)
        if problem:
            self.problems.append(problem)
            return "corrupt"
        offsets = np.concatenate([[0], np.cumsum(stored["counts"])])
        for i, digest in enumerate(stored["digests"]):
            digest = str(digest)
            rows = slice(offsets[i], offsets[i + 1])
            entry = Entry(stored["desc3d"][rows], stored["knn_idx"][rows])
            problem = _entry_problem(digest, entry, str(stored["entry_sha256"][i]))
            if problem:
                self.problems.append(f"{path}: entry {i} ({digest[:12]}...) {problem}")
                continue
            self.entries[digest] = entry
            self.loaded.add(digest)
        return "corrupt" if self.problems else "loaded"

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Writes the entries used since loading (atomically; replaces a stale cache,
        never a file that is not one)."""
        path = pathlib.Path(path)
        if path.exists():
            _read_cache_file(path)      # raises for a file that is not a cache
        digests = sorted(d for d in self.used if d in self.entries)
        entries = [self.entries[d] for d in digests]
        sums = [entry_digest(d, e) for d, e in zip(digests, entries)]
        dim, k = self.config.feature_dim, self.config.num_neighbors
        arrays = {
            "format": np.array(FORMAT),
            "key": np.array(json.dumps(self.key, sort_keys=True)),
            "digests": np.array(digests, dtype="<U40"),
            "counts": np.array([len(e.desc3d) for e in entries], np.int64),
            "entry_sha256": np.array(sums, dtype="<U64"),
            "entries_sha256": np.array(entries_digest(digests, sums)),
            "desc3d": (np.concatenate([e.desc3d for e in entries]) if entries
                       else np.zeros((0, dim), np.float32)),
            "knn_idx": (np.concatenate([e.knn_idx for e in entries]) if entries
                        else np.zeros((0, k), np.int32)),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
        try:
            with os.fdopen(handle, "wb") as stream:
                np.savez(stream, **arrays)
            os.replace(staging, path)
        finally:
            if os.path.exists(staging):
                os.remove(staging)
        return path


def open_in_folder(folder: str | pathlib.Path, params: Any, config: ModelConfig,
                   batch_size: int = DEFAULT_BATCH_SIZE) -> tuple[DatabaseCache, pathlib.Path, str]:
    """The cache of (params, config) in `folder`: (cache, its file, a one-line status
    saying whether it was loaded, absent or stale and rebuilt)."""
    cache = DatabaseCache(params, config, batch_size)
    path = cache_file(folder, cache.key)
    status = cache.load(path)
    message = {
        "loaded": f"database cache {path}: {len(cache.entries)} images loaded",
        "missing": f"database cache {path}: none yet, built as images are matched",
        "stale": f"database cache {path}: stale (made with other parameters, precision, "
                 "code or format), rebuilt",
        "corrupt": f"database cache {path}: corrupt, {len(cache.entries)} images loaded, "
                   f"the rest rebuilt ({cache.problems[0] if cache.problems else ''}"
                   f"{f'; {len(cache.problems) - 1} more' if len(cache.problems) > 1 else ''})",
    }[status]
    return cache, path, message


_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error)


def _read_cache_file(path: pathlib.Path) -> dict:
    """The arrays of a cache file (any version; `key` parsed for this one), or for one
    of this version whose arrays cannot be read, {"format", "corrupt": why}.
    NotACacheError for a file that is not a database cache, or too damaged to tell."""
    not_a_cache = (f"{path}: not a database cache (or a damaged one); move it away or "
                   "choose another cache folder")
    try:
        stored = np.load(path, allow_pickle=False)
    except _READ_ERRORS as error:       # JSONDecodeError, BadZipFile (truncated) included
        raise NotACacheError(f"{not_a_cache} ({type(error).__name__}: {error})") from error
    if not hasattr(stored, "files"):
        raise NotACacheError(not_a_cache)
    with stored:
        try:
            found = str(stored["format"]) if "format" in stored.files else ""
        except _READ_ERRORS as error:
            raise NotACacheError(f"{not_a_cache} (format: {type(error).__name__}: "
                                 f"{error})") from error
        if not found.startswith(FORMAT_FAMILY):
            raise NotACacheError(not_a_cache)
        if found != FORMAT:
            return {"format": found}
        missing = [name for name in _ARRAYS if name not in stored.files]
        if missing:
            return {"format": found, "corrupt": f"{path}: no array(s) {missing}"}
        try:
            arrays = {}
            for name in _ARRAYS:
                arrays[name] = stored[name]
            name = "key"
            arrays["key"] = json.loads(str(arrays["key"]))
        except _READ_ERRORS as error:
            return {"format": found, "corrupt": f"{path}: array {name!r} is unreadable "
                                                f"({type(error).__name__}: {error})"}
    return arrays


def _structure_problem(stored: dict, config: ModelConfig, path: pathlib.Path) -> Optional[str]:
    """What breaks the file's structure (dtypes, shapes, counts that agree), or None."""
    digests, counts, sums = stored["digests"], stored["counts"], stored["entry_sha256"]
    desc3d, knn_idx = stored["desc3d"], stored["knn_idx"]
    dim, k = config.feature_dim, config.num_neighbors
    expected = {"digests": (digests, "U", 1), "counts": (counts, "i", 1),
                "entry_sha256": (sums, "U", 1),
                "entries_sha256": (stored["entries_sha256"], "U", 0),
                "desc3d": (desc3d, "f", 2), "knn_idx": (knn_idx, "i", 2)}
    for name, (array, kind, ndim) in expected.items():
        if array.dtype.kind != kind or array.ndim != ndim:
            return f"{path}: array {name!r} is {array.dtype} {array.shape}, expected kind " \
                   f"{kind!r} with {ndim} dimension(s)"
    if desc3d.dtype != np.float32 or desc3d.shape[1] != dim:
        return (f"{path}: array 'desc3d' is {desc3d.dtype} {desc3d.shape}, expected float32 "
                f"(n, {dim})")
    if knn_idx.dtype != np.int32 or knn_idx.shape[1] != k:
        return (f"{path}: array 'knn_idx' is {knn_idx.dtype} {knn_idx.shape}, expected int32 "
                f"(n, {k})")
    if not len(digests) == len(counts) == len(sums):
        return (f"{path}: arrays 'digests', 'counts', 'entry_sha256' have {len(digests)}, "
                f"{len(counts)}, {len(sums)} rows")
    if len(counts) and counts.min() < 1:
        return f"{path}: array 'counts' row {int(np.argmin(counts))} is {int(counts.min())} (< 1)"
    total = int(counts.sum())
    if not total == len(desc3d) == len(knn_idx):
        return (f"{path}: array 'counts' adds up to {total} rows; 'desc3d' has "
                f"{len(desc3d)}, 'knn_idx' {len(knn_idx)}")
    names = [str(d) for d in digests]
    bad = [d for d in names if not _INPUT_DIGEST.fullmatch(d)]
    if bad or len(set(names)) != len(names):
        return f"{path}: array 'digests' holds malformed or repeated keys, e.g. " \
               f"{(bad or names)[:1]}"
    if str(stored["entries_sha256"]) != entries_digest(names, [str(x) for x in sums]):
        return f"{path}: array 'entries_sha256' does not match the list of entries"
    return None


def _entry_problem(digest: str, entry: Entry, expected_sha256: str) -> Optional[str]:
    """Why one stored entry cannot be used, or None."""
    if entry_digest(digest, entry) != expected_sha256:
        return "does not match its sha256 (changed or damaged after it was written)"
    finite = np.isfinite(entry.desc3d).all(axis=1)
    if not finite.all():
        return f"desc3d row {int(np.argmin(finite))} is not finite"
    if not entry.desc3d.any():
        return "desc3d is all zeros"
    n = len(entry.knn_idx)
    outside = (entry.knn_idx < -1) | (entry.knn_idx >= n)
    if outside.any():
        row = int(np.flatnonzero(outside.any(axis=1))[0])
        return (f"knn_idx row {row} holds {entry.knn_idx[row][outside[row]][:3].tolist()}, "
                f"outside -1..{n - 1}")
    return None
