"""Localisation benchmark of A2-GNN / GoMatch checkpoints (the reference's benchmark protocol).

    python evaluate.py --checkpoint CKPT [--checkpoint CKPT2 ...] --data DATASET
        [--recipe reference|default|accurate] [--topk 1 10] [--merge after|mutual|before|best]
        [--retrieval-rank 1] [--outlier-rates 0 0.25 0.5 0.75 1]
        [--match-threshold 0.5] [--pose-solver ap3p|colmap|poselib] [--ransac-iterations N]
        [--refine-pose | --no-refine-pose] [--query-rolls DEG ...] [--prune-query K]
        [--oracle] [--sift] [--out DIR] [--overwrite]

CKPT: our orbax parameter directory or a reference `.ckpt`. DATASET: a folder in the
released GoMatch format holding its `datasets.yml` (all scenes of `--split`), `demo` (the
real scene shipped with the package: cyprus_arch, 10 photos no training or checkpoint
choice saw, `a2gnn_jax/demo/README.md`) or `synthetic` (the built-in synthetic benchmark). The test-time choices are a named recipe (`a2gnn_jax/inference/recipe.py`),
by default `reference`: the papers' evaluation (top-1, matches merged "after", OpenCV
AP3P PnP-RANSAC with 1000 iterations, no refinement); `--recipe accurate` the best
held-out accuracy (query rolls, pruning, COLMAP's LO-RANSAC with 100000 trials, guided
refinement). Each recipe flag overrides one field; `--topk` may list several runs.
`--match-threshold 0` (alias `--or-threshold`) keeps every mutual-assignment pair (no
outlier rejection).
With checkpoints, an oracle row (ground-truth matches) and, when the dataset has
descriptors, a SIFT mutual-nearest-neighbour row are added (`--no-baselines` drops them);
`--oracle` / `--sift` ask for them alone; every row is solved by the same recipe. Writes
results.json (each run with its resolved recipe), results.md and PNG plots under --out
(refusing existing results unless --overwrite) and prints the table.

With no arguments: the shipped weights (weights/a2gnn/, and weights/gomatch/ if present)
on the demo scene, top-1, with the oracle and SIFT rows beside them.
"""
from __future__ import annotations

import pathlib
import sys

from a2gnn_jax import cli
from a2gnn_jax import evaluate
from a2gnn_jax.evaluate import parse_args  # noqa: F401 (the command's parser)

HERE = pathlib.Path(__file__).resolve().parent   # the shipped weights: HERE / "weights"


def shipped_args() -> list[str]:
    """The no-argument run: the weights beside this file on the demo scene."""
    return evaluate.shipped_args(HERE / "weights")


@cli.tool
def main(argv=None) -> int:
    return evaluate.run(sys.argv[1:] if argv is None else list(argv), HERE / "weights")


if __name__ == "__main__":
    raise SystemExit(main())
