"""Top-1 AUC@5 against LO-RANSAC's trial budget and seed, on the same matches.

    python experiments/ransac_budget.py --checkpoint weights/a2gnn \
        --data data/sceaux_castle_val data/british_museum_val data/fox_heldout \
        [--retrieval-ranks 1 2 3] [--query-rolls -12 0 12] [--prune-query 256] \
        [--trials 10000 30000 100000] [--seeds 0 1 2 3 4] [--split test] [--no-refine-pose]

Each dataset is matched once per retrieval rank, every query as `evaluate.py --topk 1`
matches it (the network's passes as asked); then every query's matches are solved with
COLMAP's LO-RANSAC for each trial budget and each seed (`pose.RansacSettings`), and the
pose refined by guided matching as evaluate.py refines it (`--no-refine-pose`: RANSAC's
pose, the session-13 figures). A scene's
figure pools its queries over the ranks (as `scripts/pool_results.py --pool-ranks`); the
printed figure is the mean over the scenes (docs/results.md, "The RANSAC budget, and the seed of the draws"). It separates what
a setting gains from what one seed's draws give: `evaluate.py` solves with seed 0.
"""
from __future__ import annotations

import argparse
import collections
import pathlib
import sys

import numpy as np
from tqdm import tqdm

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax import cli, evaluation, metrics  # noqa: E402
from a2gnn_jax.inference.pose import LO_RANSAC, RansacSettings  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=pathlib.Path)
    parser.add_argument("--data", required=True, nargs="+", type=pathlib.Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--retrieval-ranks", type=cli.positive_int, nargs="+", default=[1])
    cli.add_query_rolls_argument(parser)
    cli.add_prune_query_argument(parser)
    parser.add_argument("--trials", type=cli.positive_int, nargs="+",
                        default=[10000, 30000, 100000])
    parser.add_argument("--seeds", type=cli.seed, nargs="+", default=[0, 1, 2, 3, 4])
    cli.add_refinement_argument(parser)
    return parser.parse_args(argv)


def matched_queries(matcher, dataset, rank: int):
    """Every query of the dataset matched from its rank-th image as evaluate.py matches it
    (`evaluation.matched_batches`): (scene, merged matches) per built query, and (scene,
    name) of the queries whose sample could not be built."""
    matched, unbuilt = [], []
    settings = evaluation.RunSettings(retrieval_rank=rank)
    for failed, merged, _ in evaluation.matched_batches(matcher, dataset, settings):
        unbuilt += [(item.scene, item.name) for item in failed]
        matched += [(query.item.scene, query) for query in merged]
    return matched, unbuilt


def main(argv=None) -> int:
    args = parse_args(argv)
    params, config = evaluation.load_checkpoint(args.checkpoint)
    matcher = evaluation.NetworkMatcher(params, config, label=str(args.checkpoint),
                                        query_rolls_deg=args.query_rolls,
                                        prune_query=args.prune_query)
    queries, unbuilt = [], []
    for folder in args.data:
        dataset = evaluation.load_released_dataset(folder, args.split)
        for rank in args.retrieval_ranks:
            matched, failed = matched_queries(matcher, dataset, rank)
            queries += matched
            unbuilt += failed
    scenes = sorted({scene for scene, _ in queries} | {scene for scene, _ in unbuilt})
    # (trials, seed) -> scene -> per-query records; unbuilt queries count as failures.
    records = collections.defaultdict(lambda: collections.defaultdict(list))
    pnp_ms = collections.defaultdict(list)
    settings = [(trials, seed) for trials in args.trials for seed in args.seeds]
    refinement = cli.refinement_settings(args)
    for trials, seed in tqdm(settings, desc="solving", unit="setting"):
        ransac = RansacSettings("colmap", trials, LO_RANSAC.threshold, LO_RANSAC.confidence,
                                seed=seed)
        for scene, query in queries:
            record = evaluation.score_query(query, 0.0, ransac, refinement)
            records[trials, seed][scene].append(record)
            pnp_ms[trials].append(record["time_ms"]["pnp_ransac"])

    def scene_auc(trials, seed, scene) -> float:
        count = len(records[trials, seed][scene]) + sum(s == scene for s, _ in unbuilt)
        return metrics.summarize(records[trials, seed][scene], n_queries=count)["auc_px"]["5"]

    passes = (f"rolls {'/'.join(f'{a:g}' for a in args.query_rolls)}" if args.query_rolls
              else "one pass") + (f", pruned to {args.prune_query}" if args.prune_query else "")
    passes += ", poses refined" if refinement is not None else ""
    print(f"{args.checkpoint}, top-1, {passes}, ranks {args.retrieval_ranks}, "
          f"{len(queries)} matched queries ({len(unbuilt)} unbuilt), AUC@5 mean over "
          f"{len(scenes)} scenes ({', '.join(scenes)})")
    header = ["trials"] + [f"seed {seed}" for seed in args.seeds] + ["mean", "sd"] + \
        [scene for scene in scenes] + ["PnP ms/query"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for trials in args.trials:
        per_seed = [float(np.mean([scene_auc(trials, seed, scene) for scene in scenes]))
                    for seed in args.seeds]
        per_scene = [float(np.mean([scene_auc(trials, seed, scene) for seed in args.seeds]))
                     for scene in scenes]
        row = [str(trials)] + [f"{value:.1f}" for value in per_seed] + \
            [f"{np.mean(per_seed):.2f}", f"{np.std(per_seed):.2f}"] + \
            [f"{value:.1f}" for value in per_scene] + [f"{np.mean(pnp_ms[trials]):.0f}"]
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
