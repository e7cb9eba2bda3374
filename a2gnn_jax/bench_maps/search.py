"""The search and the per-query measurement: how the timed queries find their shortlist
(`Search`: `exhaustive_search`, `coarse_search`, over a `strided_sample` above
`max_matched`), the network compiled before them (`warm_up`), and one query timed and
judged (`time_query`: its result fields)."""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, Optional, Sequence

import numpy as np

from a2gnn_jax import localize, metrics, sharded_retrieval
from a2gnn_jax.data.batching import bucket_size
from a2gnn_jax.inference.recipe import InferenceRecipe
from a2gnn_jax.map.database import DatabaseImage, LocalizationMap
from a2gnn_jax.bench_maps.maps import BenchMap, BenchQuery, covisible_images, shortlist_recall
from a2gnn_jax.bench_maps.settings import MapBenchSettings


def warm_up(matcher: localize.Matcher, queries: Sequence[localize.QueryImage],
            database: Sequence[DatabaseImage]) -> None:
    """Compiles the matcher for each padding bucket the queries use against each one the
    database uses, in both layouts a chunk can take (`NetworkMatcher.inputs`: one real
    image, or several sharing the query), so no timed query compiles."""
    images, firsts = {}, {}
    for image in database:
        images.setdefault(bucket_size(len(image.point_ids), matcher.buckets), image)
    for query in queries:
        firsts.setdefault(bucket_size(query.num_keypoints, matcher.buckets), query)
    for query in firsts.values():
        for image in images.values():
            matcher(query, [image])
            matcher(query, [image, image])


def strided_sample(database: Sequence[DatabaseImage], count: int) -> list[DatabaseImage]:
    """`count` database images evenly spread over `database` (all when it holds fewer)."""
    if len(database) <= count:
        return list(database)
    picks = np.unique(np.linspace(0, len(database) - 1, count).round().astype(int))
    return [database[i] for i in picks]


@dataclasses.dataclass
class Search:
    """How the timed queries find their shortlist.

    Attributes:
      retrieve: query -> (database images kept, their scores), `localize.retrieve`'s.
      images_matched: database images it matches per query (a strided sample of the map
        above `max_matched`).
      extrapolated: it searches a sample; the time is scaled to the whole map.
      devices: devices the database side is spread over (1: `localize.retrieve` itself).
      shard_mb_per_device: the most MB of the sharded database side one device holds
        (None when not sharded).
      first_stage: query -> the names the coarse first stage keeps (None: exhaustive).
      index_mb: the first stage's index in memory (its second round's point index
        included).
      second_round: (query, databases, scores, solution, memo) -> the second round's
        (databases, scores, solution, points) or None (`localize.second_round`; None:
        no second round).
    """

    retrieve: Callable[[localize.QueryImage], tuple[list, list]]
    images_matched: int
    extrapolated: bool
    devices: int = 1
    shard_mb_per_device: Optional[float] = None
    first_stage: Optional[Callable[[localize.QueryImage], list[str]]] = None
    index_mb: float = 0.0
    second_round: Optional[Callable] = None


def exhaustive_search(city: BenchMap, matcher: localize.Matcher,
                      settings: MapBenchSettings) -> Search:
    """`localize.retrieve` without pairs or prior poses over the city (or over a strided
    sample of `max_matched` of its images); with `settings.sharded`, ranked with the
    database side spread over every device (`sharded_retrieval`)."""
    localization_map = city.localization_map
    extrapolated = len(localization_map.database) > settings.max_matched
    searched = localization_map
    if extrapolated:
        sample = strided_sample(localization_map.database, settings.max_matched)
        searched = LocalizationMap(name=localization_map.name, database=sample, cameras={},
                                   detection=localization_map.detection)
    if not settings.sharded:
        return Search(lambda query: localize.retrieve(query, searched, None, settings.shortlist,
                                                      matcher),
                      len(searched.database), extrapolated)
    sharded = sharded_retrieval.ShardedDatabase(matcher, searched.database,
                                                sharded_retrieval.device_mesh())
    return Search(lambda query: sharded_retrieval.retrieve(query, sharded, settings.shortlist,
                                                           matcher),
                  len(searched.database), extrapolated, sharded.num_devices,
                  max(sharded.bytes_per_device().values()) / 1e6)


