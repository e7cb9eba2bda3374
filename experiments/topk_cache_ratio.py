"""Top-k with the database cache against top-1 without it, timed interleaved in one process.

    python experiments/topk_cache_ratio.py [--checkpoint weights/a2gnn] [--size 1024] [--topk 10]
        [--runs 7] [--per-step 1 2 5 10]

`bench` times each configuration in its own subprocess, one after the other, so a ratio
of two of its figures carries the machine's drift between them (about +-15 % on this
shared 2-core VM). Here the programs are compiled first and then run in turn, round after
round, so every ratio compares runs of the same minutes. Programs: top-1 without the
cache (the reference's way), top-1 with it, and top-k with it, the database images
`--per-step` at a time (`model.match_shared_query`'s samples_per_step; the evaluation
uses 1). Inputs: `bench_inputs.random_batch` (seed 0); the cache is warm (computed before the
timing, as a map's is). Prints the median ms per query and each program's ratio to the
uncached top-1.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax

from a2gnn_jax.network import model as model_lib
from a2gnn_jax.bench_inputs import random_batch
from a2gnn_jax.evaluation import load_checkpoint


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="weights/a2gnn")
    parser.add_argument("--size", type=int, default=1024, help="points per side")
    parser.add_argument("--topk", type=int, default=10)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--per-step", type=int, nargs="+", default=[1, 2, 5, 10])
    args = parser.parse_args(argv)
    params, config = load_checkpoint(args.checkpoint)
    module = model_lib.A2GNN(config)
    top1 = jax.device_put(random_batch(config, args.size, args.size, 1, 0))
    topk = random_batch(config, args.size, args.size, args.topk, 0)
    for key in ("pts2d", "color2d", "mask2d"):    # one query, shared by the k images
        if key in topk:
            topk[key] = topk[key][:1]
    topk = jax.device_put(topk)

    encode = jax.jit(lambda p, b: module.apply({"params": p}, b, method="encode_database"))
    database_side = lambda batch: {key: value for key, value in batch.items()
                                   if key.endswith("3d")}
    cache1 = jax.block_until_ready(encode(params, database_side(top1)))
    cachek = jax.block_until_ready(encode(params, database_side(topk)))

    def compiled(function, *inputs):
        return jax.jit(function).lower(params, *inputs).compile()

    plain = compiled(lambda p, b: module.apply({"params": p}, b)["match_probs"], top1)
    cached = compiled(lambda p, b, s: module.apply({"params": p}, b, database_state=s)[
        "match_probs"], top1, cache1)
    calls = {"top-1": lambda: plain(params, top1),
             "top-1 cached": lambda: cached(params, top1, cache1)}
    for per_step in args.per_step:
        if args.topk % per_step:
            continue
        program = compiled(lambda p, b, s, n=per_step: model_lib.match_shared_query(
            module, {"params": p}, b, samples_per_step=n, database_state=s)["match_probs"],
            topk, cachek)
        calls[f"top-{args.topk} cached, {per_step} per step"] = (
            lambda program=program: program(params, topk, cachek))
    for call in calls.values():                    # warm-up
        jax.block_until_ready(call())
    seconds = {name: [] for name in calls}
    for _ in range(args.runs):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            seconds[name].append(time.perf_counter() - start)
    base = statistics.median(seconds["top-1"])
    print(f"{args.checkpoint}, {args.size} points, median of {args.runs} interleaved runs")
    for name, values in seconds.items():
        median = statistics.median(values)
        print(f"{name:28s} {1000 * median:8.1f} ms/query  {median / base:5.2f}x top-1")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
