"""Trains the matcher: python train.py --config configs/<name>.yaml --workdir DIR [--set k=v ...]

Re-running the same command continues from the latest checkpoint in DIR (bit for bit as
if never stopped); `--set train.steps=N` with a larger N trains further. The work
directory layout is described in a2gnn_jax/training.py.
"""
from __future__ import annotations

import argparse
import sys

from a2gnn_jax.config import ConfigError
from a2gnn_jax.training import train_from_files


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="experiment YAML (configs/*.yaml)")
    parser.add_argument("--workdir", required=True, help="work directory (created)")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[],
                        metavar="KEY=VALUE", help="dotted overrides, e.g. train.steps=2000")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        result = train_from_files(args.config, args.workdir, args.overrides,
                                  progress=not args.no_progress)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"trained to step {result.step}; best step {result.best_step} "
          f"({result.best_metric}); parameters in {result.params_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