def coarse_search(city: BenchMap, matcher: localize.Matcher, settings: MapBenchSettings,
                  recipe: InferenceRecipe) -> Search:
    """`localize.retrieve` with the coarse first stage (`inference.coarse`): the
    `coarse_shortlist` best-scored images matched by the network, the `shortlist` with
    the most accepted matches kept. Its `first_stage` returns the coarse shortlist's
    names (timed apart: the colour embedding and the scores of every image). With
    `settings.sharded` the first stage's embeddings are spread over every device
    (`sharded_retrieval.ShardedCoarseIndex`). With the recipe's `second_round`, its
    `point_index` (`localize.second_round_index`)."""
    localization_map = city.localization_map
    index = localize.coarse_index_of(localization_map)
    point_index = localize.second_round_index(recipe, localization_map, index)
    devices, shard_mb = 1, None
    if settings.sharded:
        index = sharded_retrieval.ShardedCoarseIndex(index, sharded_retrieval.device_mesh())
        devices, shard_mb = index.num_devices, max(index.bytes_per_device().values()) / 1e6

    def first_stage(query: localize.QueryImage) -> list[str]:
        return [index.names[i]
                for i in localize.coarse_candidates(query, index, settings.coarse_shortlist)]

    return Search(lambda query: localize.retrieve(query, localization_map, None,
                                                  settings.shortlist, matcher, None, index,
                                                  settings.coarse_shortlist),
                  min(settings.coarse_shortlist, len(localization_map.database)), False,
                  devices, shard_mb, first_stage=first_stage,
                  index_mb=(index.nbytes + (point_index.nbytes if point_index else 0)) / 1e6,
                  second_round=None if point_index is None else functools.partial(
                      localize.second_round, localization_map=localization_map,
                      matcher=matcher, recipe=recipe, point_index=point_index))


def time_query(bench_query: BenchQuery, city: BenchMap, search: Search, recipe,
               shortlist_size: int) -> dict:
    """One query against the city: `search.retrieve` then `localize.solve_query`, each
    timed; the shortlist's recall and the pose's errors."""
    localization_map = city.localization_map
    query = bench_query.query
    first_stage_ms, coarse_names = 0.0, None
    if search.first_stage is not None:
        start = time.perf_counter()
        coarse_names = search.first_stage(query)
        first_stage_ms = 1000.0 * (time.perf_counter() - start)
    start = time.perf_counter()
    databases, scores = search.retrieve(query)
    retrieved = time.perf_counter()
    memo: dict = {}
    solution, _ = localize.solve_query(query, databases, scores, recipe, memo=memo)
    solved = time.perf_counter()
    second_kept, second_round_ms = False, 0.0
    if search.second_round is not None:
        second = search.second_round(query, databases=databases, scores=scores,
                                     solution=solution, memo=memo)
        second_round_ms = 1000.0 * (time.perf_counter() - solved)
        if second is not None:
            databases, scores, solution, _ = second
            second_kept = True
    retrieval_ms = 1000.0 * (retrieved - start)
    if search.extrapolated:
        retrieval_ms *= len(localization_map.database) / search.images_matched
    shortlist = [image.name for image in databases]
    result = {"query": query.name, "retrieval_ms": retrieval_ms,
              "first_stage_ms": first_stage_ms,
              "topk_matching_ms": retrieval_ms - first_stage_ms if coarse_names is not None
              else 0.0,
              "pose_ms": 1000.0 * (solved - retrieved),
              "second_round_ms": second_round_ms, "second_round_kept": second_kept,
              "images_matched": search.images_matched, "shortlist": shortlist,
              "localized": bool(solution.success), "inliers": int(solution.num_inliers or 0),
              "rotation_error_deg": None, "translation_error": None}
    if search.extrapolated:
        result.update(covisible=None, recall=None, first_stage_recall=None)
        return result
    names = [image.name for image in localization_map.database
             if image.name != query.map_name]
    covisible = covisible_images(bench_query.observed, names,
                                 [city.observed[name] for name in names],
                                 bench_query.overlap_range, shortlist_size)
    result["covisible"] = covisible
    result["recall"] = shortlist_recall(shortlist, covisible)
    result["first_stage_recall"] = (None if coarse_names is None
                                    else shortlist_recall(coarse_names, covisible))
    result["right"] = None
    result["reprojection_px"] = None
    if bench_query.truth_pixels is not None:
        result["reprojection_px"] = (metrics.mean_reprojection_error_px(
            bench_query.truth_pixels, bench_query.truth_xyz, query.K, solution.R, solution.t)
            if solution.success else float("inf"))
    if solution.success:
        result["rotation_error_deg"] = float(metrics.rotation_error_deg(bench_query.R,
                                                                        solution.R))
        result["translation_error"] = float(metrics.translation_error(bench_query.t,
                                                                      solution.t))
        if bench_query.tolerance is not None:
            centre_error = np.linalg.norm(bench_query.R.T @ bench_query.t
                                          - solution.R.T @ solution.t)
            result["right"] = bool(result["rotation_error_deg"] <= 5.0
                                   and centre_error <= bench_query.tolerance)
    elif bench_query.tolerance is not None:
        result["right"] = False
    return result
