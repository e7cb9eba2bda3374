"""The A2-GNN / GoMatch matcher as one flax.linen module over padded batches.

`A2GNN(config)(batch)` runs: bearing-vector (+ colour) encoders -> self / cross
attention stack -> L2 normalisation -> Sinkhorn OT with dustbins -> mutual
assignment -> outlier classifier on the selected pairs. The batch layout and the
output keys are the shared interface (see `A2GNN.__call__`); `check_batch` validates a
batch on the host before it is traced.

Deliberate difference to the reference: with batch > 1 the reference tiles every
sample cyclically to the longest one before its encoders, which changes their
instance-norm statistics; here the statistics are taken over each sample's valid
points, which equals the reference at batch 1 for every sample.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from a2gnn_jax.network import graph as graph_lib
from a2gnn_jax.network import layers
from a2gnn_jax.network import matching
from a2gnn_jax.network import sinkhorn
from a2gnn_jax.config import ModelConfig

# The reference builds k = min(k, n - 1) graphs and is only defined from here on.
MIN_POINTS_PER_SIDE = 10
# Euclidean distances between L2-normalised descriptors lie in [0, 2].
UNIT_DESCRIPTOR_DISTANCE_RANGE = 2.0


class A2GNN(nn.Module):
    """The matcher. All shape and count choices come from `config` (static).

    `__call__` composes four stages that are also methods, so they can be run (and
    timed) on their own with `model.apply(variables, ..., method="encode")`:
    `encode` -> `attend` -> `transport` -> `reject`. Each returns a dict of named
    arrays, the stage's result plus its intermediates (unused ones cost nothing
    under jit).
    """
    config: ModelConfig

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.compute_dtype)
        # The bearing-vector encoder is shared by both sides, as is the colour one.
        self.kp_encoder = layers.PointResNet(cfg.feature_dim, cfg.encoder_blocks, dtype)
        if cfg.use_color_encoder:
            self.color_encoder = layers.PointResNet(cfg.feature_dim, cfg.encoder_blocks, dtype)
        self.attention_layers = [
            layers.SelfLayer(cfg, name=f"layer_{index}") if kind == "self"
            else layers.CrossLayer(cfg.num_heads, dtype, name=f"layer_{index}")
            for index, kind in enumerate(cfg.layers)]
        self.bin_score = self.param("bin_score", nn.initializers.constant(cfg.bin_score_init), ())
        self.classifier = layers.OutlierClassifier(cfg)

    def __call__(self, batch: Mapping[str, Any], iters: int | None = None,
                 return_intermediates: bool = False,
                 query_state: Mapping[str, jax.Array] | None = None,
                 database_state: Mapping[str, jax.Array] | None = None) -> dict[str, jax.Array]:
        """Matches every sample of a padded batch.

        Args:
          batch: `pts2d` (B, M, 2), `mask2d` (B, M), `pts3d` (B, N, 2), `mask3d` (B, N),
            and with the colour encoder `color2d` (B, M, 3), `color3d` (B, N, 3).
            Shared-query layout (one query against B database images, top-k
            retrieval): the 2D keys with batch 1, (1, M, ...). The query's encoders,
            kNN graph and the self layers before the first cross layer then run
            once, and their result is broadcast to the B samples there; the outputs
            equal those of the query repeated B times.
          iters: Sinkhorn iterations (static); default `config.sinkhorn_iters`.
          return_intermediates: also return every stage (see below).
          query_state: in the shared-query layout, the output of `encode_query` on
            this batch's 2D keys; the query's part is then not recomputed (what
            `match_shared_query` uses to run database samples in steps).
          database_state: the output of `encode_database` on this batch's 3D keys
            (computed once per database image and cached, `database_cache`); the
            database side's part is then not recomputed.
        Returns:
          `scores`, `log_scores`, `mutual_mask`, `match_probs` (B, N+1, M+1);
          `desc2d` (B, M, D), `desc3d` (B, N, D) final normalised descriptors;
          `pair_i3d`, `pair_i2d` (B, S) int32, `pair_valid` (B, S) bool,
          `pair_logits`, `pair_probs` (B, S) with S = N + M. With intermediates also
          `desc{2d,3d}_{kp,color,enc,att<l>}`, `self<l>_x1_{2d,3d}`, `self<l>_x2_{2d,3d}`
          (max-pool branch), `knn_idx2d` (B, M, k), `knn_idx3d` (B, N, k) (-1 at
          invalid slots), `ot_cost`, `u`, `v`, `pair_inputs` (in the shared-query
          layout the 2D ones before the first cross layer have batch 1; with a
          query / database state, that side's ones before the first cross layer are
          absent).
        """
        encoded = self.encode(batch, with_query=query_state is None,
                              with_database=database_state is None)
        attended = self.attend(batch, encoded.get("desc2d_enc"), encoded.get("desc3d_enc"),
                               query_state, database_state)
        desc2d, desc3d = attended["desc2d"], attended["desc3d"]
        transported = self.transport(batch, desc2d, desc3d, iters)
        rejected = self.reject(batch, desc2d, desc3d, transported["scores"])
        outputs = {"scores": transported["scores"], "log_scores": transported["log_scores"],
                   "desc2d": desc2d, "desc3d": desc3d}
        outputs.update({key: rejected[key] for key in OUTPUT_KEYS_OF_REJECT})
        if return_intermediates:
            for stage in (encoded, attended, transported, rejected):
                outputs.update(stage)
        return outputs

    def encode(self, batch: Mapping[str, Any], with_query: bool = True,
               with_database: bool = True) -> dict[str, jax.Array]:
        """Per-point encoders. Returns `desc{2d,3d}_enc` (B, M|N, D), plus `desc*_kp`
        and (with the colour encoder) `desc*_color`, whose sum they are. Without
        `with_query` (`with_database`) the 2D (3D) side is skipped: it is in a
        `query_state` (`database_state`)."""
        pts2d, pts3d, mask2d, mask3d = _points_and_masks(batch)
        out = {}
        for side, pts, mask, wanted in (("2d", pts2d, mask2d, with_query),
                                        ("3d", pts3d, mask3d, with_database)):
            if not wanted:
                continue
            desc = out[f"desc{side}_kp"] = self.kp_encoder(pts, mask)
            if self.config.use_color_encoder:
                color = jnp.asarray(batch[f"color{side}"], jnp.float32)
                out[f"desc{side}_color"] = self.color_encoder(color, mask)
                desc = desc + out[f"desc{side}_color"]
            out[f"desc{side}_enc"] = desc
        return out

    def encode_query(self, batch: Mapping[str, Any]) -> dict[str, jax.Array]:
        """The query's part of the shared-query layout: the 2D encoders and the 2D half
        of the self layers before the first cross layer, which depend on the query
        alone. Returns `desc2d` (1, M, D) and its kNN graph `knn_idx`, `knn_valid`
        (1, M, k); feed it to `__call__` / `attend` as `query_state`."""
        return self._side_until_first_cross(batch, "2d")

    def encode_database(self, batch: Mapping[str, Any]) -> dict[str, jax.Array]:
        """The database images' part, the mirror of `encode_query`: the 3D encoders,
        the 3D kNN graph and the 3D half of the self layers before the first cross
        layer, which depend on the 3D keys alone (so once per database image, however
        many queries it serves). Returns `desc3d` (B, N, D) (0 at padded points),
        `knn_idx`, `knn_valid` (B, N, k) (`graph.knn_graph`'s); feed it to `__call__`
        / `attend` as `database_state`."""
        return self._side_until_first_cross(batch, "3d")

    def _side_until_first_cross(self, batch: Mapping[str, Any], side: str) -> dict[str, jax.Array]:
        cfg = self.config
        pts = jnp.asarray(batch[f"pts{side}"], jnp.float32)
        mask = jnp.asarray(batch[f"mask{side}"], bool)
        desc = self.kp_encoder(pts, mask)
        if cfg.use_color_encoder:
            desc = desc + self.color_encoder(jnp.asarray(batch[f"color{side}"], jnp.float32), mask)
        graph = graph_lib.knn_graph(pts, mask, cfg.num_neighbors)
        for index in range(_first_cross_layer(cfg)):
            desc, _ = self.attention_layers[index](desc, pts, mask, graph)
        return {f"desc{side}": desc, "knn_idx": graph.idx, "knn_valid": graph.valid}

    def attend(self, batch: Mapping[str, Any], desc2d: jax.Array | None,
               desc3d: jax.Array | None,
               query_state: Mapping[str, jax.Array] | None = None,
               database_state: Mapping[str, jax.Array] | None = None) -> dict[str, jax.Array]:
        """The self / cross stack from the encoded descriptors. Returns the L2-normalised
        `desc2d` (B, M, D), `desc3d` (B, N, D), plus `knn_idx*`, `desc*_att<l>`, `self<l>_*`.
        With a `query_state` (see `encode_query`) `desc2d` is unused and the 2D side
        starts at the first cross layer; likewise `desc3d` with a `database_state`
        (`encode_database`)."""
        cfg = self.config
        pts2d, pts3d, mask2d, mask3d = _points_and_masks(batch)
        if query_state is None and desc2d.shape[0] != pts2d.shape[0]:   # per-sample 2D descriptors
            pts2d, _, mask2d, _ = _points_and_masks(batch, desc2d.shape[0])
        # The graphs depend only on the coordinates: built once per side.
        # In the shared-query layout the 2D side has batch 1 until the first cross layer.
        query_done = 0
        if query_state is None:
            graph2d = graph_lib.knn_graph(pts2d, mask2d, cfg.num_neighbors)
        else:
            desc2d = query_state["desc2d"]
            graph2d = graph_lib.KnnGraph(idx=query_state["knn_idx"], valid=query_state["knn_valid"])
            query_done = _first_cross_layer(cfg)
        database_done = 0
        if database_state is None:
            graph3d = graph_lib.knn_graph(pts3d, mask3d, cfg.num_neighbors)
        else:
            desc3d = database_state["desc3d"]
            graph3d = graph_lib.KnnGraph(idx=database_state["knn_idx"],
                                         valid=database_state["knn_valid"])
            database_done = _first_cross_layer(cfg)
        out = {"knn_idx2d": graph_lib.knn_indices_for_output(graph2d),
               "knn_idx3d": graph_lib.knn_indices_for_output(graph3d)}
        for index, (kind, layer) in enumerate(zip(cfg.layers, self.attention_layers)):
            if kind == "self":
                if index >= query_done:
                    desc2d, aux2d = layer(desc2d, pts2d, mask2d, graph2d)
                    out.update({f"self{index}_{key}_2d": value for key, value in aux2d.items()})
                if index >= database_done:
                    desc3d, aux3d = layer(desc3d, pts3d, mask3d, graph3d)
                    out.update({f"self{index}_{key}_3d": value for key, value in aux3d.items()})
            else:
                if desc2d.shape[0] != desc3d.shape[0]:
                    samples = desc3d.shape[0]
                    desc2d, pts2d, mask2d, graph2d = jax.tree.map(
                        lambda x: jnp.broadcast_to(x, (samples,) + x.shape[1:]),
                        (desc2d, pts2d, mask2d, graph2d))
                # 2D first; the 3D side then attends to the updated 2D descriptors.
                desc2d = desc2d + layer(desc2d, mask2d, desc3d, mask3d)
                desc3d = desc3d + layer(desc3d, mask3d, desc2d, mask2d)
            if index >= query_done:
                out[f"desc2d_att{index}"] = desc2d
            if index >= database_done:
                out[f"desc3d_att{index}"] = desc3d
        if desc2d.shape[0] != desc3d.shape[0]:
            raise ValueError("A2GNN: the shared-query layout needs a cross layer")
        out["desc2d"] = layers.l2_normalize(desc2d, mask2d)
        out["desc3d"] = layers.l2_normalize(desc3d, mask3d)
        return out

    def transport(self, batch: Mapping[str, Any], desc2d: jax.Array, desc3d: jax.Array,
                  iters: int | None = None) -> dict[str, jax.Array]:
        """Sinkhorn OT with dustbins on the normalised descriptors. Returns `scores`,
        `log_scores`, `ot_cost` (B, N+1, M+1) and the potentials `u` (B, N+1), `v` (B, M+1)."""
        cfg = self.config
        _, _, mask2d, mask3d = _points_and_masks(batch, desc3d.shape[0])
        iters = cfg.sinkhorn_iters if iters is None else iters
        cost = sinkhorn.cost_with_dustbins(desc3d, desc2d, self.bin_score, mask3d, mask2d)
        plan = sinkhorn.sinkhorn(cost, mask3d, mask2d, iters, cfg.sinkhorn_eps,
                                 inner_cost_range=UNIT_DESCRIPTOR_DISTANCE_RANGE)
        return {"scores": plan.scores, "log_scores": plan.log_scores, "ot_cost": cost,
                "u": plan.u, "v": plan.v}

    def reject(self, batch: Mapping[str, Any], desc2d: jax.Array, desc3d: jax.Array,
               scores: jax.Array) -> dict[str, jax.Array]:
        """Mutual assignment on `scores` (no gradient through its argmax) and the outlier
        classifier on the selected pairs. Returns `match_probs`, `mutual_mask`
        (B, N+1, M+1), `pair_*` (B, S) and `pair_inputs` (B, S, C)."""
        cfg = self.config
        pts2d, pts3d, mask2d, mask3d = _points_and_masks(batch, desc3d.shape[0])
        assignment = matching.mutual_assignment(jax.lax.stop_gradient(scores), mask3d,
                                                mask2d, cfg.mutual_fallback_max)
        if cfg.classifier_input == "bearing_vectors":
            side2d, side3d = pts2d, pts3d
        else:
            side2d, side3d = desc2d, desc3d
        pair_inputs = jnp.concatenate([_take_points(side2d, assignment.pair_i2d),
                                       _take_points(side3d, assignment.pair_i3d)], axis=-1)
        pair_inputs = jnp.where(assignment.pair_valid[..., None], pair_inputs, 0.0)
        pair_logits = self.classifier(pair_inputs, assignment.pair_valid)
        pair_probs = jnp.where(assignment.pair_valid, jax.nn.sigmoid(pair_logits), 0.0)
        return {
            "pair_inputs": pair_inputs,
            "pair_i3d": assignment.pair_i3d,
            "pair_i2d": assignment.pair_i2d,
            "pair_valid": assignment.pair_valid,
            "pair_logits": pair_logits,
            "pair_probs": pair_probs,
            "match_probs": matching.scatter_pair_values(pair_probs, assignment, pts3d.shape[1],
                                                        pts2d.shape[1]),
            "mutual_mask": assignment.mutual_mask,
        }


def _first_cross_layer(config: ModelConfig) -> int:
    """Index of the first cross layer: the layers before it see one side only."""
    if "cross" not in config.layers:
        raise ValueError("A2GNN: the shared-query layout needs a cross layer")
    return list(config.layers).index("cross")


def _real_samples(sample_valid: jax.Array | None, samples: int) -> jax.Array:
    """(samples,) bool: `sample_valid`, or all true, opaque to XLA either way: a
    predicate known at compile time would fold the steps' `lax.cond` away, and with it
    their lower cost (`match_each_sample`)."""
    valid = (jnp.ones((samples,), bool) if sample_valid is None
             else jnp.asarray(sample_valid, bool).reshape((samples,)))
    return jax.lax.optimization_barrier(valid)


def _unless_filler(real: jax.Array, compute: Callable[[Any], Any]) -> Any:
    """`compute(None)` when `real`, else zeros of its shapes (`lax.cond`: not run)."""
    shapes = jax.eval_shape(compute, None)
    return jax.lax.cond(real, compute,
                        lambda _: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
                        None)


def match_shared_query(module: A2GNN, variables: Mapping[str, Any], batch: Mapping[str, Any],
                       samples_per_step: int = 1, iters: int | None = None,
                       database_state: Mapping[str, jax.Array] | None = None,
                       sample_valid: jax.Array | None = None) -> dict[str, jax.Array]:
    """One query against B database images, the database images `samples_per_step` at
    a time.

    Equals `module.apply(variables, batch)` in the shared-query layout (2D keys with
    batch 1, 3D keys with batch B), without intermediates. The query's part
    (`encode_query`) runs once; the rest runs in a `lax.map` over groups of
    database images, so a step's working set (OT plan, attention scores) stays as
    small as at batch 1: on a CPU a batch of k 1024-point samples costs more than k
    times one sample once it falls out of cache.

    Args:
      batch: `pts2d` (1, M, 2), `mask2d` (1, M), [`color2d` (1, M, 3)], `pts3d`
        (B, N, 2), `mask3d` (B, N), [`color3d` (B, N, 3)]; other keys are ignored.
      samples_per_step: database images per step; must divide B.
      database_state: `encode_database` of the 3D keys (B, ...), e.g. from the
        database cache; the database images' part is then not recomputed.
      sample_valid: (B,) bool, False for a filler sample (a batch padded to its
        compiled size), or None (all real): a step whose samples are all fillers is
        skipped (each step is a `lax.cond`), its outputs zeros, so a chunk of k < B
        images costs k steps, not B.
    Returns:
      The outputs of `A2GNN.__call__`, each with leading axis B (zeros for the skipped
      fillers).
    """
    keys = required_keys(module.config)
    query = {key: batch[key] for key in keys if key.endswith("2d")}
    database = {key: jnp.asarray(batch[key]) for key in keys if key.endswith("3d")}
    if query["pts2d"].shape[0] != 1:
        raise ValueError(f"match_shared_query: pts2d must have batch 1 (one query), "
                         f"got {query['pts2d'].shape}")
    samples = database["pts3d"].shape[0]
    if samples_per_step < 1 or samples % samples_per_step:
        raise ValueError(f"match_shared_query: samples_per_step={samples_per_step} must be "
                         f">= 1 and divide the {samples} database samples")
    query_state = module.apply(variables, query, method="encode_query")
    steps = samples // samples_per_step
    grouped = jax.tree.map(lambda x: x.reshape((steps, samples_per_step) + x.shape[1:]),
                           (database, database_state, _real_samples(sample_valid, samples)))

    def one_step(group):
        keys3d, state, step_valid = group
        return _unless_filler(jnp.any(step_valid), lambda _: module.apply(
            variables, {**query, **keys3d}, iters, query_state=query_state,
            database_state=state))

    outputs = jax.lax.map(one_step, grouped)
    return jax.tree.map(lambda x: x.reshape((samples,) + x.shape[2:]), outputs)


def match_each_sample(module: A2GNN, variables: Mapping[str, Any], batch: Mapping[str, Any],
                      database_state: Mapping[str, jax.Array] | None = None,
                      sample_valid: jax.Array | None = None) -> dict[str, jax.Array]:
    """B independent samples (each its own query and database image), one at a time.

    Equals `module.apply(variables, batch)` sample by sample (batch 1 each), without
    intermediates: a `lax.map` over the samples, each step under a `lax.cond` that skips a
    filler (`sample_valid` False: zeros). On a 2-core CPU the step costs less inside the
    `lax.cond` than the same batch-1 program does alone: 8 samples take 0.68x the batch's
    time at 512 points, 0.81x at 1024 (docs/benchmarks.md, "One sample at a time").

    Args:
      batch: the model's keys with leading axis B (`required_keys`); others ignored.
      database_state: `encode_database` of the 3D keys (B, ...), or None.
      sample_valid: (B,) bool, or None (every sample real).
    Returns:
      The outputs of `A2GNN.__call__`, each with leading axis B.
    """
    inputs = {key: jnp.asarray(batch[key]) for key in required_keys(module.config)}
    samples = inputs["pts2d"].shape[0]
    one_each = jax.tree.map(lambda x: x[:, None], (inputs, database_state))

    def one_step(step):
        (sample, state), real = step
        return _unless_filler(real, lambda _: module.apply(variables, sample,
                                                           database_state=state))

    outputs = jax.lax.map(one_step, (one_each, _real_samples(sample_valid, samples)))
    return jax.tree.map(lambda x: x.reshape((samples,) + x.shape[2:]), outputs)


def apply_matcher(module: A2GNN, variables: Mapping[str, Any], batch: Mapping[str, Any],
                  database_state: Mapping[str, jax.Array] | None = None
                  ) -> dict[str, jax.Array]:
    """The evaluation's forward pass: `match_shared_query` one database image per step
    for a shared-query batch (2D batch 1, 3D batch > 1), else `match_each_sample`; the
    fillers (`sample_valid` False, when the batch has that key) skipped either way. Same
    outputs as `module.apply` on each sample alone (zeros for skipped fillers); the
    choice depends on shapes only (static under jit). `database_state`: see
    `A2GNN.__call__`."""
    if np.shape(batch["pts2d"])[0] == 1 and np.shape(batch["pts3d"])[0] > 1:
        return match_shared_query(module, variables, batch, samples_per_step=1,
                                  database_state=database_state,
                                  sample_valid=batch.get("sample_valid"))
    return match_each_sample(module, variables, batch, database_state,
                             batch.get("sample_valid"))


# What `reject` contributes to the outputs without intermediates.
OUTPUT_KEYS_OF_REJECT = ("pair_i3d", "pair_i2d", "pair_valid", "pair_logits", "pair_probs",
                         "match_probs", "mutual_mask")


def _points_and_masks(batch: Mapping[str, Any], samples: int | None = None):
    """(pts2d (B, M, 2) float32, pts3d (B, N, 2) float32, mask2d (B, M), mask3d (B, N) bool).

    With `samples`, a shared-query 2D side (batch 1) is broadcast to that many samples.
    """
    pts2d, mask2d = jnp.asarray(batch["pts2d"], jnp.float32), jnp.asarray(batch["mask2d"], bool)
    if samples is not None and pts2d.shape[0] != samples:
        pts2d = jnp.broadcast_to(pts2d, (samples,) + pts2d.shape[1:])
        mask2d = jnp.broadcast_to(mask2d, (samples,) + mask2d.shape[1:])
    return (pts2d, jnp.asarray(batch["pts3d"], jnp.float32), mask2d,
            jnp.asarray(batch["mask3d"], bool))


def _take_points(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x: (B, N, C), idx: (B, S) -> (B, S, C)."""
    return jnp.take_along_axis(x, idx[..., None], axis=1)


def required_keys(config: ModelConfig) -> tuple[str, ...]:
    keys = ("pts2d", "mask2d", "pts3d", "mask3d")
    return keys + (("color2d", "color3d") if config.use_color_encoder else ())


def check_batch(batch: Mapping[str, Any], config: ModelConfig) -> None:
    """Validates a padded batch on the host; raises ValueError naming what is wrong.

    Checks keys, shapes, that masks hold their valid entries first, and that every
    sample (except `sample_valid == False` fillers) has at least 10 valid points on
    each side (the reference is undefined below that).
    """
    missing = [key for key in required_keys(config) if key not in batch]
    if missing:
        raise ValueError(f"batch: missing key(s) {missing}; got {sorted(batch)}")
    arrays = {key: np.asarray(batch[key]) for key in required_keys(config)}
    for side in ("2d", "3d"):
        pts, mask = arrays[f"pts{side}"], arrays[f"mask{side}"]
        if pts.ndim != 3 or pts.shape[-1] != 2:
            raise ValueError(f"batch: pts{side} must be (B, n, 2), got {pts.shape}")
        if mask.shape != pts.shape[:2]:
            raise ValueError(f"batch: mask{side} must be {pts.shape[:2]} like pts{side}, "
                             f"got {mask.shape}")
        if config.use_color_encoder and arrays[f"color{side}"].shape != pts.shape[:2] + (3,):
            raise ValueError(f"batch: color{side} must be {pts.shape[:2] + (3,)}, "
                             f"got {arrays[f'color{side}'].shape}")
        if pts.shape[1] < config.num_neighbors:
            raise ValueError(f"batch: pts{side} has {pts.shape[1]} slots, fewer than "
                             f"num_neighbors={config.num_neighbors}")
    batch_size = arrays["pts3d"].shape[0]
    if arrays["pts2d"].shape[0] not in (batch_size, 1):
        raise ValueError(f"batch: pts3d has {batch_size} samples but pts2d "
                         f"{arrays['pts2d'].shape[0]} (expected as many, or 1 for a "
                         "shared query)")
    sample_valid = np.asarray(batch.get("sample_valid", np.ones(batch_size, bool)), bool)
    min_points = MIN_POINTS_PER_SIDE
    if config.use_annular_branch:
        min_points = max(min_points, config.num_neighbors + 1)   # rings need every slot
    for side in ("2d", "3d"):
        mask = np.broadcast_to(arrays[f"mask{side}"].astype(bool),
                               (batch_size,) + arrays[f"mask{side}"].shape[1:])
        counts = mask.sum(axis=1)
        valid_first = np.arange(mask.shape[1])[None, :] < counts[:, None]
        for b in range(batch_size):
            if not np.array_equal(mask[b], valid_first[b]):
                raise ValueError(f"batch: sample {b}: mask{side} must hold its valid "
                                 "entries first, then padding")
            if sample_valid[b] and counts[b] < min_points:
                raise ValueError(f"batch: sample {b}: {side} side has {counts[b]} valid "
                                 f"points; the network needs at least {min_points}")


def dummy_batch(config: ModelConfig, num_points: int | None = None) -> dict[str, np.ndarray]:
    """A one-sample batch of distinct random points, enough to trace the model."""
    n = num_points or max(16, config.num_neighbors + 1)
    rng = np.random.default_rng(0)
    batch = {
        "pts2d": rng.uniform(-1, 1, (1, n, 2)).astype(np.float32),
        "pts3d": rng.uniform(-1, 1, (1, n, 2)).astype(np.float32),
        "mask2d": np.ones((1, n), bool),
        "mask3d": np.ones((1, n), bool),
    }
    if config.use_color_encoder:
        batch["color2d"] = rng.uniform(-1, 1, (1, n, 3)).astype(np.float32)
        batch["color3d"] = rng.uniform(-1, 1, (1, n, 3)).astype(np.float32)
    return batch


def init_params(config: ModelConfig, rng: jax.Array) -> dict:
    """Freshly initialised parameters (the inner tree: `model.apply({"params": p}, batch)`)."""
    model = A2GNN(config)
    return jax.jit(lambda key, b: model.init(key, b)["params"])(rng, dummy_batch(config))
