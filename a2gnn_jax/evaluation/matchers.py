"""The matchers of the benchmark and the network's parts.

Matchers: `NetworkMatcher` (our A2GNN module; accepted = outlier-classifier probability
above a threshold, 0 meaning every pair of the mutual assignment; optionally the union
over copies of the query rolled about its optical axis, and over second passes on the
query's most matchable keypoints, `pruning`), `OracleMatcher` (the
ground-truth matches) and `DescriptorMatcher` (mutual nearest neighbours of L2-normalised
SIFT descriptors, the reference's `VisDescMatcher` with its mutual assignment).

A matcher has `label`, `needs_descriptors`, `network` and `match(batch)` -> (B, N, M)
accepted cells and their scores on a padded batch (`data.batching.pad_batch`); the
network's also `time_stages(batch)`, the four stages of `stage_functions` (encoder /
attention / OT / outlier rejection, separately jitted; their composition is the full
model) timed one by one. `load_checkpoint` reads the parameters and config a
`NetworkMatcher` runs.
"""
from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from a2gnn_jax.network import geometry, matching
from a2gnn_jax.inference import pruning
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.convert import load_any_checkpoint
from a2gnn_jax.inference.recipe import InferenceRecipe, check_query_rolls

DESCRIPTOR_FALLBACK_MAX = 12       # A2-GNN's mutual_assignment fallback (<= 12 mutual: union)


# ----------------------------------------------------------------------------- matchers
def _device_inputs(batch: dict, keys: Sequence[str]) -> dict:
    return {key: batch[key] for key in keys}


class _CompiledByShape:
    """A jitted function compiled ahead of time once per input shape (compile not timed)."""

    def __init__(self, function: Callable):
        self._jitted = jax.jit(function)
        self._compiled: dict = {}

    def __call__(self, *args):
        signature = tuple((np.shape(leaf), np.asarray(leaf).dtype.str)
                          for leaf in jax.tree_util.tree_leaves(args))
        if signature not in self._compiled:
            self._compiled[signature] = self._jitted.lower(*args).compile()
        return self._compiled[signature](*args)


class OracleMatcher:
    """The ground-truth matches as the estimate (the reference's oracle mode)."""

    label = "oracle"
    needs_descriptors = False
    network = False

    def match(self, batch: dict) -> tuple[np.ndarray, np.ndarray]:
        """(B, N, M) accepted cells and their scores (1.0) from `matches_bin`."""
        inner = np.asarray(batch["matches_bin"])[:, :-1, :-1]
        return inner, inner.astype(np.float32)


def _descriptor_scores(desc3d, desc2d, mask3d, mask2d):
    def normalise(desc, mask):
        norm = jnp.linalg.norm(desc, axis=-1, keepdims=True)
        return jnp.where(mask[..., None], desc / jnp.where(norm > 0, norm, 1.0), 0.0)

    similarity = jnp.einsum("bnd,bmd->bnm", normalise(desc3d, mask3d), normalise(desc2d, mask2d))
    scores = jnp.pad(similarity, ((0, 0), (0, 1), (0, 1)))     # dustbins 0 as the reference
    assignment = matching.mutual_assignment(scores, mask3d, mask2d, DESCRIPTOR_FALLBACK_MAX)
    return assignment.mutual_mask[:, :-1, :-1], similarity


class DescriptorMatcher:
    """Mutual nearest neighbours of L2-normalised descriptors (cosine similarity)."""

    label = "sift_mutual_nn"
    needs_descriptors = True
    network = False

    def __init__(self):
        self._function = _CompiledByShape(_descriptor_scores)

    def match(self, batch: dict) -> tuple[np.ndarray, np.ndarray]:
        accepted, similarity = self._function(batch["desc3d"], batch["desc2d"], batch["mask3d"],
                                              batch["mask2d"])
        return np.asarray(accepted), np.asarray(similarity)


def _accepted_cells(match_probs: jax.Array, threshold: float) -> tuple[jax.Array, jax.Array]:
    """(B, N, M) accepted cells and their scores from `match_probs` (-1 = not a pair)."""
    inner = match_probs[:, :-1, :-1]
    accepted = inner >= 0.0 if threshold <= 0 else inner > threshold
    # A probability can underflow to 0; keep an accepted cell's merged score positive.
    return accepted, jnp.where(accepted, jnp.maximum(inner, 1e-30), 0.0)


