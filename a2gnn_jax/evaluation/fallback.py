"""A checkpoint scored with a fallback checkpoint (`evaluate.py --fallback-checkpoint`):
the rule `localize` applies to a map's fine-tuned weights and the weights they started
from, scored the protocol's way.

    combined = fallback.fallback_run(primary_run, fallback_run)

Both checkpoints are evaluated as usual (one results.json run each, same dataset and
settings); the combined run takes, query by query, the fallback's pose where the first
checkpoint's would be refused by the recipe's acceptance rule and the fallback's has
more RANSAC inliers (`solve.takes_fallback`), and its metrics are computed again from
those records (`metrics.summarize`). Each query's pose depends on that query alone (its
matches and RANSAC's seeded draws), so this is the pose `localize` would report.
"""
from __future__ import annotations

import copy
import math
from typing import Optional

from a2gnn_jax import metrics
from a2gnn_jax.inference import solve
from a2gnn_jax.inference.recipe import InferenceRecipe


def fallback_label(primary: str, fallback: str) -> str:
    """The combined run's `checkpoint` label."""
    return f"{primary} (fallback {fallback})"


def _record(entry: dict) -> dict:
    """A results.json per-query entry as a `metrics` record (None errors back to inf)."""
    record = dict(entry)
    if record.get("reproj_err_px") is None:
        record["reproj_err_px"] = math.inf
    return record


def _recipe_of(run: dict) -> InferenceRecipe:
    if run.get("recipe") is None:
        raise ValueError(f"fallback: run {run.get('checkpoint')!r} records no recipe, whose "
                         f"acceptance rule decides which pose is taken")
    return InferenceRecipe.from_dict(run["recipe"])


def fallback_run(primary: dict, fallback: dict) -> dict:
    """The results.json run of `primary` with `fallback` as its fallback (module doc).

    Args:
      primary, fallback: two runs of `evaluation.evaluate_run` over the same queries with
        the same settings (top-k, merge, recipe), per-query records with `n_images`.
    Returns:
      `primary`'s run dict with the combined per-query records and their metrics; its
      `checkpoint` is `fallback_label(...)`, `fallback` holds the fallback's label and the
      queries it was tried on and taken for; `ms_per_query` adds the fallback's time
      for the queries it was tried on.
    Raises:
      ValueError: the runs differ in their queries or settings.
    """
    for field in ("dataset", "topk", "merge", "retrieval_rank", "recipe", "n_queries"):
        if primary.get(field) != fallback.get(field):
            raise ValueError(f"fallback: runs of {primary['checkpoint']!r} and "
                             f"{fallback['checkpoint']!r} differ in {field} "
                             f"({primary.get(field)!r} against {fallback.get(field)!r})")
    keys = [(entry["scene"], entry["name"]) for entry in primary["per_query"]]
    if keys != [(entry["scene"], entry["name"]) for entry in fallback["per_query"]]:
        raise ValueError(f"fallback: runs of {primary['checkpoint']!r} and "
                         f"{fallback['checkpoint']!r} scored different queries")
    recipe = _recipe_of(primary)
    if any("n_images" not in entry for entry in primary["per_query"]):
        raise ValueError(f"fallback: run {primary['checkpoint']!r} has per-query records "
                         f"without n_images (results of an earlier version): evaluate again")
    entries, tried, taken = [], 0, []
    for first, other in zip(primary["per_query"], fallback["per_query"]):
        refused = not first["success"] or bool(
            recipe.rejects(first["n_inliers"], first["n_matches"], first["n_images"]))
        tried += refused
        if solve.takes_fallback(recipe, first["n_images"], refused, first["n_inliers"],
                                first["n_matches"], other["n_inliers"]):
            entries.append({**other, "weights": "fallback"})
            taken.append(other["name"])
        else:
            entries.append(dict(first))
    records = [_record(entry) for entry in entries]
    summary = metrics.summarize(records, n_queries=primary["n_queries"])
    run = copy.deepcopy(primary)
    run.update({field: summary[field] for field in (
        "n_queries", "failed", "auc_px", "rot_err_deg_q", "trans_err_q", "recall",
        "mean_n2d", "mean_n3d", "mean_gt_matches", "mean_matches")})
    run["mean_correct_matches"] = (sum(entry["n_correct"] for entry in entries) / len(entries)
                                   if entries else None)
    run["checkpoint"] = fallback_label(primary["checkpoint"], fallback["checkpoint"])
    run["fallback"] = {"checkpoint": fallback["checkpoint"], "tried": tried,
                       "taken": taken}
    run["ms_per_query"] = _added_ms(primary, fallback, tried, len(entries))
    run["per_scene"] = metrics.per_scene_medians(records) if records else {}
    run["per_query"] = entries
    return run


def _added_ms(primary: dict, fallback: dict, tried: int, count: int) -> Optional[float]:
    if primary.get("ms_per_query") is None or fallback.get("ms_per_query") is None:
        return None
    return primary["ms_per_query"] + fallback["ms_per_query"] * tried / max(count, 1)
