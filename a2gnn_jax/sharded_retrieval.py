"""Exhaustive retrieval with the map's database side spread over the JAX devices.

Without `--pairs` or `--prior-poses`, `localize.retrieve` matches a query against every
database image and keeps the `topk` with the most accepted matches. `ShardedDatabase`
does the ranking half of that on a 1-D mesh of devices (`device_mesh`, axis "images"):

- the database cache's entries of every database image (`database_cache`:
  `encode_database`'s desc3d and kNN graph), with the images' 3D inputs, padded per
  padding bucket into arrays whose leading axis (the images) is sharded over the
  devices (`NamedSharding(mesh, P("images"))`): each device keeps 1/n of the map;
- per query, one compiled program per bucket (`jax.shard_map`): every device matches the
  query (replicated) against its own images, `images_per_step` at a time in a
  `lax.map` (the network of `localize.Matcher`: `evaluation.match_with_rolls` under the
  recipe's threshold, rolls and pruning), and reduces each image's accepted cells to
  their count on the device; only the (D,) counts come back.

`retrieve` then ranks as `localize.retrieve` does (most accepted matches first, ties by
name, the query's own map image never among them) and matches the kept images again
with the one-device `localize.Matcher` for the scores the solve path merges (topk
images: a small share of a large map's work). On one device the counts are those of
`localize.retrieve` up to float round-off of the padding (an image is padded to its own
bucket here, to its batch's largest there); on n devices they are the one-device
counts exactly, the same per-device program on fewer images
(`tests/test_bench_maps.py`).

`ShardedCoarseIndex` spreads the coarse first stage the same way (`inference.coarse`:
one colour embedding per image, sharded on the images axis; the (D,) scores come back).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from a2gnn_jax import localize
from a2gnn_jax.data.batching import bucket_size
from a2gnn_jax.evaluation.matchers import match_with_rolls
from a2gnn_jax.inference import coarse
from a2gnn_jax.inference import database_cache as database_cache_lib
from a2gnn_jax.map.database import DatabaseImage
from a2gnn_jax.network import model as model_lib

DEVICE_AXIS = "images"
DEFAULT_IMAGES_PER_STEP = 8


def device_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 1-D mesh (axis `DEVICE_AXIS`) of `devices` (default: every device JAX has)."""
    return Mesh(np.asarray(list(devices or jax.devices())), (DEVICE_AXIS,))


@dataclasses.dataclass
class _Bucket:
    """The database images of one padding bucket, on the devices.

    Attributes:
      rows: (G,) their indices in the database (the arrays' first G images; the rest
        are fillers with no valid point).
      keys3d: pts3d (Gp, N, 2), mask3d (Gp, N), [color3d (Gp, N, 3)], sharded on axis 0.
      state: the cache's desc3d (Gp, N, D), knn_idx, knn_valid (Gp, N, k), sharded alike.
    """

    rows: np.ndarray
    keys3d: dict
    state: dict


