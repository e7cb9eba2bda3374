"""The localisation benchmark: a matcher over a dataset, PnP-RANSAC, the reference's metrics.

One run = one matcher x one dataset x one top-k x one merge mode, evaluated as the
reference benchmark does (a2gnn_eval/benchmark.py, `MatcherEvaluator`):

- every query of the dataset gets its sample(s) from `data.samples.build_sample` with the
  evaluation protocol (all keypoints, 10..1024 points per side);
- merge "after" (the reference default): each of the k database images is matched on its
  own; the cells an image's matcher accepts keep their score, the k score matrices are
  merged into one over the union of the images' 3D points (by point id, sorted, as the
  reference's `np.unique`) by the maximum, and the matches are the cells with a score
  above 0. Merge "mutual" (ours, `merging`): the same table, but only its mutual best
  cells are matches (one-to-one across the images). Merge "before": the k images' points
  are merged (and subsampled to 1024) before one matching, whose accepted cells are the
  matches;
- the matches, in row-major order over (3D, 2D), go to `pose.estimate_pose` on the host;
  the metrics are `metrics.summarize` over the per-query records, a query whose sample
  cannot be built counting as a failure.

Matchers: `NetworkMatcher` (our A2GNN module; accepted = outlier-classifier probability
above a threshold, 0 meaning every pair of the mutual assignment), `OracleMatcher` (the
ground-truth matches) and `DescriptorMatcher` (mutual nearest neighbours of L2-normalised
SIFT descriptors, the reference's `VisDescMatcher` with its mutual assignment).

Device / host overlap: the k samples of a query (or several queries) form one padded
batch run by a jitted, ahead-of-time compiled function per bucket shape; PnP and the
per-query metrics run on a thread pool (OpenCV releases the GIL) while the next batch is
built and matched.

Timing: `ms_per_query` is the matcher's wall time per query in the main loop (compilation
excluded, PnP excluded); `stages_ms` splits the network into encoder / attention / OT /
outlier rejection by running the four stages as separately jitted functions on the first
few batches (`stage_functions`; their composition is the full model), plus the mean host
PnP-RANSAC time per query.
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import datetime
import json
import math
import pathlib
import time
from typing import Callable, Iterator, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from tqdm import tqdm

from a2gnn_jax import matching
from a2gnn_jax import merging
from a2gnn_jax import metrics
from a2gnn_jax import model as model_lib
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.convert import load_any_checkpoint
from a2gnn_jax.data import gomatch_format
from a2gnn_jax.data.batching import DEFAULT_BUCKETS, pad_batch
from a2gnn_jax.data.records import BadSampleError, Sample, Scene
from a2gnn_jax.data.samples import EVAL_NPTS, EVAL_OUTLIER_RATE, build_sample
from a2gnn_jax.pose import estimate_pose

EVAL_SEED = 933                    # the reference evaluator's seed_everything(933)
DESCRIPTOR_FALLBACK_MAX = 12       # A2-GNN's mutual_assignment fallback (<= 12 mutual: union)
TIMING_BATCHES = 3                 # batches whose stages are timed separately
OUTPUT_FILES = ("results.json", "results.md", "recall_curves.png", "auc_vs_outlier_rate.png")
TIMING_METHOD = (
    "ms_per_query: matcher wall time per query in the main loop (jitted, compiled ahead of "
    "time, block_until_ready; PnP excluded, but PnP threads of earlier batches may share the "
    "CPU). stages_ms: encoder / attention / ot / "
    "outlier_rejection from the four network stages jitted separately and timed on the first "
    f"{TIMING_BATCHES} batches (per query), network_isolated = the whole network timed the same "
    "way; pnp_ransac = mean host PnP-RANSAC + refinement time per query (thread pool).")


# ----------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How one run builds and matches its samples.

    Attributes:
      topk: database images per query.
      merge: "after" (each image matched on its own, matches merged by max score),
        "mutual" (the same, then only the merged table's mutual best cells: `merging`)
        or "before" (points merged by id, then one matching).
      outlier_rate: None for the evaluation protocol; a rate r in [0, 1] builds every
        sample with exactly r outliers per side as the training data (merge "before").
      npts: (min, max) points per side.
      inls2d_thres: ground-truth threshold in normalised coordinates.
      seed: seed of the run's one random generator, a legacy `np.random.RandomState`
        drawn in query order: the reference evaluator's global numpy generator after its
        `seed_everything(933)`, so the random subsampling (merge "before" with k > 1, more
        than 1024 points) picks the reference's points.
      batch_size: samples per device batch (at least `topk`: a query's samples share one).
      buckets: pad sizes of `pad_batch`.
      num_threads: PnP threads.
    """

    topk: int = 1
    merge: str = "after"
    outlier_rate: Optional[float] = None
    npts: tuple[int, int] = EVAL_NPTS
    inls2d_thres: float = 0.001
    seed: int = EVAL_SEED
    batch_size: int = 4
    buckets: tuple[int, ...] = DEFAULT_BUCKETS
    num_threads: int = 2

    def __post_init__(self):
        merging.check_merge(self.merge, "RunSettings: merge")
        if self.topk < 1:
            raise ValueError(f"RunSettings: topk={self.topk}: expected >= 1")
        if self.outlier_rate is not None:
            if not 0.0 <= self.outlier_rate <= 1.0:
                raise ValueError(f"RunSettings: outlier_rate={self.outlier_rate}: expected a "
                                 "rate in [0, 1]")
            if self.merge != "before":
                raise ValueError("RunSettings: a controlled outlier_rate builds training-style "
                                 "samples, which need merge='before'")
        if self.batch_size < 1 or self.num_threads < 1:
            raise ValueError(f"RunSettings: batch_size={self.batch_size}, num_threads="
                             f"{self.num_threads}: expected >= 1")

    @property
    def capacity(self) -> int:
        """Samples per padded batch."""
        return max(self.batch_size, self.topk if self.merge != "before" else 1)


