"""The benchmark tool: FLOP count against the issue's figures, input builders, and a
tiny end-to-end run of the CLI (fields and last line only; timings are not asserted)."""
from __future__ import annotations

import json
import re
import subprocess
import sys

import chex
import numpy as np
import pytest

from a2gnn_jax import bench, bench_inputs
from a2gnn_jax.config import ModelConfig

GIGA = 1e9


def test_flop_count_matches_the_issue_figures_at_1024():
    # Issue 6: encoders 4.8, self layers 14.2, cross 1.8 GFLOP per query at 1024 x 1024.
    flops = bench.model_flops(ModelConfig(), 1024, 1024)
    assert flops["encoder"] / GIGA == pytest.approx(4.8, abs=0.05)
    assert flops["self_layers"] / GIGA == pytest.approx(14.2, abs=0.05)
    assert flops["cross_layers"] / GIGA == pytest.approx(1.8, abs=0.06)
    assert flops["total"] == pytest.approx(sum(v for k, v in flops.items() if k != "total"))
    assert 20.5 < flops["total"] / GIGA < 23.0


@pytest.mark.parametrize("n2d, n3d", [(64, 64), (100, 37)])
def test_flop_count_by_brute_force_enumeration(n2d, n3d):
    # Independent count: list every dense layer of the reference network (rows, in, out).
    dim, k, groups = 128, 9, 3
    ring = k // groups
    def resnet(rows, fan_in, blocks):
        return [(rows, fan_in, dim)] + [(rows, dim, dim)] * (3 * blocks)
    def self_layer(n):
        annular = [(n * groups, ring * 2 * dim, dim), (n, groups * dim, dim)] * 2
        angle = [(n * groups, ring, dim), (n, groups * dim, dim)]
        maxpool = [(n * k, 2 * dim, dim), (n * k, 2 * dim, 2 * dim), (n, 4 * dim, dim)]
        return annular + angle + [(n, 3 * dim, dim)] + maxpool
    def cross(n, m):
        return [(n, dim, dim), (m, dim, dim), (m, dim, dim), (n, dim, dim),
                (n, 2 * dim, 2 * dim), (n, 2 * dim, dim)]
    def total(layers):
        return sum(2 * rows * fan_in * fan_out for rows, fan_in, fan_out in layers)

    flops = bench.model_flops(ModelConfig(), n2d, n3d)
    encoder = sum(total(resnet(n, c, 12)) for n in (n2d, n3d) for c in (2, 3))
    assert flops["encoder"] == encoder
    assert flops["self_layers"] == 2 * (total(self_layer(n2d)) + total(self_layer(n3d)))
    assert flops["cross_layers"] == total(cross(n2d, n3d) + cross(n3d, n2d)) \
        + 2 * 2 * (2 * n2d * n3d * dim)
    assert flops["classifier"] == total(resnet(n2d + n3d, 4, 4) + [(n2d + n3d, dim, 1)])
    assert flops["ot"] == 2 * n2d * n3d * dim + 20 * 14 * (n2d + 1) * (n3d + 1)


def test_flop_count_follows_the_ablation_switches():
    full = bench.model_flops(ModelConfig(), 256, 256)
    gomatch = bench.model_flops(ModelConfig(use_annular_branch=False, use_color_encoder=False,
                                            use_angle_embedding=False), 256, 256)
    assert gomatch["encoder"] == pytest.approx(full["encoder"] / 2, rel=0.01)
    assert gomatch["self_layers"] < full["self_layers"]
    assert gomatch["cross_layers"] == full["cross_layers"]


@pytest.mark.parametrize("n2d, n3d, samples", [(16, 20, 1), (33, 17, 3)])
def test_training_batch_is_a_consistent_padded_batch(n2d, n3d, samples):
    config = ModelConfig()
    batch = bench_inputs.random_training_batch(config, n2d, n3d, samples, seed=1)
    chex.assert_shape([batch["pts2d"], batch["pts3d"]], (samples, None, 2))
    chex.assert_shape(batch["matches_bin"], (samples, n3d + 1, n2d + 1))
    chex.assert_shape(batch["color2d"], (samples, n2d, 3))
    matches = batch["matches_bin"]
    # Every valid 3D row and 2D column is assigned exactly once (a match or its dustbin).
    np.testing.assert_array_equal(matches[:, :n3d, :].sum(axis=2), 1)
    np.testing.assert_array_equal(matches[:, :, :n2d].sum(axis=1), 1)
    assert not matches[:, n3d, n2d].any()
    # A matched keypoint lies within noise of its point's projection (identity pose).
    for s in range(samples):
        rows, cols = np.nonzero(matches[s, :n3d, :n2d])
        world = batch["pts3d_world"][s, rows]
        projected = world[:, :2] / world[:, 2:]
        assert np.abs(batch["pts2d"][s, cols] - projected).max() < 0.02


def test_inference_grid_pairs_topk_with_one_query():
    grid = bench.inference_grid([512, 256], [16, 1], [1, 10])
    assert grid == [(256, 1, 1), (256, 16, 1), (256, 1, 10),
                    (512, 1, 1), (512, 16, 1), (512, 1, 10)]
    assert bench.inference_grid([64], [4], [1])[0] == (64, 1, 1)


