"""Validation: `validate`: validation loss, classifier precision / recall, and PnP on the
predicted matches (the reference's `match_probs > 0.5` cells) -> reprojection AUC and
pose-error quantiles (`metrics.summarize`); evaluate.py's test-time passes
(`validation_matcher`) and the scene and retrieval rank of each validation sample."""
from __future__ import annotations

import concurrent.futures
import math
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh

from a2gnn_jax import metrics as metrics_lib
from a2gnn_jax.config import ModelConfig
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import RECIPES, InferenceRecipe
from a2gnn_jax.network.model import A2GNN, required_keys
from a2gnn_jax.training.sharding import shard_batch


def _sample_record(batch: Mapping[str, np.ndarray], out: Mapping[str, np.ndarray], b: int,
                   solution: solve.Solution, n_matches: int, scene: str = "val") -> dict:
    n, m = int(batch["mask3d"][b].sum()), int(batch["mask2d"][b].sum())
    gt_i3d, gt_i2d = np.nonzero(batch["matches_bin"][b, :n, :m])
    record = {"name": str(int(batch["index"][b])), "scene": scene, "success": solution.success,
              "R_err": None, "t_err": None, "reproj_err_px": math.inf, "n2d": m, "n3d": n,
              "n_gt": len(gt_i3d), "n_matches": n_matches}
    if solution.success:
        R_gt, t_gt = batch["R"][b], batch["t"][b]
        record["R_err"] = float(metrics_lib.rotation_error_deg(R_gt, solution.R))
        record["t_err"] = float(metrics_lib.translation_error(t_gt, solution.t))
        if len(gt_i3d):
            record["reproj_err_px"] = metrics_lib.mean_reprojection_error_px(
                batch["pts2d_pix"][b, gt_i2d], batch["pts3d_world"][b, gt_i3d],
                batch["K"][b], solution.R, solution.t)
    return record


def _accepted_matches(out: Mapping[str, np.ndarray], b: int) -> tuple[np.ndarray, np.ndarray]:
    """(i3d, i2d) of the accepted pairs, row-major over (3D, 2D) as the reference's
    `torch.where` (RANSAC's sampling depends on the order)."""
    keep = out["accepted"][b]
    i3d, i2d = out["pair_i3d"][b][keep], out["pair_i2d"][b][keep]
    order = np.lexsort((i2d, i3d))
    return i3d[order], i2d[order]


def validation_matcher(model_config: ModelConfig, rolls_deg: Sequence[float] = (),
                       prune_query: int = 0) -> Optional[Callable[[Any, Mapping], np.ndarray]]:
    """Validation's test-time passes as evaluate.py runs them (`evaluation.match_with_rolls`:
    one pass per roll angle, each followed by one on the query pruned to `prune_query`
    keypoints, the accepted cells united): `(params, host batch) -> (B, N, M)` accepted
    cells. None when neither is asked for: validation then takes the eval step's pairs."""
    if not rolls_deg and not prune_query:
        return None
    # Deferred: the evaluation package (tables, plots) loads only when validation needs it.
    from a2gnn_jax.evaluation.matchers import match_with_rolls
    module = A2GNN(model_config)
    keys = required_keys(model_config)
    forward = jax.jit(lambda params, inputs: match_with_rolls(
        module, params, inputs, None, tuple(rolls_deg), model_config.match_threshold,
        prune_query)[0])

    def accepted_cells(params, batch: Mapping) -> np.ndarray:
        return np.asarray(forward(params, {key: np.asarray(batch[key]) for key in keys}))

    return accepted_cells


