"""One benchmark run: a matcher over a dataset, PnP-RANSAC, the reference's metrics.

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
  Merge "best" (ours, `merging`): the merged table's cells, its mutual best cells and
  each image's own cells are solved apart (`merging.candidate_matches`), and the pose
  with the most RANSAC inliers is the query's (`pose.most_inliers`); its error is
  measured on the same ground truth as the other modes' (the union of the points);
- the matches, in row-major order over (3D, 2D), go to `pose.estimate_pose` on the host;
  the metrics are `metrics.summarize` over the per-query records, a query whose sample
  cannot be built counting as a failure.

Device / host overlap: the k samples of a query (or several queries) form one padded
batch run by a jitted, ahead-of-time compiled function per bucket shape; PnP and the
per-query metrics run on a thread pool (OpenCV releases the GIL) while the next batch is
built and matched.

Timing: `ms_per_query` is the matcher's wall time per query in the main loop (compilation
excluded, PnP excluded); `stages_ms` splits the network into encoder / attention / OT /
outlier rejection by running the four stages as separately jitted functions on the first
few batches (`matchers.stage_functions`; their composition is the full model), plus the
mean host PnP-RANSAC time per query.

`run_benchmark`: every matcher x top-k run, then the outlier-rate sweep.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
from tqdm import tqdm

from a2gnn_jax.inference import merging
from a2gnn_jax import metrics
from a2gnn_jax.inference import refinement as refinement_lib
from a2gnn_jax.data.batching import DEFAULT_BUCKETS, pad_batch
from a2gnn_jax.data.records import BadSampleError
from a2gnn_jax.data.samples import (EVAL_NPTS, EVAL_OUTLIER_RATE, build_sample,
                                     from_retrieval_rank)
from a2gnn_jax.evaluation.datasets import Dataset, QueryItem, _sample_descriptors
from a2gnn_jax.inference import solve as solve_lib
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.inference.pose import PROTOCOL_RANSAC, RansacSettings

EVAL_SEED = 933                    # the reference evaluator's seed_everything(933)
TIMING_BATCHES = 3                 # batches whose stages are timed separately
TIMING_METHOD = (
    "ms_per_query: matcher wall time per query in the main loop (jitted, compiled ahead of "
    "time, block_until_ready; PnP excluded, but PnP threads of earlier batches may share the "
    "CPU). stages_ms: encoder / attention / ot / "
    "outlier_rejection from the four network stages jitted separately and timed on the first "
    f"{TIMING_BATCHES} batches (per query), network_isolated = the whole network timed the same "
    "way, one pass even with query rolls (ms_per_query has them all); pnp_ransac = mean host "
    "PnP-RANSAC time per query, its solver's own refinement included (thread pool); "
    "refinement = mean time of the guided-matching pose refinement per refined query, when "
    "the run has one.")


# ----------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How one run builds and matches its samples.

    Attributes:
      topk: database images per query.
      merge: "after" (each image matched on its own, matches merged by max score),
        "mutual" (the same, then only the merged table's mutual best cells: `merging`),
        "before" (points merged by id, then one matching) or "best" (the merged cells,
        their mutual best ones and each image's own solved apart, the pose with the most
        inliers kept).
      outlier_rate: None for the evaluation protocol; a rate r in [0, 1] builds every
        sample with exactly r outliers per side as the training data (merge "before").
      npts: (min, max) points per side.
      inls2d_thres: ground-truth threshold in normalised coordinates.
      seed: seed of the run's one random generator, a legacy `np.random.RandomState`
        drawn in query order: the reference evaluator's global numpy generator after its
        `seed_everything(933)`, so the random subsampling (merge "before" with k > 1, more
        than 1024 points) picks the reference's points.
      batch_size: samples per device batch (at least `topk`: a query's samples share one).
      retrieval_rank: r >= 1 matches each query from its r-th retrieved image on (1: the
        protocol; with topk 1 and r = 2, 3: more (query, image) pairs from few photos).
      buckets: pad sizes of `pad_batch`.
      num_threads: PnP threads.
      ransac: the PnP-RANSAC (`pose.RansacSettings`; default the reference's protocol).
      refinement: None (the protocol) or the guided-matching refinement of every pose
        RANSAC finds (`refinement.GuidedRefinement`; over all of the query's keypoints and
        its merged 3D points).
      recipe: the `InferenceRecipe` the settings came from (`from_recipe`), recorded with
        each run (its topk and merge replaced by the run's); None for settings built
        field by field.
    """

    topk: int = 1
    merge: str = "after"
    outlier_rate: Optional[float] = None
    npts: tuple[int, int] = EVAL_NPTS
    inls2d_thres: float = 0.001
    seed: int = EVAL_SEED
    batch_size: int = 4
    retrieval_rank: int = 1
    buckets: tuple[int, ...] = DEFAULT_BUCKETS
    num_threads: int = 2
    ransac: RansacSettings = PROTOCOL_RANSAC
    refinement: Optional[refinement_lib.GuidedRefinement] = None
    recipe: Optional[InferenceRecipe] = None

    @classmethod
    def from_recipe(cls, recipe: InferenceRecipe, **fields) -> "RunSettings":
        """The settings of `recipe` (top-k, merge, RANSAC, refinement, point budget);
        `fields` sets the others (batch size, threads, retrieval rank, seed, ...)."""
        return cls(topk=recipe.topk, merge=recipe.merge, npts=(EVAL_NPTS[0], recipe.max_points),
                   ransac=recipe.ransac(), refinement=solve_lib.refinement_of(recipe),
                   recipe=recipe, **fields)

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
        if self.retrieval_rank < 1:
            raise ValueError(f"RunSettings: retrieval_rank={self.retrieval_rank}: expected >= 1")
        if self.batch_size < 1 or self.num_threads < 1:
            raise ValueError(f"RunSettings: batch_size={self.batch_size}, num_threads="
                             f"{self.num_threads}: expected >= 1")

    @property
    def capacity(self) -> int:
        """Samples per padded batch."""
        return max(self.batch_size, self.topk if self.merge != "before" else 1)


