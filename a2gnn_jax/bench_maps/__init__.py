"""The cost of a query against a map of D database images (`bench --map-sizes`).

    python -m a2gnn_jax.bench --map-sizes 10 100 1000 [10000] --json OUT
                              [--retrieval exhaustive|coarse] [--coarse-shortlist 10]
                              [--no-second-round]
                              [--map-queries 3] [--shortlist 10] [--max-matched 2000]
                              [--checkpoint CKPT] [--batch-size 8] [--sharded]
    python -m a2gnn_jax.bench --real-scenes DATA --map-queries 2 --retrieval coarse ...
    python -m a2gnn_jax.bench --real-scenes DATA --map-sizes 1000 10000 --retrieval coarse ...

Without `--pairs` or `--prior-poses`, `localize --map` finds a query's database images
itself: exhaustively (the network matches every database image, the `--topk` with the
most accepted matches kept) or coarse-to-fine (a colour first stage,
`inference.coarse`, shortlists `--coarse-shortlist` images and the network ranks only
those). This benchmark measures what either costs as the map grows, on maps it builds
itself:

1. The map: a "city" of synthetic plazas (`data.synthetic.generate_scene`, the training
   scenes' generator), tile after tile, each tile its own scene moved 1 km from the
   others (its 3D point ids offset, so no two tiles share a point), until it holds D
   database images. Each database image is built as a map's is
   (`map.database.database_image`: its tied points, subsampled to the recipe's
   `max_points`). The queries are images of the first tiles the generator chose as
   queries (held out of the database), with their true intrinsics; the same queries at
   every D. With `--real-scenes DIR` the map is instead every real scene in DIR at
   once (`build_real_map`: each scene's COLMAP model and photos, prepared as `localize`
   prepares a model), and the queries are `--map-queries` map images of each scene,
   each left out of its own search (leave-one-out), judged in its scene's model. With
   `--map-sizes` as well, that map is replicated to D images by look-alike copies of its
   scenes (moved, points jittered, recoloured: `maps._copy_of_scene`), the queries still
   the real scenes' photos, never co-visible with a copy.
2. The database side: the per-map database cache, opened, completed and saved in a
   temporary folder as `localize` does for a prepared map (`localize.open_database_cache`),
   so the timed queries run against a warm cache.
3. Per query, timed: `localize.retrieve` and `localize.solve_query` (merge, LO-RANSAC,
   refinement: the `default` recipe). Exhaustive: every database image matched by
   `localize.Matcher`, the `--shortlist` with the most accepted matches kept; it
   matches the shortlist as part of ranking it, so `topk_matching_ms` is 0 and
   `ms_per_query` = `retrieval_ms` + `pose_ms`. Coarse: the first stage (timed apart
   as `first_stage_ms`, its shortlist's recall `first_stage_recall`), then its
   shortlist matched (`topk_matching_ms`), and, as `localize`'s default recipe does
   (`--no-second-round`: off), the second round from its pose
   (`localize.second_round`: the images the pose sees best matched and solved again,
   timed as `second_round_ms` and part of `ms_per_query`; `shortlist_recall` is then
   the recall of the images the kept pose was solved on). The network is compiled before the timed
   queries (one query of each padding bucket the queries use against one database image
   of each bucket the map uses). With `--sharded` the database
   side is spread over every JAX device: exhaustive ranking by
   `sharded_retrieval.retrieve` (the same shortlist; the kept images matched again by
   `localize.Matcher` for their scores), the coarse first stage by
   `sharded_retrieval.ShardedCoarseIndex`.

The truth: a database image is truly co-visible with a query by the generator's own
rule for a query's `topk` (`synthetic._choose_queries`): it shares a fraction of the
query's observed 3D points (the generator's SfM observations) within the scene's
`overlap_range`, ranked by the number shared (ties by name), the first `--shortlist`
kept (`covisible_images`). For real scenes the rule is the same with a share of 5-100 %
of the query's observed points (`REAL_OVERLAP_RANGE`), the query's own image left out.
`shortlist_recall` is the fraction of them in the shortlist, averaged over the queries
(a query with none in the map is left out), `shortlist_hit` the fraction of those
queries whose shortlist holds at least one of them (hloc's recall@k); a real query's
pose is `right` within 5 degrees and 5 % of its scene's camera spread (camera centres).

Above `--max-matched` database images a query is not matched exhaustively (minutes per
query): it is matched against an evenly strided sample of `--max-matched` of them, and
`retrieval_ms` is that time scaled by D / sample (matching costs the same per image:
each batch is independent); `extrapolated` is then true and the recall figures and the
pose errors are None (the shortlist of a sample is not the map's). The map and its
cache are still built whole, so the memory figures are measured.

Coarse retrieval matches only its shortlist, so it is never extrapolated.

Per map size (JSON `map_results`): `map_size`, `source`, `retrieval`,
`coarse_shortlist`, `ms_per_query`, `retrieval_ms`, `first_stage_ms`,
`topk_matching_ms`, `pose_ms`, `shortlist_recall`, `shortlist_hit`, `first_stage_recall`,
`right`,
`auc_5px` (real scenes: evaluate.py's AUC of the reprojection error of each query's own
SfM matches under its pose, failures infinite),
`second_round` (whether it ran), `second_round_ms`, `second_rounds_kept` (queries
whose pose came from it), `index_mb` (the first stage's embeddings and the second
round's point index), `covisible_per_query`,
`peak_rss_mb` (the worker process's peak, building included), `query_peak_rss_mb`
(the peak while querying the warm map, where the kernel can reset the mark, else None),
`cache_mb` (the cache's entries in memory), `cache_build_s`, `map_build_s`,
`queries_timed`, `extrapolated`, `images_matched` per query, `sharded` and
`devices`, the pose errors and `load_avg_1min`, and per query its shortlist
(`per_query`). Every map size runs in a fresh subprocess, so its memory is its own.
Parameters: `--checkpoint` (the recall means something only with trained weights), else
random ones in the model's shapes, as the rest of `bench`.

One module per part, imports running one way down this list (a module imports only
modules above it):

- `maps`: the maps and their truth: `BenchQuery`, `BenchMap`, the synthetic city
  (`tile_offset`, `tile_scene`, `build_city`), the real scenes (`build_real_map`) and the
  co-visibility truth (`covisible_images`, `shortlist_recall`);
- `settings`: `MapBenchSettings`, `RETRIEVALS` and `check_retrieval`;
- `search`: `Search`, `strided_sample`, `exhaustive_search`, `coarse_search`, `warm_up`
  and `time_query` (one query timed and judged);
- `driver`: `measure_map_size` (one map size in this process), the worker subprocess
  (`run_worker`, `main`: `python -m a2gnn_jax.bench_maps --worker`), `format_result` and
  `run_map_sizes` (`bench --map-sizes`).

The public names of the four are re-exported here (`bench_maps.build_city`). A re-export
is a second reference: to monkeypatch a name, patch the module that reads it
(`bench_maps.driver.build_city`, which `measure_map_size` calls), not this package.
"""
# The module's imports that its users read through it (`bench_maps.synthetic`,
# `bench_maps.database_image`), and the two helpers the tests call.
from a2gnn_jax.data import synthetic
from a2gnn_jax.map.database import database_image
from a2gnn_jax.bench_maps.maps import (DEFAULT_TILE_IMAGES, POINT_ID_STRIDE,
                                       REAL_OVERLAP_RANGE, TILE_GRID_WIDTH, TILE_SPACING_M,
                                       BenchMap, BenchQuery, build_city, build_real_map,
                                       covisible_images, shortlist_recall, tile_offset,
                                       tile_scene)
