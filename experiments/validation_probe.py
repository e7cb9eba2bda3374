"""Evaluate a checkpoint with one of its inputs changed: the query's colours or its weights.

    python experiments/validation_probe.py --checkpoint weights/a2gnn --out outputs/probe_mean \
        --data data/british_museum_val data/fox_heldout [--colours mean] [--perturb 0.08 \
        --seed 1] [--retrieval-ranks 1 2 3]
    python scripts/pool_results.py outputs/probe_mean/* --pool-ranks

A diagnostic of what a scene's matches depend on (docs/training.md, "What the measurements say about the gap"). Each
dataset is matched at top-1 from each retrieval rank, every query as evaluate.py does,
with COLMAP's LO-RANSAC (10000 trials, the validation's solver), after one change:

    --colours zero       both sides' colours set to 0
    --colours mean       the query's per-channel mean moved to the 3D side's
    --colours mean-std   the query's per-channel mean and spread made the 3D side's
    --colours noise:S    Gaussian noise of std S (in [0, 1] colour units) on every keypoint
    --colours jitter     the colour jitter of a training config (--jitter-config) on every query
    --perturb E          every weight w becomes w (1 + E n), n standard normal (--seed)

The changes touch valid points only (padding stays zero) and clip colours to [-1, 1].
Results go to OUT/<dataset folder>_rank<R>/ as evaluate.py writes them, the row named
by the checkpoint and the change; `scripts/pool_results.py --pool-ranks` over them gives
the validation's figure (configs/real_a2gnn.yaml pools ranks 1-3).
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
from typing import Optional

import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax.data.augment import ColorJitter, jitter_colors  # noqa: E402

COLOUR_CHANGES = ("as-is", "zero", "mean", "mean-std", "jitter", "noise:S")


def parse_colour_change(text: str) -> tuple[str, float]:
    """("noise", S) for "noise:S", else (name, 0.0); raises ValueError on anything else."""
    name, _, value = text.partition(":")
    if name == "noise":
        try:
            sigma = float(value)
        except ValueError:
            sigma = float("nan")
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"--colours {text!r}: noise needs a finite std > 0, e.g. noise:0.03")
        return name, sigma
    if value or name not in COLOUR_CHANGES[:-1]:
        raise ValueError(f"--colours {text!r}: expected one of {', '.join(COLOUR_CHANGES)}")
    return name, 0.0


def _masked_mean_std(colors: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 1, 3) per-sample, per-channel mean and std of the (B, n, 3) colours over the
    valid points of the (B, n) mask (0 for a sample without one)."""
    weight = mask[..., None].astype(np.float64)
    count = np.maximum(weight.sum(axis=1, keepdims=True), 1.0)
    mean = (colors * weight).sum(axis=1, keepdims=True) / count
    var = (((colors - mean) ** 2) * weight).sum(axis=1, keepdims=True) / count
    return mean, np.sqrt(var)


def change_colours(batch: dict, change: tuple[str, float], rng: np.random.Generator,
                   jitter: Optional[ColorJitter] = None) -> dict:
    """A copy of a padded batch (`data.batching.pad_batch`) with its colours changed.

    `color2d` (B, M, 3) and `color3d` (B, N, 3) in [-1, 1] with `mask2d` (B, M) and
    `mask3d` (B, N); entries outside the masks keep their values.
    """
    name, sigma = change
    c2 = np.asarray(batch["color2d"], np.float64)
    c3 = np.asarray(batch["color3d"], np.float64)
    mask2d, mask3d = np.asarray(batch["mask2d"], bool), np.asarray(batch["mask3d"], bool)
    new2, new3 = c2, c3
    if name == "zero":
        new2, new3 = np.zeros_like(c2), np.zeros_like(c3)
    elif name in ("mean", "mean-std"):
        mean2, std2 = _masked_mean_std(c2, mask2d)
        mean3, std3 = _masked_mean_std(c3, mask3d)
        scale = std3 / np.maximum(std2, 1e-6) if name == "mean-std" else 1.0
        new2 = (c2 - mean2) * scale + mean3
    elif name == "noise":
        new2 = c2 + rng.normal(0.0, 2.0 * sigma, c2.shape)   # [-1, 1] spans twice [0, 1]
    elif name == "jitter":
        if jitter is None:
            raise ValueError("change_colours: 'jitter' needs the ColorJitter to apply")
        always = dataclasses.replace(jitter, probability=1.0)
        new2 = c2.copy()
        for b in range(len(c2)):
            rows = np.flatnonzero(mask2d[b])
            new2[b, rows] = jitter_colors(c2[b, rows], always, rng)
    out = dict(batch)
    out["color2d"] = np.where(mask2d[..., None], np.clip(new2, -1.0, 1.0), c2).astype(np.float32)
    out["color3d"] = np.where(mask3d[..., None], np.clip(new3, -1.0, 1.0), c3).astype(np.float32)
    return out


