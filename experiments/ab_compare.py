"""Interleaved A/B timing of the matcher across commits, with their outputs compared.

    python experiments/ab_compare.py [--n 1024] [--topk 1] [--rounds 9] COMMIT [COMMIT ...]

Each commit's `a2gnn_jax` package is exported with `git archive` to a temporary
directory, and one worker process per commit imports it, compiles the evaluation's
forward pass (`model.apply_matcher(...)["match_probs"]`, or `A2GNN.apply` for commits
before it existed) on the same random inputs (released A2-GNN shapes, n points per
side, one query against `topk` database images) and reports its selected pairs. The
workers are then timed in rounds whose order rotates, one call each per round, after
one untimed round; so a shared machine's load changes hit every commit alike, which
separate benchmark runs cannot resolve. Prints per commit the median and min ms, the
ratio to the first commit, and the selected-pair count and probability sum.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

WORKER = r'''
import json, sys, time
import jax, numpy as np
from a2gnn_jax import bench_inputs
try:
    from a2gnn_jax.network import model as model_lib
except ImportError:          # commits before the layer folders
    from a2gnn_jax import model as model_lib
from a2gnn_jax.config import ModelConfig
n, topk = int(sys.argv[1]), int(sys.argv[2])
config = ModelConfig()
params = bench_inputs.random_params(config)
batch = bench_inputs.random_batch(config, n, n, topk, 0)
if topk > 1:
    for key in ("pts2d", "color2d", "mask2d"):
        batch[key] = batch[key][:1]
inputs = jax.device_put(batch)
module = model_lib.A2GNN(config)
apply = getattr(model_lib, "apply_matcher", None)
if apply is None:
    forward = lambda p, b: module.apply({"params": p}, b)["match_probs"]
else:
    forward = lambda p, b: apply(module, {"params": p}, b)["match_probs"]
compiled = jax.jit(forward).lower(params, inputs).compile()
probs = np.asarray(compiled(params, inputs))
selected = probs >= 0
print(json.dumps({"pairs": int(selected.sum()), "prob_sum": float(probs[selected].sum())}),
      flush=True)
for _ in sys.stdin:
    start = time.perf_counter()
    jax.block_until_ready(compiled(params, inputs))
    print(json.dumps({"ms": 1000.0 * (time.perf_counter() - start)}), flush=True)
'''


def export(commit: str, into: pathlib.Path) -> pathlib.Path:
    """`git archive` of the commit's package into a fresh directory."""
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO_ROOT), "archive", commit, "a2gnn_jax"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python experiments/ab_compare.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("commits", nargs="+", help="commits to compare (the first is the baseline)")
    parser.add_argument("--n", type=int, default=1024, help="points per side")
    parser.add_argument("--topk", type=int, default=1, help="database images per query")
    parser.add_argument("--rounds", type=int, default=9, help="timed rounds")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        workers, outputs = [], []
        for index, commit in enumerate(args.commits):
            package = export(commit, pathlib.Path(scratch) / str(index))
            env = dict(os.environ, PYTHONPATH=str(package))
            # Started from the export directory, so no other checkout shadows it.
            worker = subprocess.Popen([sys.executable, "-c", WORKER, str(args.n), str(args.topk)],
                                      cwd=package, env=env, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True)
            line = worker.stdout.readline()     # compiled one after another
            if not line:
                raise RuntimeError(f"ab_compare: the worker for {commit} failed to start")
            workers.append(worker)
            outputs.append(json.loads(line))
        times = [[] for _ in workers]
        for round_index in range(args.rounds + 1):
            shift = round_index % len(workers)
            for index in list(range(shift, len(workers))) + list(range(shift)):
                workers[index].stdin.write("run\n")
                workers[index].stdin.flush()
                milliseconds = json.loads(workers[index].stdout.readline())["ms"]
                if round_index:                 # round 0 is the warm-up
                    times[index].append(milliseconds)
        for worker in workers:
            worker.stdin.close()
            worker.wait()
    baseline = statistics.median(times[0])
    print(f"n={args.n} topk={args.topk} rounds={args.rounds} load={os.getloadavg()[0]:.2f}")
    for commit, runs, output in zip(args.commits, times, outputs):
        median = statistics.median(runs)
        print(f"{commit:>12}: median {median:8.1f} ms  min {min(runs):8.1f} ms  "
              f"baseline/this {baseline / median:5.2f}x  pairs {output['pairs']}  "
              f"prob_sum {output['prob_sum']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