from a2gnn_jax.bench_maps.maps import _bench_query, _moved_database_image
from a2gnn_jax.bench_maps.settings import (DEFAULT_MAX_MATCHED, DEFAULT_QUERIES, RETRIEVALS,
                                           MapBenchSettings, check_retrieval)
from a2gnn_jax.bench_maps.search import (Search, coarse_search, exhaustive_search,
                                         strided_sample, time_query, warm_up)
from a2gnn_jax.bench_maps.driver import (RESULT_PREFIX, format_result, main,
                                         measure_map_size, run_map_sizes, run_worker)

__all__ = [
    # maps
    "DEFAULT_TILE_IMAGES", "POINT_ID_STRIDE", "REAL_OVERLAP_RANGE", "TILE_GRID_WIDTH",
    "TILE_SPACING_M", "BenchMap", "BenchQuery", "build_city", "build_real_map",
    "covisible_images", "shortlist_recall", "tile_offset", "tile_scene",
    # settings
    "DEFAULT_MAX_MATCHED", "DEFAULT_QUERIES", "RETRIEVALS", "MapBenchSettings",
    "check_retrieval",
    # search
    "Search", "coarse_search", "exhaustive_search", "strided_sample", "time_query", "warm_up",
    # driver
    "RESULT_PREFIX", "format_result", "main", "measure_map_size", "run_map_sizes",
    "run_worker",
]
