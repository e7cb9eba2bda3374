"""One table over several `evaluate.py` outputs: AUC per scene, mean over scenes, pooled.

    python scripts/pool_results.py OUT_DIR [OUT_DIR ...] [--label NAME=CHECKPOINT ...]
        [--pool-ranks]

Reads each OUT_DIR/results.json and prints a markdown table, one row per (matcher, top-k,
merge: a top-k run merged other than "after" is shown as "NAME (merge M)"):
AUC@1/5/10 px on each scene, their mean over scenes (the headline figure of
docs/results.md) and the AUC of all queries pooled (what training validation ranks
checkpoints by). Rows of several folders with the same checkpoint name and top-k merge;
a scene met twice for the same row (the oracle / SIFT rows of every folder) counts once.
Runs of `evaluate.py --pose-solver` other than the protocol's get rows "NAME (RANSAC
colmap 10000)", runs of `evaluate.py --query-rolls` rows "NAME (rolls -12/0/12)"; runs of
`evaluate.py --retrieval-rank R` (R > 1) rows "NAME (from rank R)";
`--pool-ranks` pools every rank of a scene into one row instead (more (query, image)
pairs per scene: the lower-noise figure that `configs/real_a2gnn.yaml` validates with).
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
from a2gnn_jax.evaluation.report import passes_label, ransac_label  # noqa: E402


def collect(out_dirs, labels: dict, pool_ranks: bool = False) -> dict:
    """(matcher, topk) -> scene -> retrieval rank -> list of per-query reprojection errors
    (inf = failure)."""
    table: dict = {}
    for out_dir in out_dirs:
        path = pathlib.Path(out_dir) / "results.json"
        if not path.is_file():
            raise SystemExit(f"error: {out_dir}: no results.json (not an evaluate.py --out "
                             "folder)")
        results = json.loads(path.read_text())
        for run in results["runs"]:
            name = labels.get(run["checkpoint"], run["checkpoint"])
            # top-k runs of another merge than the reference's "after" get their own rows.
            if int(run["topk"]) > 1 and run.get("merge", "after") != "after":
                name = f"{name} (merge {run['merge']})"
            if ransac_label(run):
                name = f"{name} (RANSAC {ransac_label(run)})"
            if passes_label(run):
                name = f"{name} ({passes_label(run)})"
            rank = int(run.get("retrieval_rank", 1))
            if rank != 1 and not pool_ranks:
                name = f"{name} (from rank {rank})"
            scenes = table.setdefault((name, int(run["topk"])), {})
            errors: dict = {}
            for record in run["per_query"]:
                error = record["reproj_err_px"] if record["success"] else None
                errors.setdefault(record["scene"], []).append(
                    np.inf if error is None else float(error))
            for scene, values in errors.items():
                # The baselines repeat in every folder of a scene: keep one copy (the
                # reference's AUC depends on the number of queries, not only on the curve).
                scenes.setdefault(scene, {}).setdefault(rank, values)
    return table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dirs", nargs="+")
    parser.add_argument("--label", action="append", default=[],
                        help="NAME=CHECKPOINT: show CHECKPOINT's rows as NAME")
    parser.add_argument("--pool-ranks", action="store_true",
                        help="one row over every retrieval rank of a scene")
    args = parser.parse_args(argv)
    labels = {}
    for item in args.label:
        name, _, checkpoint = item.partition("=")
        labels[checkpoint] = name
    table = {row: {scene: [error for rank in sorted(by_rank) for error in by_rank[rank]]
                   for scene, by_rank in per_scene.items()}
             for row, per_scene in collect(args.out_dirs, labels, args.pool_ranks).items()}
    scenes = sorted({scene for per_scene in table.values() for scene in per_scene})
    fmt = lambda auc: "/".join(f"{value:.1f}" for value in auc)
    print("| matcher | topk | " + " | ".join(scenes) + " | mean over scenes | pooled |")
    print("|---" * (len(scenes) + 4) + "|")
    for (name, topk), per_scene in sorted(table.items(), key=lambda item: (item[0][1], item[0][0])):
        aucs = [metrics.reprojection_auc(per_scene[s]) if s in per_scene else None for s in scenes]
        cells = [fmt(auc) if auc is not None else "-" for auc in aucs]
        if any(auc is None for auc in aucs):      # a scene missing: no summary over scenes
            summary = ["-", "-"]
        else:
            pooled = metrics.reprojection_auc([e for errors in per_scene.values() for e in errors])
            summary = [fmt(np.mean(aucs, axis=0)), fmt(pooled)]
        print(f"| {name} | {topk} | " + " | ".join(cells + summary) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
