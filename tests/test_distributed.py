"""Multi-process data parallelism: two processes on 127.0.0.1 (CPU devices, gloo
collectives), a tiny model, four steps with a checkpoint at step 2.

Checked: the run (and, marked slow, the run killed after step 2 and re-run) ends at
the parameters of a one-process run on two devices over the same global batches (SGD;
measured against a one-device run instead, 7 entries of a classifier kernel ended
6.8e-5 apart after 4 steps: another summation order tips near-ties of the mutual
assignment, which changes what the classifier is trained on); each process built only
its block of every global batch (from a numpy permutation of the epoch, independent of the pipeline);
the checkpoint's data position is the one-process run's; process 0 alone logged.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest
import yaml

from a2gnn_jax import training
from a2gnn_jax.checkpoints import orbax_io
from a2gnn_jax.config import to_dict
from conftest import subprocess_xla_flags
from helpers import TINY, leaves, tiny_experiment

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
WORKER = pathlib.Path(__file__).with_name("distributed_worker.py")
BATCH, STEPS, EVAL_EVERY, PROCESSES = 4, 4, 2, 2
TIMEOUT_S = 600   # per launch (compiling dominates; bounded so a hang fails)


def experiment():
    config = tiny_experiment(STEPS, EVAL_EVERY)
    return dataclasses.replace(config, train=dataclasses.replace(
        config.train, batch_size=BATCH, val_batch_size=2, optimizer="sgd"))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_processes(config_path, workdir, reads_dir, stop_after=None):
    """Both processes of one launch; returns their reads [(epoch, index), ...]."""
    address = f"127.0.0.1:{free_port()}"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO_ROOT),
               JAX_COMPILATION_CACHE_DIR=str(workdir.parent / "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    # One CPU device per process, compiled at the level of the one-process reference run.
    env["XLA_FLAGS"] = subprocess_xla_flags()
    launched = []
    for process_id in range(PROCESSES):
        command = [sys.executable, str(WORKER), str(config_path), str(workdir),
                   str(reads_dir / f"reads{process_id}.json"), "--coordinator", address,
                   "--num-processes", str(PROCESSES), "--process-id", str(process_id)]
        if stop_after is not None:
            command += ["--stop-after", str(stop_after)]
        launched.append(subprocess.Popen(command, env=env, cwd=REPO_ROOT, text=True,
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    outputs = []
    try:
        for process in launched:
            outputs.append(process.communicate(timeout=TIMEOUT_S)[0])
    finally:
        for process in launched:
            process.kill()
    for process, output in zip(launched, outputs):
        assert process.returncode == 0, output[-4000:]
    return [json.loads((reads_dir / f"reads{p}.json").read_text()) for p in range(PROCESSES)]


def final_state(workdir, config):
    manager = orbax_io.make_checkpoint_manager(workdir / "checkpoints",
                                               keep_best_metric="val_loss")
    with manager:
        template = training.create_train_state(training.fresh_params(TINY, 0),
                                               training.make_optimizer(
                                                   training.OptimizerSettings.of(config.train)))
        step, tree, data_state = orbax_io.restore_latest(manager,
                                                         training.checkpoint_tree(template))
        return step, training.TrainState(**tree), data_state


def _write_config(tmp_path):
    config = experiment()
    config_path = tmp_path / "config.yaml"
    config_path.write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
    reads_dir = tmp_path / "reads"
    reads_dir.mkdir()
    return config, config_path, reads_dir


def _assert_equals_one_process(tmp_path, config, config_path, workdir, reads):
    """The two-process run in `workdir` ended where one process on two devices ends, and
    each process built only its block of every global batch (`reads` per process)."""
    # The reference: one process with two CPU devices, i.e. the same partitioned program
    # on the same two shards of each global batch; only the sum of the two shards'
    # gradients crosses processes, and a sum of two numbers is exact in either order.
    # (That the 2-device step is the 1-device step is test_training's SGD check.)
    reference_dir = tmp_path / "one"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=subprocess_xla_flags("--xla_force_host_platform_device_count=2"))
    one = subprocess.run([sys.executable, "train.py", "--config", str(config_path), "--workdir",
                          str(reference_dir), "--no-progress"], cwd=REPO_ROOT, env=env,
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    step_two, state_two, data_two = final_state(workdir, config)
    step_one, state_one, data_one = final_state(reference_dir, config)
    assert step_two == step_one == STEPS
    assert data_two["loader"] == data_one["loader"]
    for a, b in zip(leaves(state_two.params), leaves(state_one.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)

    # Each process built only its block of each global batch (prefetch reads ahead).
    num_samples, block = config.data.train[0].num_samples, BATCH // PROCESSES
    for process_id in range(PROCESSES):
        assert reads[process_id]
        for epoch, index in reads[process_id]:
            order = np.random.default_rng([config.train.seed, epoch]).permutation(num_samples)
            position = int(np.flatnonzero(order == index)[0])
            assert (position % BATCH) // block == process_id, (process_id, epoch, index)

    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == list(range(1, STEPS + 1))


def test_two_processes_equal_one_process(tmp_path):
    config, config_path, reads_dir = _write_config(tmp_path)
    workdir = tmp_path / "two"
    reads = run_processes(config_path, workdir, reads_dir)
    _assert_equals_one_process(tmp_path, config, config_path, workdir, reads)


@pytest.mark.slow
def test_two_processes_resume_after_kill_and_equal_one_process(tmp_path):
    """Both processes killed after step 2 and the command re-run (resuming is covered in
    one process by test_training's kill-and-resume tests; this adds the processes' data
    positions on resume)."""
    config, config_path, reads_dir = _write_config(tmp_path)
    workdir = tmp_path / "two"
    first = run_processes(config_path, workdir, reads_dir, stop_after=EVAL_EVERY)
    assert sorted(int(p.name) for p in (workdir / "checkpoints").iterdir()
                  if p.name.isdigit()) == [EVAL_EVERY]
    second = run_processes(config_path, workdir, reads_dir)
    _assert_equals_one_process(tmp_path, config, config_path, workdir,
                               [a + b for a, b in zip(first, second)])
    # Together the first launch's processes built every sample of its 2 steps.
    num_samples = config.data.train[0].num_samples
    needed = set(np.random.default_rng([config.train.seed, 0]).permutation(num_samples)[
        :EVAL_EVERY * BATCH].tolist())
    assert needed <= {index for reads in first for epoch, index in reads if epoch == 0}
