"""Independent samples in one batch against the same samples one at a time, timed
interleaved in one process.

    python experiments/each_sample_ratio.py [--checkpoint weights/a2gnn] [--sizes 512 1024]
        [--batch 8] [--runs 7]

Programs, per size n (n query keypoints, n 3D points, `bench_inputs.random_batch`, seed 0), all
computing `match_probs` only, as the evaluation consumes it:
- `batch`: `module.apply` on the B samples at once (the evaluation's way before);
- `lax.map`: the samples one at a time in a `lax.map`, the step a plain batch-1 apply;
- `each`: `model.match_each_sample` (the evaluation's way now: the same `lax.map`, the
  step under a `lax.cond` whose predicate XLA cannot see through);
- `one`: a batch-1 program called B times from Python.
The programs are compiled first and then run in turn, round after round (as
`topk_cache_ratio.py`), so every ratio compares runs of the same minutes; the process's
CPU time of each call is measured too (both cores count). Prints the median ms per
sample, the CPU ms per sample, each program's ratio to `batch`, and the largest
difference of `each`'s outputs from `batch`'s.
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import jax
import numpy as np

from a2gnn_jax.bench_inputs import random_batch
from a2gnn_jax.evaluation import load_checkpoint
from a2gnn_jax.network import model as model_lib


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="weights/a2gnn")
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--runs", type=int, default=7)
    args = parser.parse_args(argv)
    params, config = load_checkpoint(args.checkpoint)
    module = model_lib.A2GNN(config)
    params = jax.device_put(params)
    for size in args.sizes:
        batch = jax.device_put(random_batch(config, size, size, args.batch, 0))
        single = jax.tree.map(lambda x: x[:1], batch)

        def probs(outputs):
            return outputs["match_probs"]

        compiled = {
            "batch": jax.jit(lambda p, b: probs(module.apply({"params": p}, b))),
            "lax.map": jax.jit(lambda p, b: jax.lax.map(
                lambda s: probs(module.apply({"params": p}, s))[0],
                jax.tree.map(lambda x: x[:, None], b))),
            "each": jax.jit(lambda p, b: probs(model_lib.match_each_sample(
                module, {"params": p}, b))),
        }
        compiled = {name: fn.lower(params, batch).compile() for name, fn in compiled.items()}
        one = jax.jit(lambda p, b: probs(module.apply({"params": p}, b))).lower(
            params, single).compile()
        calls = {name: (lambda fn=fn: fn(params, batch)) for name, fn in compiled.items()}
        calls["one"] = lambda: [one(params, jax.tree.map(lambda x, i=i: x[i:i + 1], batch))
                                for i in range(args.batch)]
        for call in calls.values():
            jax.block_until_ready(call())
        wall = {name: [] for name in calls}
        cpu = {name: [] for name in calls}
        for _ in range(args.runs):
            for name, call in calls.items():
                start, start_cpu = time.perf_counter(), cpu_seconds()
                jax.block_until_ready(call())
                wall[name].append(time.perf_counter() - start)
                cpu[name].append(cpu_seconds() - start_cpu)
        base = statistics.median(wall["batch"])
        for name in calls:
            print(f"n={size} B={args.batch} {name:8s} "
                  f"{1000 * statistics.median(wall[name]) / args.batch:7.1f} ms/sample  "
                  f"cpu {1000 * statistics.median(cpu[name]) / args.batch:7.1f} ms/sample  "
                  f"x{statistics.median(wall[name]) / base:.2f} of batch")
        difference = np.abs(np.asarray(calls["each"]()) - np.asarray(calls["batch"]())).max()
        print(f"n={size} largest |each - batch| of match_probs: {difference:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
