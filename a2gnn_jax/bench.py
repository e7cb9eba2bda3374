"""Speed and memory benchmark of the matcher on synthetic inputs.

    python -m a2gnn_jax.bench [--sizes 256 512 1024] [--batch 1 16] [--topk 1 10]
                              [--runs 7] [--warmup 2] [--json OUT] [--train]
                              [--precision float32 bfloat16] [--database-cache]
                              [--config MODEL.yaml | --checkpoint PATH] [--set key=value ...]

Every configuration runs in a fresh Python subprocess, so its peak RSS
(`getrusage` maxrss, which includes importing JAX and compiling) is its own. A
configuration is `n` 2D keypoints and `n` 3D points per sample and either a batch of
`batch` independent queries (topk 1) or one query against `topk` database images
(the evaluation's path, `model.apply_matcher`: the query's part once, the database
images one after another in one program), computing the `match_probs` the evaluation
consumes. For each it reports the
median wall time per query over `--runs` timed runs after `--warmup` untimed ones
(`block_until_ready`, inputs already on the device), the split into the four stages
of `evaluation.stage_functions` (encoder / attention / OT / outlier rejection, each
jitted on its own and timed in the same rounds as the whole forward pass, so load
changes of a shared machine hit all alike), the compile time of the whole forward,
peak RSS (taken before the stage functions compile), and GFLOP/s:
the analytic count of `model_flops` (the reference's convention, see there) and the
executed count XLA reports for the compiled program (topk 1 only: XLA counts the
top-k program's loop body once), both against a matmul roofline measured in the same
process on the model's shapes.

`--precision` runs every configuration in each listed precision (`model.compute_dtype`),
one after the other in the same run; each result records its `precision`.
`--database-cache` times the inference with the database images' part of the network
taken from a warm per-map cache (`database_cache`: `encode_database` computed once before
the timed runs, not timed), as localisation against a prepared map runs; the per-stage
split is then skipped (the stages are those of the uncached network), and the result
records the cache's size per database image (`cache_bytes_per_image`).
`--query-rolls -12 0 12` times the test-time query rolls (`evaluation.match_with_rolls`:
one query-side pass per angle, the database side once, the accepted cells the
evaluation consumes); `--prune-query K` times each pass followed by its pruned one at K
query keypoints (`pruning`); with either the stage split and the GFLOP/s figures
(counted for one pass) are skipped.

`--map-sizes 10 100 1000` times instead queries against synthetic maps of that many
database images, as `localize --map` finds their database images without a pairs file
(`bench_maps`: the map, the truth and the fields it reports are described there).

`--train` times the training step instead: `training.make_train_step` (gradient of
`losses.total_loss` over the model, Adam update), batch `--batch` (default 16) in
`--microbatches` sequential chunks (default 1, `train.microbatches`), with
the analytic count taken as `TRAIN_FLOPS_PER_FORWARD` x the forward pass.

Timing does not depend on the parameter values (fixed Sinkhorn iterations, fixed
pair slots), so by default the parameters are drawn at random in the shapes of the
configured model; `--checkpoint` times a real one. The last line of the output is
`bench: n=<largest> batch=1 ms_per_query=<x>` (`bench: train n=... ` with `--train`).

Its length is the benchmark's own: one subprocess worker and one driver that time
the same configurations, kept side by side so the two cannot drift apart.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import sys
import time
from typing import Any, Callable, Optional, Sequence

from a2gnn_jax.config import (COMPUTE_DTYPES, ConfigError, ModelConfig, apply_override,
                              from_dict, load_yaml, to_dict)
from a2gnn_jax import cli
from a2gnn_jax.bench_inputs import load_model, random_batch, random_training_batch
from a2gnn_jax.cli import positive_int
from a2gnn_jax.inference import recipe as recipe_lib

# Worker subprocesses print their result as one line with this prefix on stdout.
RESULT_PREFIX = "BENCH_RESULT "
# Convention for the log-domain Sinkhorn: per cell and iteration two half-updates, each
# forming (-C + u + v) / eps (3 flops) and a logsumexp (max, subtract, exp, add: 4).
SINKHORN_FLOPS_PER_CELL_ITER = 14
# Training step = forward + backward; the backward of a matmul costs two matmuls.
TRAIN_FLOPS_PER_FORWARD = 3.0
STAGES = ("encoder", "attention", "ot", "outlier_rejection")
DEFAULT_TRAIN_BATCH = 16


# ----------------------------------------------------------------------------- FLOPs
def _linear(rows: int, fan_in: int, fan_out: int) -> int:
    """Multiply-adds of a (rows, fan_in) @ (fan_in, fan_out) matmul, as 2 flops each."""
    return 2 * rows * fan_in * fan_out


def _point_resnet(config: ModelConfig, rows: int, fan_in: int, blocks: int) -> int:
    dim = config.feature_dim
    return _linear(rows, fan_in, dim) + blocks * 3 * _linear(rows, dim, dim)


def _self_layer(config: ModelConfig, n: int) -> int:
    """One self layer on one side of n points, edge convolutions as the reference runs
    them: a dense convolution over the explicit (n, k, 2D) edge features."""
    dim, k, groups = config.feature_dim, config.num_neighbors, config.num_groups
    ring = k // groups
    flops = 0
    if config.use_annular_branch:
        ring_aggregation = _linear(n * groups, ring * 2 * dim, dim) + _linear(n, groups * dim, dim)
        flops += 2 * ring_aggregation                              # annular1, annular2
        if config.use_angle_embedding:
            flops += _linear(n * groups, ring, dim) + _linear(n, groups * dim, dim)
        flops += _linear(n, 3 * dim, dim)                          # annular_merge
    if config.use_maxpool_branch:
        flops += _linear(n * k, 2 * dim, dim)                      # edge_conv1
        flops += _linear(n * k, 2 * dim, 2 * dim)                  # edge_conv2
        flops += _linear(n, 4 * dim, dim)                          # maxpool_merge
    return flops


def _cross_update(config: ModelConfig, n: int, m: int) -> int:
    """The update of n points attending to m source points."""
    dim = config.feature_dim
    projections = 2 * _linear(n, dim, dim) + 2 * _linear(m, dim, dim)   # query, merge; key, value
    attention = 2 * (2 * n * m * dim)                                    # scores, weighted sum
    mlp = _linear(n, 2 * dim, 2 * dim) + _linear(n, 2 * dim, dim)
    return projections + attention + mlp


def model_flops(config: ModelConfig, n2d: int, n3d: int) -> dict[str, float]:
    """Analytic FLOPs of one sample's forward pass, per stage.

    Counts matmuls and einsums (2 flops per multiply-add) plus the Sinkhorn iterations
    (`SINKHORN_FLOPS_PER_CELL_ITER` per cell and iteration); instance norms,
    activations, gathers and the kNN graph are left out (a few percent). Edge
    convolutions are counted as the reference computes them, over the explicit
    (n, k, 2D) edge features; our factorised `layers.EdgeConv` executes fewer. The
    classifier is counted over all S = n2d + n3d pair slots, which the padded network
    always runs (the reference runs it on the selected pairs only).

    Returns:
      {"encoder", "self_layers", "cross_layers", "ot", "classifier", "total"} in FLOPs.
    """
    encoders = _point_resnet(config, n2d, 2, config.encoder_blocks) \
        + _point_resnet(config, n3d, 2, config.encoder_blocks)
    if config.use_color_encoder:
        encoders += _point_resnet(config, n2d, 3, config.encoder_blocks) \
            + _point_resnet(config, n3d, 3, config.encoder_blocks)
    self_layers = cross_layers = 0
    for kind in config.layers:
        if kind == "self":
            self_layers += _self_layer(config, n2d) + _self_layer(config, n3d)
        else:
            cross_layers += _cross_update(config, n2d, n3d) + _cross_update(config, n3d, n2d)
    cells = (n3d + 1) * (n2d + 1)
    ot = 2 * n3d * n2d * config.feature_dim \
        + config.sinkhorn_iters * SINKHORN_FLOPS_PER_CELL_ITER * cells
    pairs = n2d + n3d
    classifier_in = 4 if config.classifier_input == "bearing_vectors" else 2 * config.feature_dim
    classifier = _point_resnet(config, pairs, classifier_in, config.classifier_blocks) \
        + _linear(pairs, config.feature_dim, 1)
    counts = {"encoder": encoders, "self_layers": self_layers, "cross_layers": cross_layers,
              "ot": ot, "classifier": classifier}
    counts = {key: float(value) for key, value in counts.items()}
    counts["total"] = sum(counts.values())
    return counts


# ----------------------------------------------------------------------------- timing
def _timed_runs(call: Callable[[], Any], runs: int, warmup: int) -> list[float]:
    """Wall-clock seconds of `runs` calls after `warmup` untimed ones (results awaited)."""
    import jax

    for _ in range(warmup):
        jax.block_until_ready(call())
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return times


def _xla_flops(compiled) -> Optional[float]:
    """FLOPs XLA's cost analysis counts for a compiled program (None if unavailable)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else None
    flops = (analysis or {}).get("flops")
    return float(flops) if flops is not None and flops > 0 else None


