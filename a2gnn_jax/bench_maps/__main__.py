"""`python -m a2gnn_jax.bench_maps --worker SPEC`: one map size's worker (`driver.main`)."""
import sys

from a2gnn_jax.bench_maps.driver import main

if __name__ == "__main__":
    sys.exit(main())
