"""Trains the matcher, run from the repository: `python train.py --config configs/<name>.yaml
--workdir DIR [--set k=v ...]`.

The command is `a2gnn_jax/train.py` (also `python -m a2gnn_jax.train` and `a2gnn-train`;
its docstring and `--help` give the options and the multi-process launch).
"""
from __future__ import annotations

import sys

from a2gnn_jax.train import main

if __name__ == "__main__":
    sys.exit(main())