def matmul_roofline(rows: int, dim: int, runs: int, seed: int = 0,
                    precision: str = "float32") -> dict:
    """GFLOP/s of jitted matmuls of the network's point-wise shapes, in `precision`
    as the network runs them (`layers.dense`: inputs in that dtype, float32 out).

    Shapes (rows, dim) @ (dim, dim) and (rows, 2 dim) @ (2 dim, 2 dim), with rows =
    samples x points; the roofline is the faster of the two.
    """
    import jax
    import numpy as np

    from a2gnn_jax.network.layers import dense

    rng = np.random.default_rng(seed)
    matmul = jax.jit(lambda a, b: dense(a, b, precision))
    shapes = {}
    for width in (dim, 2 * dim):
        a = jax.device_put(rng.standard_normal((rows, width), np.float32))
        b = jax.device_put(rng.standard_normal((width, width), np.float32))
        seconds = statistics.median(_timed_runs(lambda: matmul(a, b), max(runs, 3), 1))
        shapes[f"{rows}x{width}x{width}"] = 2.0 * rows * width * width / seconds / 1e9
    return {"roofline_gflops": max(shapes.values()), "matmul_gflops": shapes}


def _peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_inference(spec: dict) -> dict:
    """One inference configuration, in this process (the CLI runs it in a subprocess).

    spec: n2d, n3d, batch, topk, runs, warmup, stages (bool), seed, and config (a
    ModelConfig dict) or checkpoint (a path).
    """
    import jax

    from a2gnn_jax.network import model as model_lib

    params, config = load_model(spec)
    n2d, n3d, batch_size, topk = spec["n2d"], spec["n3d"], spec["batch"], spec["topk"]
    samples = batch_size * topk
    host_batch = random_batch(config, n2d, n3d, samples, spec["seed"])
    if topk > 1:
        # One query against topk database images, as the evaluation runs it: the query's
        # part once (the model's shared-query layout), the database images in sequence.
        for key in ("pts2d", "color2d", "mask2d"):
            if key in host_batch:
                host_batch[key] = host_batch[key][:1]
    model_lib.check_batch(host_batch, config)
    inputs = jax.device_put(host_batch)
    module = model_lib.A2GNN(config)
    use_cache = spec.get("database_cache", False)
    database_state, cache_bytes = None, None
    if use_cache:
        # A warm cache: the database side computed once, outside the timing.
        keys3d = {key: value for key, value in inputs.items() if key.endswith("3d")}
        database_state = jax.block_until_ready(jax.jit(lambda p, b: module.apply(
            {"params": p}, b, method="encode_database"))(params, keys3d))
        # What `database_cache.Entry` keeps per image: desc3d and knn_idx at n points.
        cache_bytes = n3d * (config.feature_dim + config.num_neighbors) * 4

    rolls = tuple(spec.get("query_rolls") or ())
    prune = int(spec.get("prune_query") or 0)
    several_passes = bool(rolls) or prune > 0
    start = time.perf_counter()
    if several_passes:
        from a2gnn_jax.evaluation import match_with_rolls
        forward = jax.jit(lambda p, b, s: match_with_rolls(
            module, p, b, s, rolls, config.match_threshold, prune)).lower(
                params, inputs, database_state).compile()
    else:
        # What the evaluation consumes (`evaluation.NetworkMatcher`): `match_probs` only,
        # so XLA drops the other outputs, as it does there.
        forward = jax.jit(lambda p, b, s: model_lib.apply_matcher(module, {"params": p}, b, s)[
            "match_probs"]).lower(params, inputs, database_state).compile()
    compile_s = time.perf_counter() - start
    calls = {"forward": lambda: forward(params, inputs, database_state)}
    _timed_runs(calls["forward"], 0, max(spec["warmup"], 1))
    # Before the stage functions compile: the forward pass's own peak.
    peak_rss_mb = _peak_rss_mb()
    if spec["stages"] and not use_cache and not several_passes:
        calls.update(_stage_calls(config, params, inputs))
    seconds = _interleaved_runs(calls, spec["runs"], spec["warmup"])
    batch_ms = 1000.0 * statistics.median(seconds["forward"])
    stages_ms = {stage: 1000.0 * statistics.median(seconds[stage]) / batch_size
                 for stage in STAGES if stage in seconds}

    roofline = matmul_roofline(samples * max(n2d, n3d), config.feature_dim, spec["runs"],
                               precision=config.compute_dtype)
    flops = model_flops(config, n2d, n3d)
    # XLA's cost analysis counts a loop body once: the top-k program's lax.map over
    # the database images would be undercounted k-fold.
    xla_flops = _xla_flops(forward) if topk == 1 and not several_passes else None
    seconds_per_batch = batch_ms / 1000.0
    gflops_per_s = None if several_passes else flops["total"] * samples / seconds_per_batch / 1e9
    return {
        "n2d": n2d, "n3d": n3d, "batch": batch_size, "topk": topk,
        "precision": config.compute_dtype, "database_cache": use_cache,
        "cache_bytes_per_image": cache_bytes,
        "ms_per_query": batch_ms / batch_size,
        "stages_ms": stages_ms,
        "compile_s": compile_s,
        "peak_rss_mb": peak_rss_mb,
        "samples": samples,
        "ms_per_batch": batch_ms,
        "min_ms_per_query": 1000.0 * min(seconds["forward"]) / batch_size,
        "runs_ms": [1000.0 * s for s in seconds["forward"]],
        "gflop_per_query": {key: value * topk / 1e9 for key, value in flops.items()},
        "gflops_per_s": gflops_per_s,
        "query_rolls_deg": list(rolls),
        "prune_query": prune,
        "xla_gflop_per_query": None if xla_flops is None else xla_flops / batch_size / 1e9,
        "xla_gflops_per_s": None if xla_flops is None else xla_flops / seconds_per_batch / 1e9,
        **roofline,
        "load_avg_1min": os.getloadavg()[0],
        "backend": jax.default_backend(),
    }


