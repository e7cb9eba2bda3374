"""The scenes kept apart from the project: AUC per scene, per kind of scene, mean over
scenes and pooled over queries, with a bootstrap interval for the pooled AUC.

    python experiments/kept_apart.py OUT_DIR [OUT_DIR ...] [--kind SCENE=KIND ...]
        [--label NAME=CHECKPOINT ...] [--threshold 5] [--resamples 10000] [--seed 0]
        [--scene-px PX] [--pool-folds]

Reads each OUT_DIR/results.json that `evaluate.py` wrote and prints three markdown
tables, one row per (recipe, matcher, top-k; a top-k run merged other than "after"
shows its merge):

1. AUC@1/5/10 px on each scene (`--scene-px PX`: the AUC@PX only);
2. AUC@1/5/10 as the mean over scenes and over all queries pooled, and the pooled
   AUC@`--threshold` with its bootstrap interval: the queries of every scene pooled,
   drawn `--resamples` times with replacement (as many as there are), the AUC of each
   draw, and the 2.5th and 97.5th percentiles of those AUCs (`--confidence`);
3. AUC@1/5/10 per kind of scene, the queries of the kind's scenes pooled (`--scene-px`
   as in 1).

A row lacking a scene the others have shows "-" there and no summary. A (row, scene)
met in two folders is refused (the same scene counted twice would weigh it double).
Kinds default to those of the scenes kept apart (docs/results.md, "Scenes kept apart");
a scene without one is "other".
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax import metrics  # noqa: E402

THRESHOLDS_PX = (1.0, 5.0, 10.0)
# The scenes kept apart (../shared/data/<scene>/SOURCE.md says what each shows).
KINDS = {
    "cyprus_arch": "facade / outdoor",
    "kitti_street": "street",
    "reichstag": "internet collection",
    "freiburg_office": "indoor",
    "llff_fern": "indoor",
    "redkitchen": "indoor",
    "palm_desert_drone": "aerial",
}


def row_name(run: dict, labels: dict) -> str:
    """'recipe: matcher' for one run of results.json (merge shown when not "after")."""
    recipe = (run.get("recipe") or {}).get("name") or "(no recipe)"
    matcher = labels.get(run["checkpoint"], run["checkpoint"])
    if int(run["topk"]) > 1 and run.get("merge", "after") != "after":
        matcher = f"{matcher} (merge {run['merge']})"
    return f"{recipe}: {matcher}"


def collect(out_dirs, labels: dict, pool_folds: bool = False) -> dict:
    """(row name, topk) -> scene -> (N,) per-query reprojection errors (inf = failure).

    `pool_folds`: a (row, scene) met in several folders (folds of one scene whose query
    sets are disjoint: experiments/finetune_split.py) gathers their queries instead of
    being refused."""
    table: dict = {}
    seen: dict = {}
    for out_dir in out_dirs:
        path = pathlib.Path(out_dir) / "results.json"
        if not path.is_file():
            raise SystemExit(f"error: {out_dir}: no results.json (not an evaluate.py --out "
                             "folder)")
        try:
            runs = json.loads(path.read_text())["runs"]
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise SystemExit(f"error: {path}: not an evaluate.py results.json ({error})") from None
        for run in runs:
            key = (row_name(run, labels), int(run["topk"]))
            errors: dict = {}
            for record in run["per_query"]:
                error = record["reproj_err_px"] if record["success"] else None
                errors.setdefault(record["scene"], []).append(
                    np.inf if error is None else float(error))
            for scene, values in errors.items():
                if pool_folds and (key, scene) in seen:
                    before = table[key][scene]
                    table[key][scene] = np.concatenate([before, np.asarray(values, np.float64)])
                    continue
                if (key, scene) in seen:
                    raise SystemExit(f"error: {path}: row '{key[0]}' top-{key[1]} on scene "
                                     f"{scene} is also in {seen[key, scene]}")
                seen[key, scene] = path
                table.setdefault(key, {})[scene] = np.asarray(values, dtype=np.float64)
    return table


def bootstrap_interval(errors, threshold: float, resamples: int, seed: int,
                       confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the AUC@threshold over the queries: `resamples`
    draws of len(errors) queries with replacement."""
    errors = np.asarray(errors, dtype=np.float64)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(errors), size=(resamples, len(errors)))
    aucs = np.array([metrics.reprojection_auc(errors[draw], (threshold,))[0] for draw in draws])
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(aucs, [tail, 100.0 - tail])
    return float(low), float(high)


def _fmt(auc) -> str:
    return "/".join(f"{value:.1f}" for value in auc)