# ----------------------------------------------------------------------------- queries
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
                ranked = from_retrieval_rank(scene, query_id, settings.retrieval_rank)
                built = build_sample(ranked, query_id, topk=settings.topk,
                                     merge="before" if settings.merge == "before" else "after",
                                     npts=settings.npts, outlier_rate=outlier_rate,
                                     inls2d_thres=settings.inls2d_thres, rng=rng)
            except BadSampleError as err:
                yield QueryItem(scene.name, name, [], error=str(err))
                continue
            samples = built if isinstance(built, list) else [built]
            item = QueryItem(scene.name, name, samples)
            if with_descriptors:
                pairs = [_sample_descriptors(ranked, query_id, sample) for sample in samples]
                item.desc2d = [pair[0] for pair in pairs]
                item.desc3d = [pair[1] for pair in pairs]
            yield item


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
    sets: list[solve_lib.MatchSet]   # the match sets to solve (`solve.match_sets`)
    merge: str = "after"

    @property
    def est_i3d(self) -> np.ndarray:
        """The first set's pairs, row-major (the order RANSAC sees): the merged cells."""
        return self.sets[0].point_rows

    @property
    def est_i2d(self) -> np.ndarray:
        return self.sets[0].keypoints

    @property
    def candidates(self) -> Optional[list[tuple[str, np.ndarray, np.ndarray]]]:
        """Merge "best": the candidate sets as (label, est_i3d, est_i2d); None otherwise."""
        if self.merge != merging.BEST:
            return None
        return [(match_set.label, match_set.point_rows, match_set.keypoints)
                for match_set in self.sets]


