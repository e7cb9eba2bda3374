"""Trains the matcher: python train.py --config configs/<name>.yaml --workdir DIR [--set k=v ...]

Re-running the same command continues from the latest checkpoint in DIR (bit for bit as
if never stopped); `--set train.steps=N` with a larger N trains further. The work
directory layout is described in a2gnn_jax/training.py.

Several processes (hosts, or one per GPU): run the same command in each, adding
`--coordinator HOST:PORT --num-processes N --process-id I` (process 0 serves HOST:PORT),
or `--distributed` where the cluster's environment says it (SLURM, Open MPI, ...). Start-up
names the coordinator it waits for and gives up after --distributed-timeout seconds
(default 60). The global batch is split over all processes' devices; each process loads
only its share; checkpoints are written once into the (shared) DIR and process 0 logs the
metrics.
"""
from __future__ import annotations

import sys

from a2gnn_jax.train import coordinator_address, main, process_index  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