class ShardedDatabase:
    """A map's database images on the devices of `mesh`, ranked for a query in one
    program per padding bucket (module doc).

    Args:
      matcher: the `localize.Matcher` whose network and recipe score the images (its
        database cache is used and completed; one is made in memory without).
      database: the map's database images (`LocalizationMap.database`).
      mesh: a 1-D mesh with axis `DEVICE_AXIS` (`device_mesh`).
      images_per_step: images each device matches per step (the padded share of a
        device is a multiple of it).
    """

    def __init__(self, matcher: localize.Matcher, database: Sequence[DatabaseImage],
                 mesh: Mesh, images_per_step: int = DEFAULT_IMAGES_PER_STEP):
        if images_per_step < 1:
            raise ValueError(f"ShardedDatabase: images_per_step={images_per_step} must be >= 1")
        if tuple(mesh.axis_names) != (DEVICE_AXIS,):
            raise ValueError(f"ShardedDatabase: the mesh's axes are {mesh.axis_names}, "
                             f"expected ({DEVICE_AXIS!r},)")
        network = matcher.network
        self.config = network.config
        self.params = network.params
        self.mesh = mesh
        self.database = list(database)
        self.images_per_step = images_per_step
        self.buckets = matcher.buckets
        cache = network.database_cache or database_cache_lib.DatabaseCache(
            network.params, network.config, matcher.batch_size, matcher.buckets)
        cache.ensure((image.pts3d, image.color3d) for image in self.database)
        self._sharded = NamedSharding(mesh, PartitionSpec(DEVICE_AXIS))
        self._replicated = NamedSharding(mesh, PartitionSpec())
        self._groups = [self._place(cache, size, rows)
                        for size, rows in self._rows_by_bucket().items()]
        self._params = jax.device_put(self.params, self._replicated)
        self._counts = self._compile_counts(network)

    @property
    def num_devices(self) -> int:
        return self.mesh.devices.size

    def bytes_per_device(self) -> dict[str, int]:
        """Bytes of the database side each device holds (device -> bytes), padding and
        filler images included."""
        held: dict[str, int] = {}
        for group in self._groups:
            for array in jax.tree.leaves((group.keys3d, group.state)):
                for shard in array.addressable_shards:
                    held[str(shard.device)] = held.get(str(shard.device), 0) + shard.data.nbytes
        return held

    def _rows_by_bucket(self) -> dict[int, np.ndarray]:
        rows: dict[int, list[int]] = {}
        for index, image in enumerate(self.database):
            size = bucket_size(len(image.point_ids), self.buckets)
            if size is None:
                raise ValueError(f"ShardedDatabase: {image.name} has {len(image.point_ids)} "
                                 f"3D points, more than the largest bucket {max(self.buckets)}")
            rows.setdefault(size, []).append(index)
        return {size: np.asarray(found) for size, found in sorted(rows.items())}

    def _place(self, cache, size: int, rows: np.ndarray) -> _Bucket:
        """The bucket's padded inputs and cache states, sharded over the devices."""
        share = self.num_devices * self.images_per_step
        padded = -(-len(rows) // share) * share
        keys3d = {"pts3d": np.zeros((padded, size, 2), np.float32),
                  "mask3d": np.zeros((padded, size), bool)}
        if self.config.use_color_encoder:
            keys3d["color3d"] = np.zeros((padded, size, 3), np.float32)
        for slot, row in enumerate(rows):
            image = self.database[row]
            n = len(image.point_ids)
            keys3d["pts3d"][slot, :n] = image.pts3d
            keys3d["mask3d"][slot, :n] = True
            if self.config.use_color_encoder:
                keys3d["color3d"][slot, :n] = image.color3d
        state = cache.states(keys3d)
        return _Bucket(rows=rows, keys3d=jax.device_put(keys3d, self._sharded),
                       state=jax.device_put(state, self._sharded))

    def _compile_counts(self, network):
        module = model_lib.A2GNN(self.config)
        rolls, threshold, prune = network.query_rolls_deg, network.threshold, network.prune_query
        step = self.images_per_step

        def local_counts(params, query, keys3d, state):
            """(L,) accepted matches of the query against this device's L images."""
            local = keys3d["pts3d"].shape[0]
            grouped = jax.tree.map(lambda x: x.reshape((local // step, step) + x.shape[1:]),
                                   (keys3d, state))

            def one_step(group):
                keys, images_state = group
                accepted, _ = match_with_rolls(module, params, {**query, **keys},
                                               images_state, rolls, threshold, prune)
                valid = keys["mask3d"][:, :, None] & query["mask2d"][:, None, :]
                return jnp.sum(accepted & valid, axis=(1, 2), dtype=jnp.int32)

            return jax.lax.map(one_step, grouped).reshape(local)

        spec = PartitionSpec(DEVICE_AXIS)
        return jax.jit(jax.shard_map(local_counts, mesh=self.mesh,
                                     in_specs=(PartitionSpec(), PartitionSpec(), spec, spec),
                                     out_specs=spec, check_vma=False))

    def query_inputs(self, query: localize.QueryImage) -> dict:
        """The query's 2D keys with batch 1, padded to its bucket, replicated."""
        m = query.num_keypoints
        size = bucket_size(m, self.buckets)
        if size is None:
            raise ValueError(f"ShardedDatabase: {m} query keypoints, more than the largest "
                             f"bucket {max(self.buckets)}")
        inputs = {"pts2d": np.zeros((1, size, 2), np.float32),
                  "mask2d": np.zeros((1, size), bool)}
        inputs["pts2d"][0, :m] = query.pts2d
        inputs["mask2d"][0, :m] = True
        if self.config.use_color_encoder:
            inputs["color2d"] = np.zeros((1, size, 3), np.float32)
            inputs["color2d"][0, :m] = query.color2d
        return jax.device_put(inputs, self._replicated)

    def counts(self, query: localize.QueryImage) -> np.ndarray:
        """(D,) int the accepted matches of the query against each database image."""
        inputs = self.query_inputs(query)
        counts = np.zeros(len(self.database), np.int64)
        for group in self._groups:
            found = np.asarray(self._counts(self._params, inputs, group.keys3d, group.state))
            counts[group.rows] = found[:len(group.rows)]
        return counts


def retrieve(query: localize.QueryImage, sharded: ShardedDatabase, topk: int,
             matcher: localize.Matcher) -> tuple[list[DatabaseImage], list[np.ndarray]]:
    """`localize.retrieve` without pairs or prior poses, ranked on the devices: the
    `topk` database images with the most accepted matches (ties by name; never the
    query's own map image) and their scores from `matcher` ((n_i, M), > 0 where
    accepted)."""
    counts = sharded.counts(query)
    candidates = [index for index, image in enumerate(sharded.database)
                  if query.map_name is None or image.name != query.map_name]
    if not candidates:
        raise localize.QueryFailure("the map has no usable database image")
    order = sorted(candidates, key=lambda i: (-counts[i], sharded.database[i].name))
    kept = [sharded.database[i] for i in order[:topk]]
    return kept, matcher(query, kept)


class ShardedCoarseIndex:
    """The coarse first stage's index (`inference.coarse.CoarseIndex`) spread over a
    1-D mesh: the (D, E) embeddings padded to a multiple of the devices and sharded on
    the images axis, each device scoring its own images in one compiled matrix product;
    only the (D,) scores come back. `shortlist` ranks them as `CoarseIndex.shortlist`
    does (the same images: the scores are the same products). It stands in for the
    `CoarseIndex` of `localize.retrieve` (`names`, `shortlist`)."""

    def __init__(self, index: coarse.CoarseIndex, mesh: Mesh):
        self.index = index
        self.mesh = mesh
        self.num_devices = mesh.devices.size
        count = len(index.names)
        padded = -(-max(count, 1) // self.num_devices) * self.num_devices
        embeddings = np.zeros((padded, coarse.EMBEDDING_SIZE), np.float32)
        embeddings[:count] = index.embeddings
        self.embeddings = jax.device_put(embeddings,
                                         NamedSharding(mesh, PartitionSpec(DEVICE_AXIS)))
        self._replicated = NamedSharding(mesh, PartitionSpec())
        self._scores = jax.jit(lambda table, query: table @ query,
                               out_shardings=NamedSharding(mesh, PartitionSpec(DEVICE_AXIS)))

    @property
    def names(self) -> tuple[str, ...]:
        return self.index.names

    @property
    def nbytes(self) -> int:
        return self.index.nbytes

    def bytes_per_device(self) -> dict[str, int]:
        return {str(shard.device): int(shard.data.nbytes)
                for shard in self.embeddings.addressable_shards}

    def scores(self, query_embedding: np.ndarray) -> np.ndarray:
        """(D,) float32 scores of every database image."""
        query = jax.device_put(np.asarray(query_embedding, np.float32), self._replicated)
        return np.asarray(self._scores(self.embeddings, query))[:len(self.index.names)]

    def shortlist(self, query_embedding: np.ndarray, k: int,
                  exclude: Optional[Sequence[str]] = None) -> list[int]:
        return coarse.rank_scores(self.scores(query_embedding), self.index.names, k, exclude)