def test_cli_smoke_run(tmp_path):
    out = tmp_path / "bench.json"
    command = [sys.executable, "-m", "a2gnn_jax.bench", "--sizes", "64", "--batch", "1",
               "--topk", "1", "--runs", "1", "--warmup", "0", "--json", str(out),
               "--set", "encoder_blocks=1", "classifier_blocks=1", "feature_dim=32"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    last_line = completed.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"bench: n=64 batch=1 ms_per_query=\d+\.\d", last_line), last_line

    results = json.loads(out.read_text())["results"]
    assert len(results) == 1
    result = results[0]
    for field in ("n2d", "n3d", "batch", "topk", "ms_per_query", "stages_ms", "compile_s",
                  "peak_rss_mb"):
        assert field in result, field
    assert (result["n2d"], result["n3d"], result["batch"], result["topk"]) == (64, 64, 1, 1)
    assert set(result["stages_ms"]) == set(bench.STAGES)
    assert all(value > 0 for value in result["stages_ms"].values())
    assert result["ms_per_query"] > 0 and result["compile_s"] > 0
    assert result["peak_rss_mb"] > 50
    assert float(last_line.rsplit("=", 1)[1]) == pytest.approx(result["ms_per_query"], abs=0.05)
    small = ModelConfig(encoder_blocks=1, classifier_blocks=1, feature_dim=32)
    assert result["gflop_per_query"]["total"] == pytest.approx(
        bench.model_flops(small, 64, 64)["total"] / GIGA)
    assert (result["precision"], result["database_cache"]) == ("float32", False)
    assert result["query_rolls_deg"] == [] and result["prune_query"] == 0
    assert result["gflops_per_s"] > 0


def test_cli_both_precisions_with_database_cache_and_query_rolls(tmp_path):
    """Each configuration in each precision, the database side from a warm cache, three
    query passes (the GFLOP/s figures, counted for one pass, are left out)."""
    out = tmp_path / "bench.json"
    command = [sys.executable, "-m", "a2gnn_jax.bench", "--sizes", "32", "--batch", "1",
               "--topk", "1", "--runs", "1", "--warmup", "0", "--json", str(out),
               "--precision", "float32", "bfloat16", "--database-cache",
               "--query-rolls", "-10", "0", "10", "--set", "encoder_blocks=1", "classifier_blocks=1", "feature_dim=32"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    results = json.loads(out.read_text())["results"]
    assert [r["precision"] for r in results] == ["float32", "bfloat16"]
    for result in results:
        assert result["database_cache"] and result["stages_ms"] == {}
        assert result["query_rolls_deg"] == [-10.0, 0.0, 10.0] and result["gflops_per_s"] is None
        assert result["prune_query"] == 0
        assert result["ms_per_query"] > 0
        assert result["cache_bytes_per_image"] == 32 * (32 + 9) * 4   # desc3d + knn_idx


def test_inference_with_query_pruning_records_it():
    """`--prune-query`'s path, in this process: one pass and its pruned one timed, the
    GFLOP/s figures (counted for one pass) and the stage split left out."""
    from a2gnn_jax.config import to_dict
    small = ModelConfig(encoder_blocks=1, classifier_blocks=1, feature_dim=32)
    result = bench.measure_inference({
        "n2d": 32, "n3d": 32, "batch": 1, "topk": 1, "runs": 1, "warmup": 0, "seed": 0,
        "stages": True, "config": to_dict(small), "prune_query": 16})
    assert result["prune_query"] == 16 and result["query_rolls_deg"] == []
    assert result["gflops_per_s"] is None and result["stages_ms"] == {}
    assert result["ms_per_query"] > 0


def test_cli_training_smoke_run(tmp_path):
    out = tmp_path / "train.json"
    command = [sys.executable, "-m", "a2gnn_jax.bench", "--train", "--sizes", "32",
               "--batch", "2", "--runs", "1", "--warmup", "0", "--json", str(out),
               "--set", "encoder_blocks=1", "classifier_blocks=1", "feature_dim=32"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    last_line = completed.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"bench: train n=32 batch=2 steps_per_s=\d+\.\d{3}", last_line), last_line
    result = json.loads(out.read_text())["train_results"][0]
    assert (result["n2d"], result["n3d"], result["batch"]) == (32, 32, 2)
    assert result["steps_per_s"] > 0 and np.isfinite(result["final_loss"])
    small = ModelConfig(encoder_blocks=1, classifier_blocks=1, feature_dim=32)
    assert result["gflop_per_step"] == pytest.approx(
        3 * 2 * bench.model_flops(small, 32, 32)["total"] / GIGA)


def test_a_bad_checkpoint_is_one_error_line_and_exit_2(tmp_path):
    """The worker's bad-input line is the command's: no driver traceback after it."""
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    (checkpoint / "model.yaml").write_text("feature_dim: [\n")
    result = subprocess.run([sys.executable, "-m", "a2gnn_jax.bench", "--checkpoint",
                             str(checkpoint), "--sizes", "16", "--runs", "1", "--warmup", "0"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [line for line in
                                                  result.stderr.strip().splitlines()
                                                  if line.startswith("error: ")]
    assert "model.yaml" in result.stderr and "Traceback" not in result.stderr
