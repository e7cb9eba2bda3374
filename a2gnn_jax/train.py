"""Trains the matcher: python train.py --config configs/<name>.yaml --workdir DIR [--set k=v ...]

(The same command as `python -m a2gnn_jax.train` and the `a2gnn-train` entry point.)

Re-running the same command continues from the latest checkpoint in DIR (bit for bit as
if never stopped); `--set train.steps=N` with a larger N trains further. The work
directory layout is described in a2gnn_jax/training/workdir.py.

Several processes (hosts, or one per GPU): run the same command in each, adding
`--coordinator HOST:PORT --num-processes N --process-id I` (process 0 serves HOST:PORT),
or `--distributed` where the cluster's environment says it (SLURM, Open MPI, ...). Start-up
names the coordinator it waits for and gives up after --distributed-timeout seconds
(default 60). The global batch is split over all processes' devices; each process loads
only its share; checkpoints are written once into the (shared) DIR and process 0 logs the
metrics.
"""
from __future__ import annotations

import argparse
import sys

from a2gnn_jax import cli, compilation_cache
from a2gnn_jax.cli import positive_int
from a2gnn_jax.config import ConfigError
from a2gnn_jax.training import (DEFAULT_DISTRIBUTED_TIMEOUT_S, initialize_distributed,
                                parse_coordinator, train_from_files)


def coordinator_address(text: str) -> str:
    """argparse type: HOST:PORT with a port in 1..65535."""
    try:
        parse_coordinator(text)
    except ConfigError as error:
        raise argparse.ArgumentTypeError(str(error).split(": ", 1)[1]) from None
    return text


def process_index(text: str) -> int:
    """argparse type: an integer >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


@cli.tool
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="experiment YAML (configs/*.yaml)")
    parser.add_argument("--workdir", required=True, help="work directory (created)")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[],
                        metavar="KEY=VALUE", help="dotted overrides, e.g. train.steps=2000")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--validate-start", action="store_true",
                        help="a fresh run first validates the parameters it starts from "
                             "(train.init_from) as step 0, so its best checkpoint is never "
                             "worse than its start")
    launch = parser.add_argument_group("multi-process training")
    launch.add_argument("--coordinator", metavar="HOST:PORT", type=coordinator_address,
                        help="address of process 0's coordination service")
    launch.add_argument("--num-processes", type=positive_int, help="number of processes")
    launch.add_argument("--process-id", type=process_index, help="this process's id, 0..N-1")
    launch.add_argument("--distributed", action="store_true",
                        help="join the processes the cluster's environment describes")
    launch.add_argument("--distributed-timeout", type=positive_int, metavar="SECONDS",
                        default=DEFAULT_DISTRIBUTED_TIMEOUT_S,
                        help="how long to wait for the coordinator and the other processes "
                             "before giving up (default: %(default)s)")
    args = parser.parse_args(argv)
    compilation_cache.enable()
    if args.distributed or args.coordinator or args.num_processes or \
            args.process_id is not None:
        initialize_distributed(args.coordinator, args.num_processes, args.process_id,
                               timeout_s=args.distributed_timeout)
    result = train_from_files(args.config, args.workdir, args.overrides,
                              progress=not args.no_progress,
                              validate_start=args.validate_start)
    print(f"trained to step {result.step}; best step {result.best_step} "
          f"({result.best_metric}); parameters in {result.params_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