def _pair(text: str, flag: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"{flag} {text!r}: expected NAME=VALUE")
    return name, value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dirs", nargs="+", help="evaluate.py --out folders")
    parser.add_argument("--kind", action="append", default=[],
                        type=lambda text: _pair(text, "--kind"),
                        help="SCENE=KIND: the kind of scene SCENE is (default: the kept-apart "
                             "scenes' kinds, else 'other')")
    parser.add_argument("--label", action="append", default=[],
                        type=lambda text: _pair(text, "--label"),
                        help="NAME=CHECKPOINT: show CHECKPOINT's rows as NAME")
    parser.add_argument("--threshold", type=float, default=5.0,
                        help="px of the pooled AUC given an interval (default 5)")
    parser.add_argument("--resamples", type=int, default=10000,
                        help="bootstrap draws (default 10000)")
    parser.add_argument("--confidence", type=float, default=0.95,
                        help="coverage of the interval (default 0.95)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    parser.add_argument("--pool-folds", action="store_true",
                        help="gather a scene's queries met in several folders (folds with "
                             "disjoint queries) instead of refusing them")
    parser.add_argument("--scene-px", type=float, default=None, metavar="PX",
                        help="per-scene and per-kind cells give the AUC at PX px only "
                             "(default: at 1/5/10 px)")
    args = parser.parse_args(argv)
    if not (np.isfinite(args.threshold) and args.threshold > 0):
        parser.error(f"--threshold {args.threshold}: expected a finite number of px > 0")
    if args.resamples < 1:
        parser.error(f"--resamples {args.resamples}: expected an integer >= 1")
    if args.scene_px is not None and not (np.isfinite(args.scene_px) and args.scene_px > 0):
        parser.error(f"--scene-px {args.scene_px}: expected a finite number of px > 0")
    if not 0.0 < args.confidence < 1.0:
        parser.error(f"--confidence {args.confidence}: expected a coverage in (0, 1)")
    labels = {checkpoint: name for name, checkpoint in args.label}
    kinds = dict(KINDS)
    kinds.update(dict(args.kind))

    table = collect(args.out_dirs, labels, args.pool_folds)
    rows = sorted(table, key=lambda key: (key[0].split(":")[0], key[1], key[0]))
    scenes = sorted({scene for per_scene in table.values() for scene in per_scene})
    order = list(dict.fromkeys(list(kinds.values()) + ["other"]))
    kind_names = sorted({kinds.get(scene, "other") for scene in scenes}, key=order.index)
    counts = {scene: max(len(per_scene[scene]) for per_scene in table.values()
                         if scene in per_scene) for scene in scenes}

    scene_px = THRESHOLDS_PX if args.scene_px is None else (args.scene_px,)
    at = "/".join(f"{px:g}" for px in scene_px)
    scene_auc = lambda errors: _fmt(metrics.reprojection_auc(errors, scene_px))
    print(f"AUC@{at} px per scene (queries)\n")
    print("| row | topk | " + " | ".join(f"{s} ({counts[s]})" for s in scenes) + " |")
    print("|---" * (len(scenes) + 2) + "|")
    for key in rows:
        cells = [scene_auc(table[key][s]) if s in table[key] else "-"
                 for s in scenes]
        print(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")

    t = f"{args.threshold:g}"
    print(f"\nMean over scenes and pooled over queries, AUC@1/5/10 px; pooled AUC@{t} with "
          f"its {100 * args.confidence:g} % bootstrap interval ({args.resamples} draws of "
          f"the queries, seed {args.seed})\n")
    print(f"| row | topk | scenes | queries | mean over scenes | pooled | pooled @{t} "
          "interval |")
    print("|---" * 7 + "|")
    for key in rows:
        per_scene = table[key]
        if len(per_scene) < len(scenes):
            print(f"| {key[0]} | {key[1]} | {len(per_scene)} | - | - | - | - |")
            continue
        pooled_errors = np.concatenate([per_scene[s] for s in scenes])
        mean = np.mean([metrics.reprojection_auc(per_scene[s], THRESHOLDS_PX) for s in scenes],
                       axis=0)
        pooled = metrics.reprojection_auc(pooled_errors, THRESHOLDS_PX)
        low, high = bootstrap_interval(pooled_errors, args.threshold, args.resamples,
                                       args.seed, args.confidence)
        print(f"| {key[0]} | {key[1]} | {len(scenes)} | {len(pooled_errors)} | {_fmt(mean)} "
              f"| {_fmt(pooled)} | [{low:.1f}, {high:.1f}] |")

    print(f"\nAUC@{at} px per kind of scene (queries of its scenes pooled)\n")
    members = {kind: [s for s in scenes if kinds.get(s, "other") == kind] for kind in kind_names}
    print("| row | topk | " + " | ".join(
        f"{kind} ({', '.join(members[kind])})" for kind in kind_names) + " |")
    print("|---" * (len(kind_names) + 2) + "|")
    for key in rows:
        cells = []
        for kind in kind_names:
            if all(s in table[key] for s in members[kind]):
                cells.append(scene_auc(np.concatenate([table[key][s] for s in members[kind]])))
            else:
                cells.append("-")
        print(f"| {key[0]} | {key[1]} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