def merge_query_matches(item: QueryItem, accepted: Sequence[np.ndarray],
                        scores: Sequence[np.ndarray], merge: str) -> _QueryMatches:
    """Merges the per-sample matches of one query onto its merged 3D points (`merging`).

    Args:
      item: the query's samples (all with the same keypoints, in the same order).
      accepted, scores: per sample, (N_i, M) accepted cells and their scores.
      merge: "before": one sample, its accepted cells are the matches. "after" /
        "mutual" / "best": the accepted cells' scores merged over the union of the
        samples' points, the sets of `solve.match_sets`.
    """
    samples = item.samples
    first = samples[0]
    merging.check_merge(merge)
    merged = [first] if merge == "before" else samples
    for sample in samples:
        if sample.num_2d != first.num_2d or not np.array_equal(sample.pts2d, first.pts2d):
            raise ValueError(f"{item.scene}/{item.name}: the samples of a query must share "
                             "their keypoints")
    point_ids, rows, world = solve_lib.merged_points(
        [sample.point_ids for sample in merged], [sample.pts3d_world for sample in merged])
    gt = np.zeros((len(point_ids), first.num_2d), bool)
    for sample, sample_rows in zip(merged, rows):
        gt[sample_rows] |= sample.matches_bin[:-1, :-1]
    if merge == "before":
        sets = [solve_lib.MatchSet.of_cells("", (0,), accepted[0])]
    else:
        accepted_scores = [np.where(cells, values, 0.0)
                           for cells, values in zip(accepted, scores)]
        sets = solve_lib.match_sets(rows, accepted_scores, len(point_ids), merge)
    gt_i3d, gt_i2d = np.nonzero(gt)
    return _QueryMatches(item=item, pts2d=first.pts2d, pts2d_pix=first.pts2d_pix,
                         pts3d_world=world, K=first.K, R=first.R, t=first.t,
                         gt_i3d=gt_i3d, gt_i2d=gt_i2d, sets=sets, merge=merge)


def _num_correct(query: _QueryMatches, est_i3d: np.ndarray, est_i2d: np.ndarray) -> int:
    """How many of the pairs (est_i3d, est_i2d) are ground-truth pairs."""
    num_2d = len(query.pts2d)
    return int(np.isin(est_i3d * num_2d + est_i2d, query.gt_i3d * num_2d + query.gt_i2d).sum())


def score_query(query: _QueryMatches, match_ms: float,
                ransac: RansacSettings = PROTOCOL_RANSAC,
                refinement: Optional[refinement_lib.GuidedRefinement] = None) -> dict:
    """The solve path (`solve.solve`, every pose scored: no acceptance rule) and the
    per-query record of `metrics`.

    With merge "best" every candidate set is solved and the pose with the most inliers is
    kept (`pose_from`: its label, "" when none gave a pose; n_matches / n_correct /
    n_inliers are its set's). With `refinement` the pose is refined by guided matching
    over all of the query's keypoints and merged points (n_support: the pairs it
    explains), its time apart.
    """
    solution = solve_lib.solve(query.pts2d, query.pts3d_world, query.sets, ransac, refinement)
    timings = {"match": match_ms, "pnp_ransac": solution.pnp_ms}
    if solution.refinement_ms is not None:
        timings["refinement"] = solution.refinement_ms
    i3d, i2d = solution.point_rows, solution.keypoint_index
    record = dict(name=query.item.name, scene=query.item.scene, success=solution.success,
                  R_err=None, t_err=None, reproj_err_px=math.inf,
                  n2d=len(query.pts2d), n3d=len(query.pts3d_world), n_gt=len(query.gt_i3d),
                  n_matches=len(i3d), n_correct=_num_correct(query, i3d, i2d),
                  n_inliers=solution.num_inliers, reason=solution.reason, time_ms=timings,
                  n_images=1 if query.merge == "before" else len(query.item.samples))
    if query.merge == merging.BEST:
        record["pose_from"] = solution.label if solution.chosen >= 0 else ""
    if solution.num_support is not None:
        record["n_support"] = solution.num_support
    if solution.success:
        R, t = solution.R, solution.t
        record["R_err"] = float(metrics.rotation_error_deg(query.R, R))
        record["t_err"] = float(metrics.translation_error(query.t, t))
        record["reproj_err_px"] = metrics.mean_reprojection_error_px(
            query.pts2d_pix[query.gt_i2d], query.pts3d_world[query.gt_i3d], query.K, R, t)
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