# ----------------------------------------------------------------------------- datasets
@dataclasses.dataclass
class Dataset:
    """Scenes to evaluate; `has_descriptors` when every image carries descriptors."""

    name: str
    scenes: list[Scene]
    has_descriptors: bool = False

    @property
    def num_queries(self) -> int:
        return sum(len(scene.query_ids) for scene in self.scenes)


def load_released_dataset(folder, split: str = "test", entry: Optional[str] = None) -> Dataset:
    """A dataset in the released GoMatch format: `folder/datasets.yml`, its data root `folder`.

    Args:
      folder: directory holding `datasets.yml` (and the `data_processed_dir` it names).
      split: split whose scenes are read.
      entry: the datasets.yml entry; may be omitted when the file has one entry.
    Descriptors are read when the keypoint files have them (the SIFT baseline needs them).
    """
    folder = pathlib.Path(folder)
    yml = folder / "datasets.yml"
    if not yml.is_file():
        raise BadSampleError(f"{folder}: no datasets.yml (expected a folder in the released "
                             "GoMatch format, or 'synthetic')")
    if entry is None:
        entries = yaml.safe_load(yml.read_text()) or {}
        if not isinstance(entries, dict) or len(entries) != 1:
            raise BadSampleError(f"{yml}: holds entries {sorted(entries) if isinstance(entries, dict) else entries!r}; "
                                 "name one with --dataset-entry")
        entry = next(iter(entries))
    config = gomatch_format.read_dataset_config(yml, entry)
    try:
        scenes = gomatch_format.load_scenes(folder, config, split, load_descriptors=True)
        has_descriptors = True
    except BadSampleError as err:
        if "'descs'" not in str(err):
            raise
        scenes = gomatch_format.load_scenes(folder, config, split)
        has_descriptors = False
    if not any(scene.query_ids for scene in scenes):
        raise BadSampleError(
            f"{folder / config.data_processed_dir / config.data_file}: dataset {entry!r} split "
            f"{split!r} has no queries (field qids of scene(s) "
            f"{[scene.name for scene in scenes]} is empty): nothing to evaluate")
    return Dataset(name=f"{folder.name}:{entry}/{split}", scenes=scenes,
                   has_descriptors=has_descriptors)


