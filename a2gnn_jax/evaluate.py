"""Localisation benchmark of A2-GNN / GoMatch checkpoints (the reference's benchmark protocol).

    python evaluate.py --checkpoint CKPT [--checkpoint CKPT2 ...] --data DATASET
        [--recipe reference|default|accurate] [--topk 1 10] [--merge after|mutual|before|best]
        [--retrieval-rank 1] [--outlier-rates 0 0.25 0.5 0.75 1]
        [--match-threshold 0.5] [--pose-solver ap3p|colmap|poselib] [--ransac-iterations N]
        [--refine-pose | --no-refine-pose] [--query-rolls DEG ...] [--prune-query K]
        [--fallback-checkpoint CKPT0] [--oracle] [--sift] [--out DIR] [--overwrite]

(The same command as `python -m a2gnn_jax.evaluate` and the `a2gnn-evaluate` entry point,
which look for the shipped weights in the repository's weights/.)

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
`--oracle` / `--sift` ask for them alone; every row is solved by the same recipe.
`--fallback-checkpoint CKPT0` adds a row per checkpoint scored with CKPT0 as its fallback
(`localize`'s rule for a map's fine-tuned weights: `evaluation.fallback`). Writes
results.json (each run with its resolved recipe), results.md and PNG plots under --out
(refusing existing results unless --overwrite) and prints the table.

With no arguments: the shipped weights (weights/a2gnn/, and weights/gomatch/ if present)
on the demo scene, top-1, with the oracle and SIFT rows beside them.
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

from a2gnn_jax import cli, compilation_cache, evaluation
from a2gnn_jax.inference import database_cache

# The shipped weights live in the repository (a source checkout or an editable install),
# wherever the command is run from; the top-level evaluate.py passes its own folder's.
WEIGHTS_ROOT = pathlib.Path(__file__).resolve().parents[1] / "weights"
SHIPPED_NAMES = ("a2gnn", "gomatch")
SHIPPED_SYNTHETIC_QUERIES = 6


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", action="append", default=[],
                        help="orbax directory or reference .ckpt (repeatable)")
    parser.add_argument("--fallback-checkpoint", type=pathlib.Path, default=None,
                        metavar="CKPT",
                        help="also score each --checkpoint with CKPT as its fallback, the "
                             "way localize uses a map's fine-tuned weights and the weights "
                             "they started from: where a checkpoint's pose would be refused "
                             "by the recipe's acceptance rule, CKPT's is taken when it has "
                             "more RANSAC inliers (an extra row per checkpoint; CKPT's own "
                             "row comes with it)")
    parser.add_argument("--data", help="released-format folder with datasets.yml, 'demo' (the "
                                       "real scene shipped with the package) or 'synthetic'")
    parser.add_argument("--dataset-entry", help="datasets.yml entry (when it has several)")
    parser.add_argument("--split", default="test")
    cli.add_recipe_arguments(parser, default_recipe="reference", topk_nargs="+")
    parser.add_argument("--retrieval-rank", type=cli.positive_int, default=1, metavar="R",
                        help="match each query from its R-th retrieved database image on "
                             "(default 1, the protocol; with --topk 1, R = 2, 3 give more "
                             "(query, image) pairs from scenes of few photos)")
    parser.add_argument("--outlier-rates", type=cli.unit_interval, nargs="*", default=[])
    parser.add_argument("--oracle", action="store_true", help="evaluate ground-truth matches")
    parser.add_argument("--sift", action="store_true", help="evaluate SIFT mutual nearest neighbours")
    parser.add_argument("--no-baselines", action="store_true",
                        help="with checkpoints, do not add the oracle / SIFT rows")
    parser.add_argument("--synthetic-queries", type=cli.positive_int,
                        default=SHIPPED_SYNTHETIC_QUERIES)
    parser.add_argument("--seed", type=cli.seed, default=None,
                        help="sampling seed (default 933 as the reference evaluator)")
    parser.add_argument("--batch-size", type=cli.positive_int, default=4)
    parser.add_argument("--threads", type=cli.positive_int, default=2, help="PnP-RANSAC threads")
    parser.add_argument("--out", type=pathlib.Path, default=None)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--database-cache", type=pathlib.Path, default=None, metavar="DIR",
                        help="keep the database images' part of the network (per checkpoint, "
                             "precision and image data) in DIR and reuse it (default: none)")
    args = parser.parse_args(argv)
    if args.max_position_uncertainty is not None:
        parser.error("--max-position-uncertainty: localize's rule alone (it refuses poses "
                     "from their standard errors); evaluate.py scores every pose, as the "
                     "protocol does")
    args.inference = cli.recipe_from_args(parser, args)
    args.topks = args.topk or [args.inference.topk]
    return args


def shipped_args(weights_root: pathlib.Path = WEIGHTS_ROOT) -> list[str]:
    """The no-argument run: shipped weights on the demo scene, with the baselines."""
    shipped = [weights_root / name for name in SHIPPED_NAMES]
    if not shipped[0].is_dir():
        print(f"error: no shipped weights at {shipped[0]} (train with "
              "`python train.py --config ...` and save the parameters there)", file=sys.stderr)
        raise SystemExit(2)
    argv = []
    for weights in shipped:
        if weights.is_dir():
            argv += ["--checkpoint", str(weights)]
    return argv + ["--data", "demo", "--topk", "1"]


def check_retrieval_rank(dataset, rank: int) -> None:
    """Refuses a `--retrieval-rank` past every query's retrieval list (each query would
    fail alike) before any query runs."""
    lengths = [0 if scene.images[query].topk is None else len(scene.images[query].topk)
               for scene in dataset.scenes for query in scene.query_ids]
    if rank > 1 and lengths and rank > max(lengths):
        raise ValueError(f"--retrieval-rank {rank}: the queries of {dataset.name} retrieve at "
                         f"most {max(lengths)} database images each")


def fallback_runs(runs: list[dict], primaries: list[str], fallback: str) -> list[dict]:
    """Each primary checkpoint's runs combined with the fallback's run of the same
    top-k (`evaluation.fallback_run`)."""
    by_topk = {run["topk"]: run for run in runs if run["checkpoint"] == fallback}
    return [evaluation.fallback_run(run, by_topk[run["topk"]]) for label in primaries
            for run in runs if run["checkpoint"] == label]


def run(argv, weights_root: pathlib.Path = WEIGHTS_ROOT) -> int:
    """The benchmark of `argv` (no arguments: `shipped_args(weights_root)`)."""
    args = parse_args(argv if argv else shipped_args(weights_root))
    compilation_cache.enable()
    if not args.data:
        print("error: --data is required (a released-format folder, 'demo' or 'synthetic')",
              file=sys.stderr)
        return 2
    if not (args.checkpoint or args.oracle or args.sift):
        print("error: give --checkpoint, --oracle or --sift", file=sys.stderr)
        return 2

    recipe = args.inference
    # Every argument and the output folder are checked before the first query runs.
    out_dir = evaluation.check_output_dir(args.out or evaluation.default_out_dir(),
                                          args.overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.data == "demo":
        dataset = evaluation.demo_dataset()
    elif args.data == "synthetic":
        dataset = evaluation.synthetic_dataset(args.synthetic_queries, seed=0)
    else:
        dataset = evaluation.load_released_dataset(args.data, args.split, args.dataset_entry)
    check_retrieval_rank(dataset, args.retrieval_rank)

    if args.fallback_checkpoint is not None and not args.checkpoint:
        print("error: --fallback-checkpoint needs a --checkpoint to fall back from",
              file=sys.stderr)
        return 2
    fallback = args.fallback_checkpoint
    scored = list(args.checkpoint)
    if fallback is not None and all(str(fallback) != str(path) for path in scored):
        scored.append(fallback)
    matchers = []
    caches = []
    labels = {}
    for checkpoint in scored:
        params, config = evaluation.load_checkpoint(checkpoint, recipe.precision)
        cache = None
        if args.database_cache is not None:
            cache, cache_path, status = database_cache.open_in_folder(
                args.database_cache, params, config)
            caches.append((cache, cache_path))
            print(status)
        label = str(checkpoint) + ("" if recipe.precision == "float32" else f" [{recipe.precision}]")
        labels[str(checkpoint)] = label
        matchers.append(evaluation.NetworkMatcher.from_recipe(params, config, recipe, label,
                                                              database_cache=cache))
    baselines = bool(args.checkpoint) and not args.no_baselines
    if args.oracle or baselines:
        matchers.append(evaluation.OracleMatcher())
    if args.sift or baselines:
        if dataset.has_descriptors:
            matchers.append(evaluation.DescriptorMatcher())
        elif args.sift:
            print(f"error: --sift: dataset {dataset.name} has no descriptors", file=sys.stderr)
            return 2

    settings = evaluation.RunSettings.from_recipe(
        recipe, batch_size=args.batch_size, num_threads=args.threads,
        retrieval_rank=args.retrieval_rank)
    if args.seed is not None:
        settings = dataclasses.replace(settings, seed=args.seed)
    # Each finished run is written at once (a later failure keeps it); plots at the end.
    results = evaluation.run_benchmark(
        matchers, dataset, topks=args.topks, merge=recipe.merge,
        outlier_rates=args.outlier_rates, settings=settings, progress=not args.no_progress,
        on_run=lambda so_far: evaluation.write_results(so_far, out_dir, overwrite=True,
                                                       plots=False))
    if fallback is not None:
        results["runs"] += fallback_runs(results["runs"], [labels[str(path)] for path in
                                                           args.checkpoint
                                                           if str(path) != str(fallback)],
                                         labels[str(fallback)])
    paths = evaluation.write_results(results, out_dir, overwrite=True)
    for cache, cache_path in caches:
        cache.save(cache_path)
        print(f"database cache {cache_path}: {len(cache.used)} images, {cache.nbytes / 1e6:.1f} MB "
              f"({cache.computed} computed in this run)")
    print(f"dataset {dataset.name}: {dataset.num_queries} queries")
    print(evaluation.results_table(results))
    print(f"\n{evaluation.TIMING_METHOD}")
    print("wrote " + ", ".join(str(path) for path in paths))
    return 0


@cli.tool
def main(argv=None) -> int:
    return run(sys.argv[1:] if argv is None else list(argv))


if __name__ == "__main__":
    raise SystemExit(main())