def validate(eval_step: Callable, params: Any, batches: Iterable[Mapping[str, np.ndarray]],
             mesh: Mesh, pose_threads: int = 2,
             scene_of: Optional[Callable[[int], str]] = None,
             rank_of: Optional[Callable[[int], int]] = None,
             recipe: InferenceRecipe = RECIPES["reference"],
             matcher: Optional[Callable[[Any, Mapping], np.ndarray]] = None) -> dict:
    """Validation metrics over padded host batches (with `pts2d_pix`, `K`, `index`).

    Returns val_loss, val_loss_m, val_loss_or, val_cls_precision, val_cls_recall (means
    over the samples with a finite loss), val_auc_{1,5,10}px (percent), val_R_err_q{25,
    50,75} (deg), val_t_err_q{25,50,75}, val_failed, val_n_queries, val_n_nonfinite,
    val_match_precision (the share of accepted matches that are ground-truth pairs; per
    scene as val_match_precision_<scene> with two or more scenes).
    With `scene_of` (sample index -> validation scene) naming two or more scenes, also
    val_auc_5px_<scene> per scene and val_scene_mean_auc_5px, their mean (every scene
    counts the same, however many queries it has). With `rank_of` (sample index -> the
    retrieval rank of its entry) giving ranks above 1, also val_protocol_auc_5px_<scene>
    and val_protocol_scene_mean_auc_5px over the rank-1 samples alone (evaluate.py's
    top-1 protocol). `recipe`: the poses are solved by the one solve path
    (`inference.solve`) with its PnP-RANSAC (`TrainConfig.validation_inference`), every
    pose scored, unrefined unless the recipe refines. `matcher`
    (`validation_matcher`: evaluate.py's --query-rolls / --prune-query): the matches are
    its accepted cells instead of the eval step's pairs; the losses and classifier
    figures stay the plain pass's; PnP runs on the original bearing vectors.
    """
    sums = {key: 0.0 for key in ("loss", "loss_m", "loss_or", "cls_precision", "cls_recall")}
    n_finite = n_nonfinite = 0
    futures = []
    ransac, refinement = recipe.ransac(), solve.refinement_of(recipe)
    with concurrent.futures.ThreadPoolExecutor(pose_threads, thread_name_prefix="pnp") as pool:
        for batch in batches:
            out = jax.device_get(eval_step(params, shard_batch(batch, mesh)))
            cells = None if matcher is None else matcher(params, batch)
            valid = np.asarray(batch["sample_valid"], bool)
            finite = np.asarray(out["finite"], bool)
            for key in sums:
                sums[key] += float(np.sum(np.where(finite, out[key], 0.0)))
            n_finite += int(finite.sum())
            n_nonfinite += int((valid & ~finite).sum())
            for b in np.flatnonzero(valid):
                if cells is None:
                    n_pad, m_pad = np.shape(batch["matches_bin"])[1:]
                    sample_cells = np.zeros((n_pad - 1, m_pad - 1), bool)
                    sample_cells[_accepted_matches(out, b)] = True
                else:
                    sample_cells = np.asarray(cells[b], bool)
                i3d, i2d = np.nonzero(sample_cells)   # row-major: the order RANSAC sees
                n_correct = int(np.asarray(batch["matches_bin"])[b, i3d, i2d].sum())
                future = pool.submit(solve.solve, batch["pts2d"][b], batch["pts3d_world"][b],
                                     [solve.MatchSet.of_cells("", (0,), sample_cells)], ransac, refinement)
                futures.append((batch, out, b, future, len(i3d), n_correct))
        records = [dict(_sample_record(batch, out, b, future.result(), n_matches,
                                       scene_of(int(batch["index"][b])) if scene_of else "val"),
                        n_correct=n_correct)
                   for batch, out, b, future, n_matches, n_correct in futures]
        ranks = [rank_of(int(batch["index"][b])) if rank_of else 1
                 for batch, _, b, *_ in futures]
    row = {f"val_{key}": value / max(n_finite, 1) for key, value in sums.items()}
    if n_finite == 0:
        row["val_loss"] = math.inf
    summary = metrics_lib.summarize(records)
    for threshold, value in summary["auc_px"].items():
        row[f"val_auc_{threshold}px"] = value
    for name, key in (("R_err", "rot_err_deg_q"), ("t_err", "trans_err_q")):
        for quantile, value in zip((25, 50, 75), summary[key]):
            row[f"val_{name}_q{quantile}"] = value
    row.update(val_failed=summary["failed"], val_n_queries=summary["n_queries"],
               val_n_nonfinite=n_nonfinite)
    scenes = sorted({record["scene"] for record in records})

    def match_precision(chosen: list) -> float:
        # Accepted matches that are ground-truth pairs: what RANSAC has to work with,
        # steadier than the AUC, which turns on a few queries.
        return (sum(r["n_correct"] for r in chosen) / max(sum(r["n_matches"] for r in chosen), 1))

    def per_scene_auc(prefix: str, chosen: list) -> None:
        aucs = [metrics_lib.summarize([r for r in chosen if r["scene"] == scene])[
            "auc_px"]["5"] for scene in scenes]
        row.update({f"{prefix}auc_5px_{scene}": value for scene, value in zip(scenes, aucs)})
        row[f"{prefix}scene_mean_auc_5px"] = float(np.mean(aucs))

    row["val_match_precision"] = match_precision(records)
    if len(scenes) > 1:
        row.update({f"val_match_precision_{scene}": match_precision(
            [r for r in records if r["scene"] == scene]) for scene in scenes})
        per_scene_auc("val_", records)
    if any(rank > 1 for rank in ranks):
        per_scene_auc("val_protocol_",
                      [record for record, rank in zip(records, ranks) if rank == 1])
    return row


def validation_scene_names(source, source_configs: Sequence) -> Callable[[int], str]:
    """Sample index of the validation source -> the name of its `data.val` entry: its
    `name` where set (entries sharing a name pool into one scene), else its dataset (or
    "synthetic") with the entry's position appended where such names repeat."""
    defaults = [config.dataset or config.kind for config in source_configs]
    unnamed = [default for config, default in zip(source_configs, defaults) if not config.name]
    names = [config.name or (f"{default}{position}" if unnamed.count(default) > 1
                             else default)
             for position, (config, default) in enumerate(zip(source_configs, defaults))]
    return _per_entry(source, names)


def validation_ranks(source, source_configs: Sequence) -> Callable[[int], int]:
    """Sample index of the validation source -> the retrieval rank of its `data.val` entry."""
    return _per_entry(source, [config.retrieval_rank for config in source_configs])


def _per_entry(source, values: Sequence) -> Callable[[int], Any]:
    """Sample index -> the value of the `data.val` entry it comes from (a single entry's
    source has no `locate`)."""
    if not hasattr(source, "locate"):
        return lambda index: values[0]
    return lambda index: values[source.locate(index)[0]]