def perturb_weights(params, scale: float, seed: int):
    """Every weight w as w (1 + scale n), n standard normal, drawn leaf by leaf in the
    tree's order from `seed` (same seed, same weights)."""
    import jax
    rng = np.random.default_rng(seed)

    def perturb(weight):
        weight = np.asarray(weight)
        return (weight * (1.0 + scale * rng.standard_normal(weight.shape))).astype(weight.dtype)

    return jax.tree_util.tree_map(perturb, params)


class ProbedMatcher:
    """A `NetworkMatcher` that sees every batch after `change_colours`."""

    def __init__(self, matcher, change: tuple[str, float], seed: int,
                 jitter: Optional[ColorJitter] = None):
        self.matcher = matcher
        self.change = change
        self.jitter = jitter
        self.rng = np.random.default_rng(seed)

    def __getattr__(self, name):
        return getattr(self.matcher, name)

    def _changed(self, batch: dict) -> dict:
        return change_colours(batch, self.change, self.rng, self.jitter)

    def match(self, batch: dict):
        return self.matcher.match(self._changed(batch))

    def time_stages(self, batch: dict, repeats: int = 1):
        return self.matcher.time_stages(self._changed(batch), repeats)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, type=pathlib.Path)
    parser.add_argument("--data", required=True, nargs="+", type=pathlib.Path,
                        help="released-format dataset folders (prepare colmap --split test)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--out", required=True, type=pathlib.Path)
    parser.add_argument("--colours", default="as-is", help=", ".join(COLOUR_CHANGES))
    parser.add_argument("--jitter-config", type=pathlib.Path,
                        default=REPO_ROOT / "configs" / "real_a2gnn.yaml",
                        help="training config whose data.color_jitter --colours jitter applies")
    parser.add_argument("--perturb", type=float, default=0.0, metavar="E")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--retrieval-ranks", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        change = parse_colour_change(args.colours)
    except ValueError as err:
        parser.error(str(err))
    if not (np.isfinite(args.perturb) and args.perturb >= 0):
        parser.error(f"--perturb {args.perturb}: expected a finite value >= 0")
    if any(rank < 1 for rank in args.retrieval_ranks):
        parser.error(f"--retrieval-ranks {args.retrieval_ranks}: ranks start at 1")

    from a2gnn_jax import evaluation, experiment
    from a2gnn_jax.inference import pose

    jitter = None
    if change[0] == "jitter":
        jitter = experiment.load_experiment(args.jitter_config).data.color_jitter
    out_dirs = {(data, rank): args.out / f"{data.name}_rank{rank}"
                for data in args.data for rank in args.retrieval_ranks}
    for out_dir in out_dirs.values():      # refuse before the first query runs
        evaluation.check_output_dir(out_dir, args.overwrite)
    params, config = evaluation.load_checkpoint(args.checkpoint, "float32")
    changes = [] if change[0] == "as-is" else [f"colours {args.colours}"]
    if args.perturb > 0:
        params = perturb_weights(params, args.perturb, args.seed)
        changes.append(f"weights x (1 + {args.perturb:g} n), seed {args.seed}")
    label = f"{args.checkpoint}" + (f" [{'; '.join(changes)}]" if changes else "")
    network = evaluation.NetworkMatcher(params, config, label=label)
    matcher = ProbedMatcher(network, change, args.seed, jitter)
    for (data, rank), out_dir in out_dirs.items():
        dataset = evaluation.load_released_dataset(data, args.split)
        settings = evaluation.RunSettings(retrieval_rank=rank, ransac=pose.LO_RANSAC)
        results = evaluation.run_benchmark([matcher], dataset, topks=(1,), settings=settings)
        evaluation.write_results(results, out_dir, overwrite=args.overwrite, plots=False)
        run = results["runs"][0]
        print(f"{data.name} rank {rank}: AUC@1/5/10 "
              + "/".join(f"{run['auc_px'][key]:.1f}" for key in ("1", "5", "10"))
              + f", {run['mean_correct_matches']:.1f} right of {run['mean_matches']:.1f} "
              f"matches per query -> {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
