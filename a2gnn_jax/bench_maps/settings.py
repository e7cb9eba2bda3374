"""What one map size's measurement is: `MapBenchSettings`, and the retrievals it can run
(`RETRIEVALS`, `check_retrieval`)."""
from __future__ import annotations

import dataclasses
from typing import Optional

from a2gnn_jax import localize
from a2gnn_jax.inference.recipe import DEFAULT_COARSE_SHORTLIST
from a2gnn_jax.bench_maps.maps import DEFAULT_TILE_IMAGES

RETRIEVALS = ("exhaustive", "coarse")
DEFAULT_QUERIES = 3
DEFAULT_MAX_MATCHED = 2000


def check_retrieval(name: str) -> str:
    """`name` if it is a retrieval this benchmark can run; ValueError otherwise."""
    if name in RETRIEVALS:
        return name
    raise ValueError(f"--retrieval {name!r}: expected one of {', '.join(RETRIEVALS)}")


@dataclasses.dataclass(frozen=True)
class MapBenchSettings:
    """One map size's measurement.

    Attributes:
      map_size: D, database images in the map.
      queries: queries timed (fewer when the first tiles hold fewer).
      shortlist: database images kept per query (the recipe's topk).
      retrieval: "exhaustive" or "coarse" (`RETRIEVALS`; `recipe.retrieval`).
      coarse_shortlist: images the coarse first stage keeps for the network.
      second_round: with "coarse", the second round from the first pose (the recipe's
        `second_round`: `inference.second_round`).
      max_matched: above this many database images a query is matched against a strided
        sample of this many and the time extrapolated.
      tile_images: images per synthetic tile (queries and database images).
      seed: of the tiles (tile i's scene seed derives from (seed, i)).
      batch_size: query-database pairs per network call (`localize --batch-size`).
      max_points: points per side at most (the recipe's `max_points`).
      sharded: rank with the database side spread over every JAX device
        (`sharded_retrieval`) instead of `localize.retrieve`.
      queries_per_tile: queries drawn from one synthetic tile at most (None: all the
        generator chose there, tile after tile; a tile's queries leave it few database
        images to be co-visible with).
      real_scenes: a folder of real scenes (`<scene>/sparse[/0]`, `<scene>/images`): the
        map is all of them together (`maps.build_real_map`), `map_size` None, or replicated
        to `map_size` images by look-alike copies of them.
    """

    map_size: Optional[int]
    queries: int = DEFAULT_QUERIES
    shortlist: int = 10
    retrieval: str = "exhaustive"
    coarse_shortlist: int = DEFAULT_COARSE_SHORTLIST
    second_round: bool = True
    max_matched: int = DEFAULT_MAX_MATCHED
    tile_images: int = DEFAULT_TILE_IMAGES
    seed: int = 0
    batch_size: int = localize.DEFAULT_BATCH_SIZE
    max_points: int = 1024
    sharded: bool = False
    real_scenes: Optional[str] = None
    queries_per_tile: Optional[int] = None

    def __post_init__(self):
        check_retrieval(self.retrieval)
        if self.map_size is None and self.real_scenes is None:
            raise ValueError("map bench: a synthetic map needs its map_size")
        for name in ("map_size", "queries", "shortlist", "max_matched", "tile_images",
                     "batch_size", "max_points", "coarse_shortlist", "queries_per_tile"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"map bench: {name}={getattr(self, name)} must be >= 1")

