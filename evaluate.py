"""The localisation benchmark, run from the repository: `python evaluate.py [options]`.

The command is `a2gnn_jax/evaluate.py` (also `python -m a2gnn_jax.evaluate` and
`a2gnn-evaluate`; its docstring and `--help` give the options); this file passes it the
shipped weights beside it (weights/).
"""
from __future__ import annotations

import pathlib
import sys

from a2gnn_jax import cli
from a2gnn_jax import evaluate
from a2gnn_jax.evaluate import parse_args  # noqa: F401 (the command's parser)

HERE = pathlib.Path(__file__).resolve().parent   # the shipped weights: HERE / "weights"


def shipped_args() -> list[str]:
    """The no-argument run: the weights beside this file on the demo scene."""
    return evaluate.shipped_args(HERE / "weights")


@cli.tool
def main(argv=None) -> int:
    return evaluate.run(sys.argv[1:] if argv is None else list(argv), HERE / "weights")


if __name__ == "__main__":
    raise SystemExit(main())