def _stage_calls(config: ModelConfig, params, inputs) -> dict[str, Callable[[], Any]]:
    """The four stages of `evaluation.stage_functions` as calls on fixed inputs (each
    stage's inputs come from running the previous ones once, which also compiles them)."""
    import jax

    from a2gnn_jax.evaluation import stage_functions

    encoder, attention, transport, rejection = stage_functions(config)
    desc2d, desc3d = jax.block_until_ready(encoder(params, inputs))
    desc2d, desc3d = jax.block_until_ready(attention(params, inputs, desc2d, desc3d))
    scores = jax.block_until_ready(transport(params, inputs, desc2d, desc3d))
    jax.block_until_ready(rejection(params, inputs, desc2d, desc3d, scores))
    return {
        "encoder": lambda: encoder(params, inputs),
        "attention": lambda: attention(params, inputs, desc2d, desc3d),
        "ot": lambda: transport(params, inputs, desc2d, desc3d),
        "outlier_rejection": lambda: rejection(params, inputs, desc2d, desc3d, scores),
    }


def _interleaved_runs(calls: dict[str, Callable[[], Any]], runs: int,
                      warmup: int) -> dict[str, list[float]]:
    """Seconds of `runs` rounds, each timing every call once in turn, after `warmup`
    untimed rounds. Interleaving spreads a busy machine's load changes over all calls
    alike, so the stage split stays comparable with the whole forward pass."""
    import jax

    for _ in range(warmup):
        for call in calls.values():
            jax.block_until_ready(call())
    seconds: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(runs):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            seconds[name].append(time.perf_counter() - start)
    return seconds