def synthetic_dataset(num_queries: int = 6, seed: int = 0, **config_overrides) -> Dataset:
    """The built-in synthetic benchmark: scenes of `data.synthetic`, `num_queries` queries.

    Scenes are drawn with seeds derived from `seed` until there are enough queries; the
    last scene keeps only the queries needed. `config_overrides` go to `SyntheticConfig`
    (defaults here: 20 images and at most 4 queries per scene).
    """
    from a2gnn_jax.data.synthetic import SyntheticConfig, make_scene
    if num_queries < 1:
        raise ValueError(f"synthetic_dataset: num_queries={num_queries}: expected >= 1")
    options = dict(num_images=20, max_queries=4)
    options.update(config_overrides)
    config = SyntheticConfig(**options)
    scenes, total = [], 0
    for index in range(100):
        scene_seed = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
        scene = make_scene(config, scene_seed)
        if not scene.query_ids:
            continue
        scene.name = f"synthetic_{seed}_{index}"
        scene.query_ids = scene.query_ids[:num_queries - total]
        scenes.append(scene)
        total += len(scene.query_ids)
        if total == num_queries:
            return Dataset(name=f"synthetic(seed={seed}, queries={num_queries})", scenes=scenes)
    raise RuntimeError(f"synthetic_dataset: only {total} queries in 100 scenes; relax the config")


# ----------------------------------------------------------------------------- queries
@dataclasses.dataclass
class QueryItem:
    """The samples of one query (k for merge "after" / "mutual", one for "before") and their
    descriptors.

    `desc2d[i]` (M_i, D) / `desc3d[i]` (N_i, D) belong to `samples[i]` (None without
    descriptors). `error` holds why no sample could be built (then `samples` is empty).
    """

    scene: str
    name: str
    samples: list[Sample]
    desc2d: Optional[list[np.ndarray]] = None
    desc3d: Optional[list[np.ndarray]] = None
    error: str = ""


def _keypoint_rows(keypoints: np.ndarray, pixels: np.ndarray, where: str) -> np.ndarray:
    """Row of each sample pixel (float32 copy of a keypoint) among the image's keypoints."""
    lookup = {tuple(row): index for index, row in
              reversed(list(enumerate(np.asarray(keypoints, np.float32).tolist())))}
    try:
        return np.array([lookup[tuple(row)] for row in np.asarray(pixels, np.float32).tolist()],
                        dtype=np.int64)
    except KeyError as err:
        raise BadSampleError(f"{where}: sample keypoint {err} is not a keypoint of the image") from err