def matched_batches(matcher, dataset: Dataset, settings: RunSettings,
                    stage_times: Optional[list] = None
                    ) -> Iterator[tuple[list[QueryItem], list[_QueryMatches], float]]:
    """Every query of `dataset` matched by `matcher`, a padded batch at a time: per batch,
    the queries whose sample could not be built, the others' merged matches
    (`merge_query_matches`) and the matcher's wall time in ms. With `stage_times`, the
    network's four stages of the first TIMING_BATCHES batches are timed into it, as
    (queries, times) pairs."""
    items = iter_queries(dataset, settings, with_descriptors=matcher.needs_descriptors)
    for group in _batches(items, settings.capacity):
        unbuilt = [item for item in group if not item.samples]
        group = [item for item in group if item.samples]
        if not group:
            yield unbuilt, [], 0.0
            continue
        batch = _pad_group(group, settings, matcher.needs_descriptors)
        if stage_times is not None and matcher.network and len(stage_times) < TIMING_BATCHES:
            stage_times.append((len(group), matcher.time_stages(batch)))
        start = time.perf_counter()
        accepted, scores = matcher.match(batch)
        elapsed_ms = 1000.0 * (time.perf_counter() - start)
        merged, slot = [], 0
        for item in group:
            cells, values = [], []
            for sample in item.samples:
                cells.append(accepted[slot, :sample.num_3d, :sample.num_2d])
                values.append(scores[slot, :sample.num_3d, :sample.num_2d])
                slot += 1
            merged.append(merge_query_matches(item, cells, values, settings.merge))
        yield unbuilt, merged, elapsed_ms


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
    bar = tqdm(total=dataset.num_queries, disable=not progress, unit="query",
               desc=f"{matcher.label} top{settings.topk} {settings.merge}", leave=False)
    with concurrent.futures.ThreadPoolExecutor(settings.num_threads,
                                               thread_name_prefix="pnp") as pool:
        futures = []
        for unbuilt, merged, elapsed_ms in matched_batches(matcher, dataset, settings,
                                                           stage_times):
            failures += unbuilt
            if merged:
                match_ms_total += elapsed_ms
                matched_queries += len(merged)
                futures += [pool.submit(score_query, query, elapsed_ms / len(merged),
                                        settings.ransac, settings.refinement)
                            for query in merged]
            bar.update(len(unbuilt) + len(merged))
        for future in futures:
            records.append(future.result())
    bar.close()

    summary = metrics.summarize(records, n_queries=len(records) + len(failures))
    pnp = [record["time_ms"]["pnp_ransac"] for record in records]
    stages_ms = {"pnp_ransac": float(np.mean(pnp)) if pnp else None}
    refine_ms = [record["time_ms"]["refinement"] for record in records
                 if "refinement" in record["time_ms"]]
    if refine_ms:
        stages_ms["refinement"] = float(np.mean(refine_ms))
    if stage_times:
        queries = sum(count for count, _ in stage_times)
        for stage in stage_times[0][1]:
            stages_ms[stage] = sum(times[stage] for _, times in stage_times) / queries
    return {
        "checkpoint": matcher.label,
        "dataset": dataset.name,
        "topk": settings.topk,
        "merge": settings.merge,
        "retrieval_rank": settings.retrieval_rank,
        "ransac": settings.ransac.options(),
        "pose_refinement": (settings.refinement.options() if settings.refinement is not None
                            else None),
        "outlier_rate": settings.outlier_rate,
        "or_threshold": getattr(matcher, "threshold", None),
        "query_rolls_deg": list(getattr(matcher, "query_rolls_deg", ())),
        "prune_query": int(getattr(matcher, "prune_query", 0)),
        "precision": matcher.config.compute_dtype if matcher.network else None,
        "recipe": (dataclasses.replace(settings.recipe, topk=settings.topk,
                                       merge=settings.merge).resolved().to_dict()
                   if settings.recipe is not None else None),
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
        "mean_correct_matches": (float(np.mean([r["n_correct"] for r in records]))
                                 if records else None),
        "ms_per_query": match_ms_total / matched_queries if matched_queries else None,
        "stages_ms": stages_ms,
        "timing_method": TIMING_METHOD,
        "per_scene": metrics.per_scene_medians(records) if records else {},
        "unbuilt_queries": [{"scene": item.scene, "name": item.name, "error": item.error}
                            for item in failures],
        "per_query": [{"scene": r["scene"], "name": r["name"], "success": r["success"],
                       "R_err": _json_float(r["R_err"]), "t_err": _json_float(r["t_err"]),
                       "reproj_err_px": _json_float(r["reproj_err_px"]), "n2d": r["n2d"],
                       "n3d": r["n3d"], "n_gt": r["n_gt"], "n_matches": r["n_matches"],
                       "n_correct": r["n_correct"], "n_inliers": r["n_inliers"],
                       "n_images": r["n_images"],
                       **({"pose_from": r["pose_from"]} if "pose_from" in r else {}),
                       **({"n_support": r["n_support"]} if "n_support" in r else {})}
                      for r in records],
    }


# ----------------------------------------------------------------------------- benchmark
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
