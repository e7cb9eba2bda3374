"""`python -m a2gnn_jax.localize`: the command (`command.main`)."""
import sys

from a2gnn_jax.localize.command import main

if __name__ == "__main__":
    sys.exit(main())
