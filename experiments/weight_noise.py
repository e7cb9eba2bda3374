"""Validation AUC@5 of a checkpoint with random noise added to its weights.

    python experiments/weight_noise.py --checkpoint weights/a2gnn \
        --data data/sceaux_castle_val data/british_museum_val data/fox_heldout \
        [--retrieval-ranks 1 2 3] [--noise 0.02 0.04 0.08] [--seeds 0 1] [--split test]

The spread of the score over weights that differ from a checkpoint by noise alone: the
neighbourhood a fine-tune's checkpoints must be told apart from, and the yardstick for a
trained move (docs/training.md, "What the measurements say about the gap"). Each leaf of the parameters gets Gaussian
noise of `noise` times that leaf's own rms, drawn from `seed`. Scored as training's
validation scores checkpoints (`configs/real_a2gnn.yaml`: one pass per (query, image)
pair, COLMAP LO-RANSAC with 10000 trials, seed 0, no refinement), each scene pooled over
the ranks, the printed figure the mean over the scenes; the first row is the checkpoint
itself.
"""
from __future__ import annotations

import argparse
import collections
import pathlib
import sys
from typing import Any

import jax
import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "experiments"))

from a2gnn_jax import cli, evaluation, metrics  # noqa: E402
from a2gnn_jax.inference.pose import LO_RANSAC  # noqa: E402   # colmap, 10000 trials, seed 0
from ransac_budget import matched_queries  # noqa: E402


def noisy_params(params: Any, noise: float, seed: int) -> Any:
    """`params` with N(0, (noise * rms(leaf))^2) added to every entry of every leaf."""
    leaves, treedef = jax.tree.flatten(params)
    rng = np.random.default_rng(seed)
    noisy = []
    for leaf in leaves:
        leaf = np.asarray(leaf)
        rms = float(np.sqrt(np.mean(np.square(leaf, dtype=np.float64))))
        noisy.append((leaf + noise * rms * rng.standard_normal(leaf.shape)).astype(leaf.dtype))
    return jax.tree.unflatten(treedef, noisy)


def scene_aucs(params, config, datasets, ranks) -> dict[str, float]:
    """AUC@5 per scene of one parameter set, every rank's pairs pooled."""
    matcher = evaluation.NetworkMatcher(params, config, label="noisy")
    records, unbuilt = collections.defaultdict(list), collections.Counter()
    for dataset in datasets:
        for rank in ranks:
            matched, failed = matched_queries(matcher, dataset, rank)
            unbuilt.update(scene for scene, _ in failed)
            for scene, query in matched:
                records[scene].append(evaluation.score_query(query, 0.0, LO_RANSAC))
    return {scene: metrics.summarize(records[scene],
                                     n_queries=len(records[scene]) + unbuilt[scene])["auc_px"]["5"]
            for scene in sorted(set(records) | set(unbuilt))}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=pathlib.Path)
    parser.add_argument("--data", required=True, nargs="+", type=pathlib.Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--retrieval-ranks", type=cli.positive_int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--noise", type=cli.finite_float, nargs="+", default=[0.02, 0.04, 0.08],
                        help="noise per leaf, as a fraction of the leaf's rms")
    parser.add_argument("--seeds", type=cli.seed, nargs="+", default=[0])
    args = parser.parse_args(argv)
    if any(noise <= 0 for noise in args.noise):
        parser.error(f"--noise {args.noise}: expected fractions > 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    params, config = evaluation.load_checkpoint(args.checkpoint)
    datasets = [evaluation.load_released_dataset(folder, args.split) for folder in args.data]
    settings = [(0.0, None)] + [(noise, seed) for noise in args.noise for seed in args.seeds]
    print(f"{args.checkpoint}, one pass, LO-RANSAC 10000, ranks {args.retrieval_ranks}, "
          "AUC@5 mean over scenes")
    for noise, seed in settings:
        moved = params if seed is None else noisy_params(params, noise, seed)
        aucs = scene_aucs(moved, config, datasets, args.retrieval_ranks)
        if noise == 0.0:
            print("| noise | seed | mean | " + " | ".join(aucs) + " |")
            print("|---|---|---|" + "---|" * len(aucs))
        print(f"| {noise:g} | {'' if seed is None else seed} | {np.mean(list(aucs.values())):.1f} | "
              + " | ".join(f"{value:.1f}" for value in aucs.values()) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
