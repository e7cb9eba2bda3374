"""What bfloat16 costs in accuracy: one checkpoint evaluated in float32 and in bfloat16.

    python experiments/compare_precision.py --checkpoint weights/a2gnn --data synthetic|DATASET
        [--topk 1 10] [--split test] [--synthetic-queries 24] [--json OUT]

Both precisions run the evaluation's protocol (`evaluation.run_benchmark`, same samples,
same seed) side by side; each network call of the bfloat16 matcher is compared with the
float32 one's on the same batch. Prints, per top-k, AUC@1/5/10 px of each precision and
the share of queries whose accepted matches (the cells the outlier classifier keeps) and
whose mutual-assignment pairs are identical in both.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

from a2gnn_jax import evaluation
from a2gnn_jax.network import model as model_lib

PRECISIONS = ("float32", "bfloat16")


class RecordingMatcher(evaluation.NetworkMatcher):
    """A NetworkMatcher that keeps, per network call, its accepted cells and its
    mutual-assignment pairs (one forward pass gives both: `match_probs` is -1 off the
    pairs). Its stages are not timed separately (that would compile them too)."""

    def __init__(self, params, config, label):
        super().__init__(params, config, label)
        module = model_lib.A2GNN(config)
        self._probs = evaluation.matchers._CompiledByShape(
            lambda p, inputs: model_lib.apply_matcher(module, {"params": p}, inputs)["match_probs"])
        self.calls: list[tuple[dict, np.ndarray, np.ndarray]] = []

    def time_stages(self, batch, repeats=1):
        return {}

    def match(self, batch):
        model_lib.check_batch(batch, self.config)
        inner = np.asarray(self._probs(self.params, self.inputs(batch)))[:, :-1, :-1]
        accepted = inner >= 0.0 if self.threshold <= 0 else inner > self.threshold
        self.calls.append((batch, accepted, inner >= 0.0))
        return accepted, np.where(accepted, np.maximum(inner, 1e-30), 0.0)


def identical_queries(reference: RecordingMatcher, other: RecordingMatcher,
                      topk: int) -> dict[str, float]:
    """Share of queries (samples grouped by query in call order) whose accepted cells /
    mutual pairs are equal in both matchers."""
    same_accepted = same_pairs = queries = 0
    for (batch, acc_a, pairs_a), (_, acc_b, pairs_b) in zip(reference.calls, other.calls):
        real = np.flatnonzero(np.asarray(batch.get("sample_valid",
                                                   np.ones(len(batch["mask3d"]), bool))))
        for start in range(0, len(real), topk):     # a query's k samples are adjacent
            rows = real[start:start + topk]
            queries += 1
            same_accepted += bool(np.array_equal(acc_a[rows], acc_b[rows]))
            same_pairs += bool(np.array_equal(pairs_a[rows], pairs_b[rows]))
    return {"queries": queries, "accepted_identical": same_accepted / max(queries, 1),
            "pairs_identical": same_pairs / max(queries, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=pathlib.Path)
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--topk", type=int, nargs="+", default=[1])
    parser.add_argument("--synthetic-queries", type=int, default=24)
    parser.add_argument("--buckets", type=int, nargs="+", default=None,
                        help="pad sizes (default: the evaluation's); one bucket, e.g. 1024, "
                             "compiles each precision once (padding does not change outputs)")
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)

    if args.data == "synthetic":
        dataset = evaluation.synthetic_dataset(args.synthetic_queries, seed=0)
    else:
        dataset = evaluation.load_released_dataset(args.data, args.split)
    rows = []
    for topk in args.topk:
        matchers = {}
        for precision in PRECISIONS:
            params, config = evaluation.load_checkpoint(args.checkpoint, precision)
            matchers[precision] = RecordingMatcher(params, config, f"{args.checkpoint} {precision}")
        settings = dataclasses.replace(evaluation.RunSettings(), topk=topk)
        if args.buckets:
            settings = dataclasses.replace(settings, buckets=tuple(sorted(args.buckets)))
        runs = {precision: evaluation.evaluate_run(matcher, dataset, settings, progress=False)
                for precision, matcher in matchers.items()}
        row = {"dataset": dataset.name, "topk": topk,
               **identical_queries(matchers["float32"], matchers["bfloat16"], topk)}
        for precision, run in runs.items():
            row[f"auc_px_{precision}"] = run["auc_px"]
            row[f"mean_matches_{precision}"] = run["mean_matches"]
            row[f"ms_per_query_{precision}"] = run["ms_per_query"]
        rows.append(row)
        auc = {p: "/".join(f"{v:.1f}" for v in row[f"auc_px_{p}"].values()) for p in PRECISIONS}
        print(f"{dataset.name} top{topk}: {row['queries']} queries; AUC@1/5/10 float32 "
              f"{auc['float32']}, bfloat16 {auc['bfloat16']}; accepted matches identical in "
              f"{100 * row['accepted_identical']:.1f} %, mutual pairs in "
              f"{100 * row['pairs_identical']:.1f} %; ms/query "
              f"{row['ms_per_query_float32']:.0f} / {row['ms_per_query_bfloat16']:.0f}",
              flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
