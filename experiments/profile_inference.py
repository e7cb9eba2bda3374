"""Where a query's time goes: the matcher's forward pass traced with jax.profiler, its
XLA operations attributed to the network's stages and to what kind of work they do.

    python experiments/profile_inference.py --sizes 256 512 1024 [--precision float32]
        [--runs 5] [--checkpoint weights/a2gnn] [--json profile.json]

Per size (n 2D keypoints against n 3D points, batch 1, top-1, as `bench`): the wall time
per forward pass, and the thunk time of the traced passes (XLA's CPU runtime records
each operation it runs) summed by

- stage: the Flax scope that emitted the operation (`encode/kp_encoder`,
  `attend/layer_0`, `transport`, `reject/classifier`, ...), from the op metadata of the
  compiled HLO;
- kind: matmul (a fusion holding a dot, or a library matmul), gather (neighbour and
  index gathers), reduce (sums, maxima, norms' statistics), sort / top-k (the kNN
  search), elementwise (the remaining loop fusions), copy / transpose, other;

with each kind's bytes moved and FLOPs from XLA's cost model where it gives them, so
the bound of each part (compute or memory) can be read off. Thunks of a while loop
(Sinkhorn) are counted once per iteration run; loop and call wrappers are left out so
nothing is counted twice. Independent thunks may run on both cores at once, so the
summed thunk time can exceed the wall time.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import statistics
import sys
import tempfile
import time

import jax

from a2gnn_jax import bench_inputs
from a2gnn_jax.network import model as model_lib
from a2gnn_jax.config import ModelConfig

INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.+?) (\w[\w\-]*)\((.*)$")
COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
WRAPPERS = {"while", "call", "conditional", "tuple", "get-tuple-element", "parameter",
            "constant", "bitcast"}
KINDS = ("matmul", "gather", "reduce", "sort / top-k", "elementwise", "copy / transpose",
         "other")


def parse_hlo(text: str) -> dict[str, dict]:
    """Instruction name -> {opcode, computation it calls, scope, ops inside (fusions)}."""
    instructions: dict[str, dict] = {}
    ops_in: dict[str, set] = collections.defaultdict(set)
    current = None
    for line in text.splitlines():
        header = COMPUTATION.match(line)
        if header and " = " not in line.split("{")[0]:
            current = header.group(1)
            continue
        match = INSTRUCTION.match(line)
        if not match:
            continue
        name, opcode, rest = match.group(1), match.group(3), match.group(4)
        if current is not None:
            ops_in[current].add(opcode)
        calls = re.search(r"calls=%?([\w.\-]+)", rest)
        scope = re.search(r'op_name="([^"]*)"', rest)
        target = re.search(r'custom_call_target="([^"]*)"', rest)
        instructions[name] = {"opcode": opcode, "calls": calls.group(1) if calls else None,
                              "scope": scope.group(1) if scope else "",
                              "target": target.group(1) if target else ""}
    for record in instructions.values():
        record["inner"] = ops_in.get(record["calls"], set()) if record["calls"] else set()
    return instructions


def kind_of(record: dict) -> str:
    ops = record["inner"] | {record["opcode"]}
    if ops & {"dot", "convolution"} or "matmul" in record["target"].lower() \
            or record["opcode"] == "custom-call" and "ynn" in record["target"].lower():
        return "matmul"
    if ops & {"sort", "topk"} or "topk" in record["target"].lower():
        return "sort / top-k"
    if "gather" in ops or "dynamic-slice" in ops:
        return "gather"
    if ops & {"reduce", "reduce-window"}:
        return "reduce"
    if ops <= {"copy", "transpose", "bitcast", "fusion", "parameter"} or \
            record["opcode"] in ("copy", "transpose", "copy-start", "copy-done"):
        return "copy / transpose"
    if record["opcode"] == "fusion" or ops & {"add", "multiply", "select", "exponential",
                                              "maximum", "divide", "subtract", "compare"}:
        return "elementwise"
    return "other"


def stage_of(scope: str) -> str:
    """`jit(<lambda>)/A2GNN/A2GNN.attend/layer_0/...` -> `attend/layer_0`."""
    parts = [part for part in scope.split("/") if part]
    for position, part in enumerate(parts):
        if part.startswith("A2GNN."):
            stage = part[len("A2GNN."):]
            following = parts[position + 1] if position + 1 < len(parts) else ""
            if re.match(r"(layer_\d+|\w+_encoder|classifier)$", following):
                stage += "/" + following
            return stage
    return "(outside the network)"


def trace_durations(directory: str) -> collections.Counter:
    """Summed microseconds per event name in the perfetto trace under `directory`."""
    paths = glob.glob(f"{directory}/**/*.trace.json.gz", recursive=True)
    if not paths:
        raise RuntimeError(f"jax.profiler wrote no trace under {directory}")
    with gzip.open(paths[0]) as handle:
        trace = json.load(handle)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    totals: collections.Counter = collections.Counter()
    for event in events:
        if event.get("ph") == "X":
            totals[event["name"]] += float(event.get("dur", 0.0))
    return totals


def profile_size(config: ModelConfig, params, n: int, runs: int, seed: int) -> dict:
    module = model_lib.A2GNN(config)
    inputs = jax.device_put(bench_inputs.random_batch(config, n, n, 1, seed))
    forward = jax.jit(lambda p, b: model_lib.apply_matcher(module, {"params": p}, b)[
        "match_probs"]).lower(params, inputs).compile()
    for _ in range(2):
        jax.block_until_ready(forward(params, inputs))
    wall = []
    for _ in range(runs):
        start = time.perf_counter()
        jax.block_until_ready(forward(params, inputs))
        wall.append(time.perf_counter() - start)
    instructions = parse_hlo(forward.as_text())
    with tempfile.TemporaryDirectory() as directory:
        with jax.profiler.trace(directory, create_perfetto_trace=True):
            for _ in range(runs):
                jax.block_until_ready(forward(params, inputs))
        durations = trace_durations(directory)
    by_stage: collections.Counter = collections.Counter()
    by_kind: collections.Counter = collections.Counter()
    by_stage_kind: collections.Counter = collections.Counter()
    for name, microseconds in durations.items():
        record = instructions.get(name)
        if record is None or record["opcode"] in WRAPPERS:
            continue
        milliseconds = microseconds / 1000.0 / runs
        stage, kind = stage_of(record["scope"]), kind_of(record)
        by_stage[stage] += milliseconds
        by_kind[kind] += milliseconds
        by_stage_kind[f"{stage} | {kind}"] += milliseconds
    cost = forward.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {
        "n": n, "precision": config.compute_dtype, "runs": runs,
        "wall_ms": 1000.0 * statistics.median(wall),
        "thunk_ms": sum(by_kind.values()),
        "by_stage_ms": dict(by_stage.most_common()),
        "by_kind_ms": {kind: by_kind.get(kind, 0.0) for kind in KINDS},
        "top_stage_kinds_ms": dict(by_stage_kind.most_common(12)),
        "xla_gflop": float(cost.get("flops", 0.0)) / 1e9 if cost else None,
        "xla_gbytes_accessed": float(cost.get("bytes accessed", 0.0)) / 1e9 if cost else None,
    }


def format_result(result: dict) -> str:
    lines = [f"## n = {result['n']} ({result['precision']}): {result['wall_ms']:.1f} ms wall "
             f"per query, {result['thunk_ms']:.1f} ms of XLA thunks; XLA's cost model: "
             f"{result['xla_gflop']:.2f} GFLOP, {result['xla_gbytes_accessed']:.2f} GB "
             "accessed", "", "| kind | ms | share |", "|---|---:|---:|"]
    total = max(result["thunk_ms"], 1e-9)
    for kind, ms in result["by_kind_ms"].items():
        lines.append(f"| {kind} | {ms:.1f} | {100 * ms / total:.0f} % |")
    lines += ["", "| stage | ms | share |", "|---|---:|---:|"]
    for stage, ms in result["by_stage_ms"].items():
        lines.append(f"| {stage} | {ms:.1f} | {100 * ms / total:.0f} % |")
    lines += ["", "| stage, kind (largest) | ms |", "|---|---:|"]
    for key, ms in result["top_stage_kinds_ms"].items():
        lines.append(f"| {key} | {ms:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    parser.add_argument("--precision", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--checkpoint", default=None,
                        help="parameters to run (default: random ones of the released config)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    spec = {"checkpoint": args.checkpoint, "config": {}, "seed": args.seed,
            "precision": args.precision}
    params, config = bench_inputs.load_model(spec)
    results = []
    for n in args.sizes:
        result = profile_size(config, params, n, args.runs, args.seed)
        results.append(result)
        print(format_result(result), flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
