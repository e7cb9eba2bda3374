"""One process of tests/test_distributed.py's multi-process training.

python tests/distributed_worker.py CONFIG WORKDIR READS --coordinator HOST:PORT
    --num-processes N --process-id I [--stop-after STEP]

Joins the processes, trains CONFIG in WORKDIR (shared by all of them), records every
(epoch, index) this process's input pipeline built into READS (JSON), and with
--stop-after ends the process abruptly after that step's checkpoint (os._exit: no
clean-up, as a kill).
"""
from __future__ import annotations

import argparse
import faulthandler
import json
import os
import signal
import threading

from a2gnn_jax import training
from a2gnn_jax.data import pipeline
from a2gnn_jax.experiment import load_experiment


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("config")
    parser.add_argument("workdir")
    parser.add_argument("reads")
    parser.add_argument("--coordinator", required=True)
    parser.add_argument("--num-processes", type=int, required=True)
    parser.add_argument("--process-id", type=int, required=True)
    parser.add_argument("--stop-after", type=int)
    args = parser.parse_args()
    faulthandler.register(signal.SIGUSR1)   # kill -USR1 PID prints where it is
    training.initialize_distributed(args.coordinator, args.num_processes, args.process_id)

    reads, lock = [], threading.Lock()
    load = pipeline._LoadSlot.__call__

    def recording_load(self, slot):
        with lock:
            reads.append([int(slot[0]), int(slot[1])])
        return load(self, slot)

    pipeline._LoadSlot.__call__ = recording_load
    training.train(load_experiment(args.config), args.workdir, progress=False,
                   stop_after=args.stop_after)
    with lock:
        with open(args.reads, "w") as handle:
            json.dump(reads, handle)
    if args.stop_after is not None:
        os._exit(0)


if __name__ == "__main__":
    main()