def _sample_descriptors(scene: Scene, query_id, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """(M, D) query descriptors and (N, D) 3D descriptors of a sample.

    A 3D point's descriptor is the one of the database keypoint it is tied to, in the
    database image it came from (`db_index` into the query's topk).
    """
    query = scene.images[query_id]
    where = f"scene {scene.name} query {query.name}"
    if query.descriptors is None:
        raise BadSampleError(f"{where}: no descriptors")
    desc2d = query.descriptors[_keypoint_rows(query.keypoints, sample.pts2d_pix, where)]
    desc3d = np.zeros((sample.num_3d, query.descriptors.shape[1]), np.float32)
    for position in np.unique(sample.db_index):
        database = scene.images[int(query.topk[position])]
        if database.descriptors is None:
            raise BadSampleError(f"{where}: database image {database.name} has no descriptors")
        rows = np.flatnonzero(sample.db_index == position)
        order = np.argsort(database.point_ids)
        at = np.searchsorted(database.point_ids, sample.point_ids[rows], sorter=order)
        keypoint = database.point_keypoint_index[order[at]]
        desc3d[rows] = database.descriptors[keypoint]
    return desc2d.astype(np.float32), desc3d


def iter_queries(dataset: Dataset, settings: RunSettings,
                 with_descriptors: bool = False) -> Iterator[QueryItem]:
    """The samples of every query of the dataset, in scene and query order."""
    outlier_rate = (EVAL_OUTLIER_RATE if settings.outlier_rate is None
                    else float(settings.outlier_rate))
    rng = np.random.RandomState(settings.seed)
    for scene in dataset.scenes:
        for query_id in scene.query_ids:
            name = scene.images[query_id].name
            try:
                built = build_sample(scene, query_id, topk=settings.topk,
                                     merge="before" if settings.merge == "before" else "after",
                                     npts=settings.npts, outlier_rate=outlier_rate,
                                     inls2d_thres=settings.inls2d_thres, rng=rng)
            except BadSampleError as err:
                yield QueryItem(scene.name, name, [], error=str(err))
                continue
            samples = built if isinstance(built, list) else [built]
            item = QueryItem(scene.name, name, samples)
            if with_descriptors:
                pairs = [_sample_descriptors(scene, query_id, sample) for sample in samples]
                item.desc2d = [pair[0] for pair in pairs]
                item.desc3d = [pair[1] for pair in pairs]
            yield item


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


class NetworkMatcher:
    """Our A2GNN module with given parameters; a match = a mutual-assignment pair whose
    outlier-classifier probability exceeds `threshold` (threshold <= 0: every pair).

    With a `database_cache` (`database_cache.DatabaseCache` of the same parameters and
    config) the database images' part of the network comes from the cache (computed
    there on a miss); same outputs up to float32 round-off.
    """

    needs_descriptors = False
    network = True

    def __init__(self, params, config: ModelConfig, label: str,
                 threshold: Optional[float] = None, database_cache=None):
        self.params = params
        self.config = config
        self.label = label
        self.threshold = config.match_threshold if threshold is None else float(threshold)
        if database_cache is not None and database_cache.config != config:
            raise ValueError(f"{label}: the database cache was made for another model config")
        self.database_cache = database_cache
        module = model_lib.A2GNN(config)
        threshold_value = self.threshold

        def forward(params, inputs, database_state):
            outputs = model_lib.apply_matcher(module, {"params": params}, inputs, database_state)
            return _accepted_cells(outputs["match_probs"], threshold_value)

        self._forward = _CompiledByShape(forward)
        self.stages = stage_functions(config)

    def inputs(self, batch: dict) -> dict:
        """The model's inputs. When the batch's real samples are one query against
        several database images (top-k), in the model's shared-query layout: the 2D
        keys with batch 1, so the query side runs once and the database images one
        after another (`model.apply_matcher`; same outputs)."""
        inputs = _device_inputs(batch, model_lib.required_keys(self.config))
        keys2d = [key for key in inputs if key.endswith("2d")]
        real = np.flatnonzero(np.asarray(batch.get("sample_valid", np.ones(len(batch["mask3d"]), bool))))
        shared = len(real) > 1 and real[0] == 0 and all(
            np.array_equal(np.asarray(inputs[key])[real], np.broadcast_to(
                np.asarray(inputs[key])[:1], (len(real),) + np.shape(inputs[key])[1:]))
            for key in keys2d)
        if shared:
            inputs.update({key: np.asarray(inputs[key])[:1] for key in keys2d})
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
        """Wall time (ms, per batch) of each network stage and of the whole network."""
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


# ----------------------------------------------------------------------------- one query
@dataclasses.dataclass
class _QueryMatches:
    """A query after matching, on the merged 3D points (rows) x its keypoints (columns)."""

    item: QueryItem
    pts2d: np.ndarray          # (M, 2) bearing vectors
    pts2d_pix: np.ndarray      # (M, 2) pixels
    pts3d_world: np.ndarray    # (N, 3) merged points
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    gt_i3d: np.ndarray         # ground-truth pairs, row-major
    gt_i2d: np.ndarray
    est_i3d: np.ndarray        # estimated pairs, row-major (the order RANSAC sees)
    est_i2d: np.ndarray


def merge_query_matches(item: QueryItem, accepted: Sequence[np.ndarray],
                        scores: Sequence[np.ndarray], merge: str) -> _QueryMatches:
    """Merges the per-sample matches of one query onto its merged 3D points (`merging`).

    Args:
      item: the query's samples (all with the same keypoints, in the same order).
      accepted, scores: per sample, (N_i, M) accepted cells and their scores.
      merge: "before": one sample, its accepted cells are the matches. "after" /
        "mutual": the samples' score tables merged over the union of their points
        (`merging.merged_scores`), the matches `merging.merged_matches`.
    """
    samples = item.samples
    first = samples[0]
    merging.check_merge(merge)
    point_ids, rows = merging.union_of_points(
        [first.point_ids] if merge == "before" else [sample.point_ids for sample in samples])
    world = np.zeros((len(point_ids), 3), np.float32)
    gt = np.zeros((len(point_ids), first.num_2d), bool)
    for sample, sample_rows in zip(samples, rows):
        if sample.num_2d != first.num_2d or not np.array_equal(sample.pts2d, first.pts2d):
            raise ValueError(f"{item.scene}/{item.name}: the samples of a query must share "
                             "their keypoints")
        world[sample_rows] = sample.pts3d_world
        gt[sample_rows] |= sample.matches_bin[:-1, :-1]
    if merge == "before":
        estimated = np.asarray(accepted[0], bool)
    else:
        table = merging.merged_scores(
            rows, [np.where(cells, values, 0.0) for cells, values in zip(accepted, scores)],
            len(point_ids))
        estimated = merging.merged_matches(table, merge)
    gt_i3d, gt_i2d = np.nonzero(gt)
    est_i3d, est_i2d = np.nonzero(estimated)
    return _QueryMatches(item=item, pts2d=first.pts2d, pts2d_pix=first.pts2d_pix,
                         pts3d_world=world, K=first.K, R=first.R, t=first.t,
                         gt_i3d=gt_i3d, gt_i2d=gt_i2d, est_i3d=est_i3d, est_i2d=est_i2d)


def score_query(query: _QueryMatches, match_ms: float) -> dict:
    """PnP-RANSAC on the estimated matches and the per-query record of `metrics`."""
    start = time.perf_counter()
    pose = estimate_pose(query.pts2d[query.est_i2d], query.pts3d_world[query.est_i3d])
    pnp_ms = 1000.0 * (time.perf_counter() - start)
    record = dict(name=query.item.name, scene=query.item.scene, success=pose.success,
                  R_err=None, t_err=None, reproj_err_px=math.inf,
                  n2d=len(query.pts2d), n3d=len(query.pts3d_world), n_gt=len(query.gt_i3d),
                  n_matches=len(query.est_i3d), reason=pose.reason,
                  time_ms={"match": match_ms, "pnp_ransac": pnp_ms})
    if pose.success:
        record["R_err"] = float(metrics.rotation_error_deg(query.R, pose.R))
        record["t_err"] = float(metrics.translation_error(query.t, pose.t))
        record["reproj_err_px"] = metrics.mean_reprojection_error_px(
            query.pts2d_pix[query.gt_i2d], query.pts3d_world[query.gt_i3d], query.K, pose.R, pose.t)
    return record


# ----------------------------------------------------------------------------- one run
def _batches(items: Iterator[QueryItem], capacity: int) -> Iterator[list[QueryItem]]:
    """Groups queries so that each group's samples fill at most `capacity` batch slots."""
    group, used = [], 0
    for item in items:
        size = len(item.samples)
        if group and used + size > capacity:
            yield group
            group, used = [], 0
        group.append(item)
        used += size
    if group:
        yield group


def _pad_group(group: list[QueryItem], settings: RunSettings, with_descriptors: bool) -> dict:
    samples = [sample for item in group for sample in item.samples]
    batch = pad_batch(samples, settings.buckets, batch_size=settings.capacity)
    if with_descriptors:
        dim = group[0].desc2d[0].shape[1]
        desc2d = np.zeros(batch["mask2d"].shape + (dim,), np.float32)
        desc3d = np.zeros(batch["mask3d"].shape + (dim,), np.float32)
        slot = 0
        for item in group:
            for d2, d3 in zip(item.desc2d, item.desc3d):
                desc2d[slot, :len(d2)], desc3d[slot, :len(d3)] = d2, d3
                slot += 1
        batch["desc2d"], batch["desc3d"] = desc2d, desc3d
    return batch


def _json_float(value):
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def evaluate_run(matcher, dataset: Dataset, settings: RunSettings, progress: bool = True) -> dict:
    """One run: every query of `dataset` matched by `matcher`; the results.json run dict.

    Returns the summary fields of `metrics.summarize` (renamed to the results.json keys)
    plus checkpoint, dataset, topk, merge, outlier_rate, or_threshold, ms_per_query,
    stages_ms, timing_method, per_scene (median errors) and per_query records.
    """
    if matcher.needs_descriptors and not dataset.has_descriptors:
        raise ValueError(f"{matcher.label} needs descriptors; dataset {dataset.name} has none")
    records, failures, stage_times = [], [], []
    match_ms_total, matched_queries = 0.0, 0
    items = iter_queries(dataset, settings, with_descriptors=matcher.needs_descriptors)
    bar = tqdm(total=dataset.num_queries, disable=not progress, unit="query",
               desc=f"{matcher.label} top{settings.topk} {settings.merge}", leave=False)
    with concurrent.futures.ThreadPoolExecutor(settings.num_threads,
                                               thread_name_prefix="pnp") as pool:
        futures = []
        for group in _batches(items, settings.capacity):
            unbuilt = [item for item in group if not item.samples]
            failures += unbuilt
            bar.update(len(unbuilt))
            group = [item for item in group if item.samples]
            if not group:
                continue
            batch = _pad_group(group, settings, matcher.needs_descriptors)
            if matcher.network and len(stage_times) < TIMING_BATCHES:
                stage_times.append((len(group), matcher.time_stages(batch)))
            start = time.perf_counter()
            accepted, scores = matcher.match(batch)
            elapsed_ms = 1000.0 * (time.perf_counter() - start)
            match_ms_total += elapsed_ms
            matched_queries += len(group)
            slot = 0
            for item in group:
                cells, values = [], []
                for sample in item.samples:
                    cells.append(accepted[slot, :sample.num_3d, :sample.num_2d])
                    values.append(scores[slot, :sample.num_3d, :sample.num_2d])
                    slot += 1
                merged = merge_query_matches(item, cells, values, settings.merge)
                futures.append(pool.submit(score_query, merged, elapsed_ms / len(group)))
            bar.update(len(group))
        for future in futures:
            records.append(future.result())
    bar.close()

    summary = metrics.summarize(records, n_queries=len(records) + len(failures))
    pnp = [record["time_ms"]["pnp_ransac"] for record in records]
    stages_ms = {"pnp_ransac": float(np.mean(pnp)) if pnp else None}
    if stage_times:
        queries = sum(count for count, _ in stage_times)
        for stage in stage_times[0][1]:
            stages_ms[stage] = sum(times[stage] for _, times in stage_times) / queries
    return {
        "checkpoint": matcher.label,
        "dataset": dataset.name,
        "topk": settings.topk,
        "merge": settings.merge,
        "outlier_rate": settings.outlier_rate,
        "or_threshold": getattr(matcher, "threshold", None),
        "precision": matcher.config.compute_dtype if matcher.network else None,
        "n_queries": summary["n_queries"],
        "failed": summary["failed"],
        "auc_px": summary["auc_px"],
        "rot_err_deg_q": summary["rot_err_deg_q"],
        "trans_err_q": summary["trans_err_q"],
        "recall": summary["recall"],
        "mean_n2d": summary["mean_n2d"],
        "mean_n3d": summary["mean_n3d"],
        "mean_gt_matches": summary["mean_gt_matches"],
        "mean_matches": summary["mean_matches"],
        "ms_per_query": match_ms_total / matched_queries if matched_queries else None,
        "stages_ms": stages_ms,
        "timing_method": TIMING_METHOD,
        "per_scene": metrics.per_scene_medians(records) if records else {},
        "unbuilt_queries": [{"scene": item.scene, "name": item.name, "error": item.error}
                            for item in failures],
        "per_query": [{"scene": r["scene"], "name": r["name"], "success": r["success"],
                       "R_err": _json_float(r["R_err"]), "t_err": _json_float(r["t_err"]),
                       "reproj_err_px": _json_float(r["reproj_err_px"]), "n2d": r["n2d"],
                       "n3d": r["n3d"], "n_gt": r["n_gt"], "n_matches": r["n_matches"]}
                      for r in records],
    }


# ----------------------------------------------------------------------------- benchmark
def check_output_dir(out_dir, overwrite: bool) -> pathlib.Path:
    """Refuses an output folder that already holds results, unless `overwrite`."""
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir}: exists and is not a directory; choose another --out")
    existing = [name for name in OUTPUT_FILES if (out_dir / name).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{out_dir}: already holds {existing}; choose another --out or "
                              "pass --overwrite")
    return out_dir