def match_with_rolls(module: model_lib.A2GNN, params, inputs: dict,
                     database_state: Optional[dict], rolls_deg: Sequence[Optional[float]],
                     threshold: float, prune_query: int = 0) -> tuple[jax.Array, jax.Array]:
    """(B, N, M) accepted cells and their scores (traceable): the union over the passes
    of the network on the query rolled by each angle (`None`, or no angle at all: the
    query as it is), each cell with its highest score. The database side runs once for
    all the passes.

    `prune_query` = K > 0 (and below the query's padded size M): after each pass, a
    second one on the K keypoints with the largest matchable share in its transport
    plan (`pruning`), its accepted cells mapped back to the query's keypoints and
    united with the first pass's."""
    views = tuple(rolls_deg) or (None,)
    num_keypoints = np.shape(inputs["pts2d"])[1]
    prune = 0 < prune_query < num_keypoints
    if (len(views) > 1 or prune) and database_state is None:
        database_state = module.apply({"params": params}, inputs, method="encode_database")
    accepted = scores = None

    def unite(accepted_k, scores_k):
        nonlocal accepted, scores
        accepted = accepted_k if accepted is None else accepted | accepted_k
        scores = scores_k if scores is None else jnp.maximum(scores, scores_k)

    for angle in views:
        rolled = inputs if angle is None else {
            **inputs, "pts2d": geometry.roll_bearing_vectors(inputs["pts2d"], angle)}
        outputs = model_lib.apply_matcher(module, {"params": params}, rolled, database_state)
        unite(*_accepted_cells(outputs["match_probs"], threshold))
        if prune:
            share = pruning.matchable_share(outputs["scores"], rolled["mask2d"])
            kept, valid = pruning.most_matchable(share, rolled["mask2d"], prune_query)
            second = model_lib.apply_matcher(module, {"params": params},
                                             pruning.take_query(rolled, kept, valid),
                                             database_state)
            _, scores_k = _accepted_cells(second["match_probs"], threshold)
            # An accepted cell's score is positive, every other one 0: one scatter.
            scores_k = pruning.cells_to_query(scores_k, kept, valid, num_keypoints)
            unite(scores_k > 0, scores_k)
    return accepted, scores


class NetworkMatcher:
    """Our A2GNN module with given parameters; a match = a mutual-assignment pair whose
    outlier-classifier probability exceeds `threshold` (threshold <= 0: every pair).

    `query_rolls_deg` (test-time augmentation; default none, the reference's single
    pass): the network runs once per angle on the query's bearing vectors rotated by it
    (`geometry.roll_bearing_vectors`: what the camera rolled about its optical axis by
    that angle would see; the ground truth and the 3D side do not change), and the
    accepted cells are the union over the angles, each with its highest probability.
    The network is not roll-invariant, so each pass finds partly other matches; PnP
    still runs on the original keypoints. Costs one query-side pass per angle (the
    database side is the same in every pass and is computed once).

    `prune_query` = K (default 0: off): each pass is followed by one on the K query
    keypoints its transport plan finds most matchable (`pruning`), united with it:
    nearer the density and outlier rate the network was trained at. Costs a second
    pass at K keypoints per pass.

    With a `database_cache` (`database_cache.DatabaseCache` of the same parameters and
    config) the database images' part of the network comes from the cache (computed
    there on a miss); same outputs up to float32 round-off.
    """

    needs_descriptors = False
    network = True

    def __init__(self, params, config: ModelConfig, label: str,
                 threshold: Optional[float] = None, database_cache=None,
                 query_rolls_deg: Sequence[float] = (), prune_query: int = 0):
        self.params = params
        self.config = config
        self.label = label
        self.threshold = config.match_threshold if threshold is None else float(threshold)
        if database_cache is not None and database_cache.config != config:
            raise ValueError(f"{label}: the database cache was made for another model config")
        self.database_cache = database_cache
        self.query_rolls_deg = check_query_rolls(query_rolls_deg)
        self.prune_query = pruning.check_keep(prune_query)
        module = model_lib.A2GNN(config)
        threshold_value, keep, rolls = self.threshold, self.prune_query, self.query_rolls_deg

        def forward(params, inputs, database_state):
            return match_with_rolls(module, params, inputs, database_state, rolls,
                                    threshold_value, keep)

        self._forward = _CompiledByShape(forward)
        self.stages = stage_functions(config)

    @classmethod
    def from_recipe(cls, params, config: ModelConfig, recipe: InferenceRecipe, label: str,
                    database_cache=None) -> "NetworkMatcher":
        """The matcher of `recipe` (the one way every tool builds it): its match
        threshold (None: the checkpoint's), query rolls and pruning. The precision is
        the config's (`load_checkpoint(path, recipe.precision)` sets it)."""
        if config.compute_dtype != recipe.precision:
            raise ValueError(f"{label}: the model runs in {config.compute_dtype}, the recipe "
                             f"asks for {recipe.precision} (load the checkpoint with the "
                             "recipe's precision)")
        return cls(params, config, label, threshold=recipe.match_threshold,
                   database_cache=database_cache, query_rolls_deg=recipe.query_rolls,
                   prune_query=recipe.prune_query)

    def inputs(self, batch: dict) -> dict:
        """The model's inputs, with `sample_valid` (the fillers are not run:
        `model.apply_matcher`). When the batch's real samples are one query against
        one or more database images (top-k; the rest fillers), in the model's
        shared-query layout: the 2D keys with batch 1, so the query side runs once and
        the database images one after another; else the samples one after another
        (`model.match_each_sample`). Same outputs for the real samples."""
        inputs = _device_inputs(batch, model_lib.required_keys(self.config))
        keys2d = [key for key in inputs if key.endswith("2d")]
        valid = np.asarray(batch.get("sample_valid", np.ones(len(batch["mask3d"]), bool)), bool)
        real = np.flatnonzero(valid)
        shared = len(valid) > 1 and len(real) >= 1 and real[0] == 0 and all(
            np.array_equal(np.asarray(inputs[key])[real], np.broadcast_to(
                np.asarray(inputs[key])[:1], (len(real),) + np.shape(inputs[key])[1:]))
            for key in keys2d)
        if shared:
            inputs.update({key: np.asarray(inputs[key])[:1] for key in keys2d})
        inputs["sample_valid"] = valid
        return inputs

    def database_state(self, batch: dict) -> Optional[dict]:
        """The batch's `database_state` from the cache (None without one)."""
        return None if self.database_cache is None else self.database_cache.states(batch)

    def match(self, batch: dict) -> tuple[np.ndarray, np.ndarray]:
        model_lib.check_batch(batch, self.config)
        accepted, scores = self._forward(self.params, self.inputs(batch),
                                         self.database_state(batch))
        return np.asarray(accepted), np.asarray(scores)

    def time_stages(self, batch: dict, repeats: int = 1) -> dict[str, float]:
        """Wall time (ms, per batch) of each network stage and of the whole network, for
        one pass (with query rolls or pruning, `match` makes more: one query-side pass
        per angle, each followed by its pruned pass)."""
        inputs = self.inputs(batch)
        params = self.params
        encoder, attention, transport, rejection = self.stages

        def run_all():
            desc2d, desc3d = encoder(params, inputs)
            desc2d, desc3d = attention(params, inputs, desc2d, desc3d)
            scores = transport(params, inputs, desc2d, desc3d)
            return desc2d, desc3d, scores, rejection(params, inputs, desc2d, desc3d, scores)

        desc2d, desc3d, scores, _ = jax.block_until_ready(run_all())   # compiles every stage
        state = self.database_state(batch)
        jax.block_until_ready(self._forward(params, inputs, state))
        calls = {
            "encoder": lambda: encoder(params, inputs),
            "attention": lambda: attention(params, inputs, desc2d, desc3d),
            "ot": lambda: transport(params, inputs, desc2d, desc3d),
            "outlier_rejection": lambda: rejection(params, inputs, desc2d, desc3d, scores),
            "network_isolated": lambda: self._forward(params, inputs, state),
        }
        times = {}
        for stage, call in calls.items():
            start = time.perf_counter()
            for _ in range(repeats):
                jax.block_until_ready(call())
            times[stage] = 1000.0 * (time.perf_counter() - start) / repeats
        return times