def measure_training(spec: dict) -> dict:
    """One training-step configuration (spec as `measure_inference`, plus rpthres, lr):
    `training.make_train_step` (losses.total_loss, its gradient, Adam) jitted on one
    device, the state donated as in training."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from a2gnn_jax.network import model as model_lib
    from a2gnn_jax import training

    params, config = load_model(spec)
    n2d, n3d, batch_size = spec["n2d"], spec["n3d"], spec["batch"]
    host_batch = random_training_batch(config, n2d, n3d, batch_size, spec["seed"])
    model_lib.check_batch(host_batch, config)
    batch = jax.device_put({key: host_batch[key] for key in training.DEVICE_KEYS})
    optimizer = training.make_optimizer(spec["lr"])
    # create_train_state shares one zero scalar among its counters; donating the
    # state needs every leaf in a buffer of its own.
    state = jax.tree.map(lambda leaf: jnp.array(leaf, copy=True),
                         training.create_train_state(params, optimizer))
    step = jax.jit(training.make_train_step(config, optimizer, spec["rpthres"],
                                            spec.get("microbatches", 1)),
                   donate_argnums=0)

    start = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - start
    carry = {"state": state, "metrics": None}

    def call():
        carry["state"], carry["metrics"] = compiled(carry["state"], batch)
        return carry["metrics"]["loss"]

    step_seconds = _timed_runs(call, spec["runs"], spec["warmup"])
    peak_rss_mb = _peak_rss_mb()
    loss = float(carry["metrics"]["loss"])
    skipped = int(carry["state"].skipped_steps)
    if not np.isfinite(loss) or skipped:
        raise FloatingPointError(f"bench --train: loss {loss}, {skipped} skipped steps on "
                                 "the synthetic batch; the timing would not be of real steps")
    seconds = statistics.median(step_seconds)
    flops = TRAIN_FLOPS_PER_FORWARD * model_flops(config, n2d, n3d)["total"] * batch_size
    # A scan over chunks: XLA would count its body once.
    xla_flops = _xla_flops(compiled) if spec.get("microbatches", 1) == 1 else None
    roofline = matmul_roofline(batch_size * max(n2d, n3d), config.feature_dim, spec["runs"],
                               precision=config.compute_dtype)
    return {
        "n2d": n2d, "n3d": n3d, "batch": batch_size, "microbatches": spec.get("microbatches", 1),
        "precision": config.compute_dtype,
        "steps_per_s": 1.0 / seconds,
        "ms_per_step": 1000.0 * seconds,
        "compile_s": compile_s,
        "peak_rss_mb": peak_rss_mb,
        "runs_ms": [1000.0 * s for s in step_seconds],
        "gflop_per_step": flops / 1e9,
        "gflops_per_s": flops / seconds / 1e9,
        "xla_gflop_per_step": None if xla_flops is None else xla_flops / 1e9,
        "xla_gflops_per_s": None if xla_flops is None else xla_flops / seconds / 1e9,
        **roofline,
        "final_loss": loss,
        "load_avg_1min": os.getloadavg()[0],
        "backend": jax.default_backend(),
    }


# ----------------------------------------------------------------------------- driver
def run_worker(spec: dict) -> dict:
    """Runs `spec` in a fresh `python -m a2gnn_jax.bench --worker` process."""
    return cli.run_worker_process(
        "a2gnn_jax.bench", spec, RESULT_PREFIX,
        f"bench: the worker for {spec['mode']} n2d={spec['n2d']} n3d={spec['n3d']} "
        f"batch={spec['batch']}")


def inference_grid(sizes: Sequence[int], batches: Sequence[int],
                   topks: Sequence[int]) -> list[tuple[int, int, int]]:
    """(n, batch, topk) configurations: every batch at topk 1, and every topk > 1 at
    batch 1 (one query), for every size; batch 1 topk 1 at the largest size always."""
    grid = []
    for n in sorted(set(sizes)):
        configs = [(n, b, 1) for b in sorted(set(batches))]
        configs += [(n, 1, k) for k in sorted(set(topks)) if k > 1]
        if n == max(sizes) and (n, 1, 1) not in configs:
            configs.insert(0, (n, 1, 1))
        grid += configs
    return grid




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m a2gnn_jax.bench",
        description="Time the matcher (or its training step) on synthetic inputs; "
                    "each configuration in a fresh subprocess.")
    parser.add_argument("--sizes", type=positive_int, nargs="+", default=[256, 512, 1024],
                        help="points per side (n 2D keypoints and n 3D points)")
    parser.add_argument("--batch", type=positive_int, nargs="+", default=None,
                        help="queries per batch (default: 1 16; with --train: 16)")
    parser.add_argument("--topk", type=positive_int, nargs="+", default=[1, 10],
                        help="database images per query: the query once, the images in sequence "
                             "in one program (inference only)")
    parser.add_argument("--runs", type=positive_int, default=7, help="timed runs (median)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs after compiling")
    parser.add_argument("--train", action="store_true", help="time the training step instead")
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage split")
    parser.add_argument("--precision", nargs="+", choices=COMPUTE_DTYPES, default=["float32"],
                        help="model.compute_dtype(s) to time, each configuration in each")
    parser.add_argument("--database-cache", action="store_true",
                        help="inference with the database side from a warm per-map cache")
    cli.add_query_rolls_argument(parser)
    cli.add_prune_query_argument(parser)
    parser.add_argument("--config", type=pathlib.Path, default=None,
                        help="model YAML (default: the released A2-GNN, ModelConfig())")
    parser.add_argument("--checkpoint", type=pathlib.Path, default=None,
                        help="time these parameters (our orbax dir or a reference .ckpt)")
    parser.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                        help="model config overrides, e.g. encoder_blocks=2")
    parser.add_argument("--rpthres", type=float, default=0.01, help="--train label threshold")
    parser.add_argument("--lr", type=float, default=1e-3, help="--train Adam learning rate")
    parser.add_argument("--microbatches", type=positive_int, default=1,
                        help="--train: chunks per batch run in sequence (train.microbatches)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=pathlib.Path, default=None, help="write the results here")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    maps = parser.add_argument_group("map size (a2gnn_jax/bench_maps/)")
    maps.add_argument("--map-sizes", type=positive_int, nargs="+", default=None, metavar="D",
                      help="time queries against synthetic maps of D database images each, "
                           "as `localize --map` without --pairs / --prior-poses; with "
                           "--real-scenes, the real map replicated to D images by look-alike "
                           "copies of its scenes")
    maps.add_argument("--real-scenes", type=pathlib.Path, default=None, metavar="DIR",
                      help="instead of synthetic maps: one map of every real scene in DIR "
                           "(<scene>/sparse[/0], <scene>/images; e.g. $A2GNN_SHARED/data), "
                           "--map-queries of each scene's images as leave-one-out queries")
    maps.add_argument("--retrieval", default=None,
                      help="how the shortlist is found: 'exhaustive' (every database image "
                           "matched, the default) or 'coarse' (the colour first stage keeps "
                           "--coarse-shortlist for the network: a2gnn_jax/inference/coarse.py)")
    maps.add_argument("--coarse-shortlist", type=positive_int,
                      default=recipe_lib.DEFAULT_COARSE_SHORTLIST,
                      help="images the coarse first stage keeps (default: %(default)s, the "
                           "recipe's)")
    maps.add_argument("--second-round", action=argparse.BooleanOptionalAction, default=True,
                      help="with --retrieval coarse: the second round from the first pose, "
                           "as localize's default recipe (a2gnn_jax/inference/second_round.py; "
                           "default: on)")
    maps.add_argument("--map-queries", type=positive_int, default=3,
                      help="queries timed per map size, or per scene with --real-scenes "
                           "(default: %(default)s)")
    maps.add_argument("--queries-per-tile", type=positive_int, default=None,
                      help="synthetic maps: queries from one tile at most (default: all the "
                           "generator chose there, the first tiles first)")
    maps.add_argument("--shortlist", type=positive_int, default=10,
                      help="database images kept per query (default: %(default)s)")
    maps.add_argument("--max-matched", type=positive_int, default=2000,
                      help="above this many database images a query is matched against "
                           "a strided sample of this many, its time extrapolated "
                           "(default: %(default)s)")
    maps.add_argument("--batch-size", type=positive_int, default=8,
                      help="query-database pairs per network call (default: %(default)s)")
    maps.add_argument("--sharded", action="store_true",
                      help="rank with the database side spread over every JAX device "
                           "(a2gnn_jax/sharded_retrieval.py)")
    return parser


def _model_config_dict(args) -> dict:
    if args.checkpoint is not None and (args.config is not None or args.overrides):
        raise ConfigError("bench: --checkpoint carries its own model config; "
                          "drop --config / --set")
    data = load_yaml(args.config) if args.config is not None else to_dict(ModelConfig())
    for item in args.overrides:
        apply_override(data, item)
    return to_dict(from_dict(ModelConfig, data, where=str(args.config or "ModelConfig")))


def _optional(value: Optional[float]) -> str:
    return "  n/a" if value is None else f"{value:5.1f}"


def _format_inference(result: dict) -> str:
    stages = " ".join(f"{key}={value:.1f}" for key, value in result["stages_ms"].items())
    from a2gnn_jax.evaluation.report import passes_label
    variant = (" cached" if result["database_cache"] else "") + (
        f" {passes_label(result)}" if passes_label(result) else "")
    return (f"{result['precision']}{variant} n={result['n2d']:>5} batch={result['batch']:>3} "
            f"topk={result['topk']:>3}  "
            f"{result['ms_per_query']:9.1f} ms/query  compile {result['compile_s']:5.1f} s  "
            f"rss {result['peak_rss_mb']:6.0f} MB  {_optional(result['gflops_per_s'])} GFLOP/s "
            f"(xla {_optional(result['xla_gflops_per_s'])}; matmul {result['roofline_gflops']:5.1f})"
            f"  load {result['load_avg_1min']:.1f}  [{stages}]")


def _format_training(result: dict) -> str:
    return (f"{result['precision']} train n={result['n2d']:>5} batch={result['batch']:>3} "
            f"microbatches={result['microbatches']:>2}  "
            f"{result['steps_per_s']:7.3f} steps/s ({result['ms_per_step']:.0f} ms)  "
            f"compile {result['compile_s']:5.1f} s  rss {result['peak_rss_mb']:6.0f} MB  "
            f"{result['gflops_per_s']:6.1f} GFLOP/s (xla {_optional(result['xla_gflops_per_s'])}; "
            f"matmul {result['roofline_gflops']:5.1f})  load {result['load_avg_1min']:.1f}")


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker is not None:
        spec = json.loads(args.worker)
        measure = measure_training if spec["mode"] == "train" else measure_inference
        print(RESULT_PREFIX + json.dumps(measure(spec)), flush=True)
        return 0
    if args.warmup < 0:
        raise ConfigError(f"bench: --warmup must be >= 0, got {args.warmup}")
    config = None if args.checkpoint is not None else _model_config_dict(args)
    if args.map_sizes is not None or args.real_scenes is not None:
        from a2gnn_jax import bench_maps     # imports localize: not in the timing workers
        args.retrieval = bench_maps.check_retrieval(args.retrieval or "exhaustive")
        return bench_maps.run_map_sizes(args, {"config": config, "seed": args.seed,
                                               "checkpoint": None if args.checkpoint is None
                                               else str(args.checkpoint)})
    if args.retrieval is not None:
        raise ConfigError("bench: --retrieval applies to --map-sizes only")
    common = {"runs": args.runs, "warmup": args.warmup, "seed": args.seed, "config": config,
              "checkpoint": None if args.checkpoint is None else str(args.checkpoint),
              "stages": not args.no_stages, "rpthres": args.rpthres, "lr": args.lr,
              "database_cache": args.database_cache, "query_rolls": args.query_rolls,
              "prune_query": args.prune_query}
    precisions = list(dict.fromkeys(args.precision))
    largest = max(args.sizes)
    if args.train:
        batches = args.batch or [DEFAULT_TRAIN_BATCH]
        results = []
        for n in sorted(set(args.sizes)):
            for batch in sorted(set(batches)):
                for precision in precisions:
                    spec = {**common, "mode": "train", "n2d": n, "n3d": n, "batch": batch,
                            "topk": 1, "microbatches": args.microbatches, "precision": precision}
                    results.append(run_worker(spec))
                    print(_format_training(results[-1]), flush=True)
        if args.json is not None:
            args.json.write_text(json.dumps({"train_results": results}, indent=1))
        last = [r for r in results if r["n2d"] == largest][-1]
        print(f"bench: train n={largest} batch={last['batch']} "
              f"steps_per_s={last['steps_per_s']:.3f}")
        return 0

    results = []
    for n, batch, topk in inference_grid(args.sizes, args.batch or [1, 16], args.topk):
        for precision in precisions:
            spec = {**common, "mode": "infer", "n2d": n, "n3d": n, "batch": batch, "topk": topk,
                    "precision": precision}
            results.append(run_worker(spec))
            print(_format_inference(results[-1]), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"results": results}, indent=1))
    headline = next(r for r in results if r["n2d"] == largest and r["batch"] == 1
                    and r["topk"] == 1)
    print(f"bench: n={largest} batch=1 ms_per_query={headline['ms_per_query']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