def run_benchmark(matchers: Sequence, dataset: Dataset, topks: Sequence[int] = (1,),
                  merge: str = "after", outlier_rates: Sequence[float] = (),
                  settings: RunSettings = RunSettings(), progress: bool = True,
                  on_run: Optional[Callable[[dict], None]] = None) -> dict:
    """Every matcher x top-k run, then the outlier-rate sweep (top-1, merge "before").

    Matchers that need descriptors are skipped when the dataset has none. `on_run`, if
    given, gets the results so far after each finished run (to write them at once).
    Returns {"runs": [...], "outlier_rate_runs": [...]}.
    """
    usable = [matcher for matcher in matchers
              if not (matcher.needs_descriptors and not dataset.has_descriptors)]
    planned = [("runs", matcher, dataclasses.replace(settings, topk=int(topk), merge=merge))
               for matcher in usable for topk in topks]
    planned += [("outlier_rate_runs", matcher,
                 dataclasses.replace(settings, topk=1, merge="before", outlier_rate=float(rate)))
                for matcher in usable for rate in outlier_rates]
    results: dict = {"runs": [], "outlier_rate_runs": []}
    for kind, matcher, run_settings in planned:
        results[kind].append(evaluate_run(matcher, dataset, run_settings, progress))
        if on_run is not None:
            on_run(results)
    return results


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def results_table(results: dict) -> str:
    """The runs as a markdown table (also what the terminal shows)."""
    header = ("| checkpoint | topk | merge | queries | failed | AUC 1/5/10 px | R err q25/50/75 deg "
              "| t err q25/50/75 | recall 5cm5/25cm2/50cm5/1m10 | n2d | n3d | GT | matches "
              "| ms/query | enc/att/OT/OR ms | PnP ms |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for run in results["runs"] + results.get("outlier_rate_runs", []):
        stages = run["stages_ms"]
        stage_text = "/".join(_fmt(stages.get(key), 1) for key in
                              ("encoder", "attention", "ot", "outlier_rejection"))
        merge = run["merge"] + (f", orate {run['outlier_rate']:g}"
                                if run.get("outlier_rate") is not None else "")
        lines.append("| " + " | ".join([
            str(run["checkpoint"]), str(run["topk"]), merge, str(run["n_queries"]),
            str(run["failed"]), "/".join(_fmt(run["auc_px"][k]) for k in ("1", "5", "10")),
            "/".join(_fmt(v, 3) for v in run["rot_err_deg_q"]),
            "/".join(_fmt(v, 4) for v in run["trans_err_q"]),
            "/".join(_fmt(run["recall"][k], 1) for k in run["recall"]),
            _fmt(run["mean_n2d"], 1), _fmt(run["mean_n3d"], 1), _fmt(run["mean_gt_matches"], 1),
            _fmt(run["mean_matches"], 1), _fmt(run["ms_per_query"], 1), stage_text,
            _fmt(stages.get("pnp_ransac"), 1)]) + " |")
    return "\n".join(lines)


def per_scene_table(results: dict) -> str:
    """Per-scene median rotation / translation errors of every run (the paper's Table 2 form)."""
    lines = ["| checkpoint | topk | scene | queries | failed | median R err deg | median t err |",
             "|---|---|---|---|---|---|---|"]
    for run in results["runs"]:
        for scene, row in run["per_scene"].items():
            lines.append(f"| {run['checkpoint']} | {run['topk']} | {scene} | {row['n_queries']} | "
                         f"{row['failed']} | {_fmt(row['rot_err_deg_median'], 3)} | "
                         f"{_fmt(row['trans_err_median'], 4)} |")
    return "\n".join(lines)


def _write_text_atomically(path: pathlib.Path, text: str) -> None:
    staging = path.with_name(f".{path.name}.tmp")
    staging.write_text(text)
    staging.replace(path)


def write_results(results: dict, out_dir, overwrite: bool = False,
                  plots: bool = True) -> list[pathlib.Path]:
    """results.json, results.md (each replaced atomically) and, with `plots`, the PNG
    plots under `out_dir`; returns the paths."""
    out_dir = check_output_dir(out_dir, overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "results.json", out_dir / "results.md"]
    _write_text_atomically(paths[0], json.dumps(results, indent=1, allow_nan=False))
    _write_text_atomically(paths[1], (
        f"# Evaluation results\n\n{results_table(results)}\n\n## Per scene\n\n"
        f"{per_scene_table(results)}\n\n{TIMING_METHOD}\n"))
    if not plots:
        return paths
    paths.append(plot_recall_curves(results, out_dir / "recall_curves.png"))
    if results.get("outlier_rate_runs"):
        paths.append(plot_auc_vs_outlier_rate(results, out_dir / "auc_vs_outlier_rate.png"))
    return paths


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_recall_curves(results: dict, path, max_error_px: float = 20.0) -> pathlib.Path:
    """Percent of queries with a reprojection error below x, for x up to `max_error_px`."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6, 4))
    thresholds = np.linspace(0, max_error_px, 401)
    for run in results["runs"]:
        errors = np.array([np.inf if q["reproj_err_px"] is None else q["reproj_err_px"]
                           for q in run["per_query"]] + [np.inf] * len(run["unbuilt_queries"]))
        recall = [100.0 * np.mean(errors < x) if len(errors) else 0.0 for x in thresholds]
        axes.plot(thresholds, recall, label=f"{run['checkpoint']} top{run['topk']} {run['merge']}")
    axes.set_xlabel("reprojection error threshold (px)")
    axes.set_ylabel("queries below threshold (%)")
    axes.set_ylim(0, 100)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return pathlib.Path(path)


def plot_auc_vs_outlier_rate(results: dict, path) -> pathlib.Path:
    """Reprojection AUC at 1 / 5 / 10 px against the controlled outlier rate, per matcher."""
    plt = _pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    by_matcher = collections.defaultdict(list)
    for run in results["outlier_rate_runs"]:
        by_matcher[run["checkpoint"]].append(run)
    for label, runs in by_matcher.items():
        runs = sorted(runs, key=lambda run: run["outlier_rate"])
        rates = [run["outlier_rate"] for run in runs]
        for axis, key in zip(axes, ("1", "5", "10")):
            axis.plot(rates, [run["auc_px"][key] for run in runs], marker="o", label=label)
    for axis, key in zip(axes, ("1", "5", "10")):
        axis.set_title(f"AUC @ {key} px")
        axis.set_xlabel("outlier rate")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("AUC (%)")
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return pathlib.Path(path)


def default_out_dir() -> pathlib.Path:
    return pathlib.Path("outputs") / datetime.datetime.now().strftime("evaluate-%Y%m%d-%H%M%S")