def stage_functions(config: ModelConfig) -> tuple[Callable, Callable, Callable, Callable]:
    """The network as four separately jitted stages, over the same parameter tree.

    Returns (encoder, attention, transport, rejection):
      encoder(params, inputs) -> (desc2d (B, M, D), desc3d (B, N, D));
      attention(params, inputs, desc2d, desc3d) -> L2-normalised (desc2d, desc3d);
      transport(params, inputs, desc2d, desc3d) -> OT plan (B, N+1, M+1);
      rejection(params, inputs, desc2d, desc3d, scores) -> match_probs (B, N+1, M+1).
    Each is one of `A2GNN`'s stage methods (`encode`, `attend`, `transport`,
    `reject`), which its `__call__` composes.
    """
    module = model_lib.A2GNN(config)

    def run(method, params, *args):
        return module.apply({"params": params}, *args, method=method)

    def encoder(params, inputs):
        encoded = run("encode", params, inputs)
        return encoded["desc2d_enc"], encoded["desc3d_enc"]

    def attention(params, inputs, desc2d, desc3d):
        attended = run("attend", params, inputs, desc2d, desc3d)
        return attended["desc2d"], attended["desc3d"]

    def transport(params, inputs, desc2d, desc3d):
        return run("transport", params, inputs, desc2d, desc3d)["scores"]

    def rejection(params, inputs, desc2d, desc3d, scores):
        return run("reject", params, inputs, desc2d, desc3d, scores)["match_probs"]

    return tuple(jax.jit(function) for function in (encoder, attention, transport, rejection))


def load_checkpoint(path, precision: Optional[str] = None) -> tuple[dict, ModelConfig]:
    """(params, ModelConfig) of our orbax directory or a reference `.ckpt` (`convert`).

    `precision` ("float32" / "bfloat16") sets the config's compute_dtype: an execution
    setting, so a checkpoint saved in either precision runs in either.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path}: no such file or directory")
    params, config = load_any_checkpoint(path)
    if precision is not None:
        config = dataclasses.replace(config, compute_dtype=precision)
    return params, config
