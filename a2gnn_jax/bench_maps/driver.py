"""The driver: one map size measured in this process (`measure_map_size`: the map built,
its cache warmed, the queries timed, the figures summed up with the process's memory),
each size in a fresh `python -m a2gnn_jax.bench_maps --worker` subprocess (`run_worker`,
`main`), its line printed (`format_result`) and `bench --map-sizes` over the sizes
(`run_map_sizes`)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import resource
import statistics
import tempfile
import time
from typing import Optional, Sequence

import numpy as np

from a2gnn_jax import cli, localize, metrics
from a2gnn_jax.bench_inputs import load_model
from a2gnn_jax.bench_maps.maps import build_city, build_real_map
from a2gnn_jax.bench_maps.settings import MapBenchSettings
from a2gnn_jax.bench_maps.search import coarse_search, exhaustive_search, time_query, warm_up

RESULT_PREFIX = "BENCH_MAPS_RESULT "


def _rss_mb(field: str) -> Optional[float]:
    """/proc/self/status's `field` (VmRSS, VmHWM) in MB, None where there is none."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_peak_rss() -> bool:
    """Resets the kernel's peak-RSS mark of this process (Linux: clear_refs 5)."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _mean(values) -> Optional[float]:
    values = [value for value in values if value is not None]
    return float(statistics.fmean(values)) if values else None


def _median(values) -> Optional[float]:
    values = [value for value in values if value is not None]
    return float(statistics.median(values)) if values else None


def measure_map_size(settings: MapBenchSettings, model_spec: dict) -> dict:
    """One map size, in this process (the driver runs it in a subprocess).

    model_spec: bench's worker spec fields `checkpoint` or `config` and `seed`
    (`bench_inputs.load_model`)."""
    import os

    from a2gnn_jax.inference.recipe import get_recipe

    params, config = load_model({**model_spec, "precision": "float32"})
    recipe = get_recipe(localize.DEFAULT_RECIPE, topk=settings.shortlist,
                        max_points=settings.max_points,
                        second_round=settings.second_round and settings.retrieval == "coarse")
    start = time.perf_counter()
    if settings.real_scenes is not None:
        city = build_real_map(settings.real_scenes, settings.queries, recipe.max_points,
                              settings.seed, settings.map_size)
    else:
        city = build_city(settings.map_size, settings.queries, settings.tile_images,
                          settings.seed, recipe.max_points, settings.queries_per_tile)
    map_build_s = time.perf_counter() - start
    if not city.queries:
        raise RuntimeError("map bench: no query in the map's first tiles")
    with tempfile.TemporaryDirectory(prefix="a2gnn-bench-maps-") as folder:
        args = argparse.Namespace(no_database_cache=False, map=pathlib.Path(folder) / "map",
                                  database_cache=pathlib.Path(folder) / "cache",
                                  batch_size=settings.batch_size)
        start = time.perf_counter()
        cache = localize.open_database_cache(args, params, config, city.localization_map)
        cache_build_s = time.perf_counter() - start
    matcher = localize.Matcher(params, config, recipe, settings.batch_size,
                               database_cache=cache)
    start = time.perf_counter()
    search = (coarse_search(city, matcher, settings, recipe) if settings.retrieval == "coarse"
              else exhaustive_search(city, matcher, settings))
    shard_build_s = time.perf_counter() - start
    warm_up(matcher, [query.query for query in city.queries], city.localization_map.database)
    if settings.sharded:
        search.retrieve(city.queries[0].query)      # compiles the sharded programs
    build_peak_mb = _peak_rss_mb()      # the reset below also resets getrusage's mark
    peak_reset = _reset_peak_rss()
    rss_warm_mb = _rss_mb("VmRSS")
    per_query = [time_query(query, city, search, recipe, settings.shortlist)
                 for query in city.queries]
    retrieval = [entry["retrieval_ms"] for entry in per_query]
    pose = [entry["pose_ms"] for entry in per_query]
    rights = [entry["right"] for entry in per_query if entry.get("right") is not None]
    reprojection = [entry["reprojection_px"] for entry in per_query
                    if entry.get("reprojection_px") is not None]
    return {
        "map_size": len(city.localization_map.database),
        "source": settings.real_scenes or "synthetic",
        "replicated": settings.real_scenes is not None and settings.map_size is not None,
        "retrieval": settings.retrieval,
        "shortlist_size": settings.shortlist,
        "coarse_shortlist": settings.coarse_shortlist if settings.retrieval == "coarse"
        else None,
        "second_round": recipe.second_round,
        "second_round_ms": _median(entry["second_round_ms"] for entry in per_query),
        "second_rounds_kept": sum(entry["second_round_kept"] for entry in per_query),
        "ms_per_query": _median([r + p + entry["second_round_ms"] for r, p, entry
                                 in zip(retrieval, pose, per_query)]),
        "retrieval_ms": _median(retrieval),
        "first_stage_ms": _median(entry["first_stage_ms"] for entry in per_query),
        "topk_matching_ms": _median(entry["topk_matching_ms"] for entry in per_query),
        "pose_ms": _median(pose),
        "ms_per_matched_image": _median([entry["retrieval_ms"] / search.images_matched
                                         for entry in per_query]),
        "shortlist_recall": _mean(entry["recall"] for entry in per_query),
        "shortlist_hit": _mean(None if entry["recall"] is None else float(entry["recall"] > 0)
                               for entry in per_query),
        "first_stage_recall": _mean(entry.get("first_stage_recall") for entry in per_query),
        "right": sum(rights) if rights else None,
        "auc_5px": (float(metrics.reprojection_auc(reprojection, (5.0,))[0]) if reprojection
                    else None),
        "index_mb": search.index_mb,
        "covisible_per_query": _mean(None if entry["covisible"] is None
                                     else len(entry["covisible"]) for entry in per_query),
        "localized": sum(entry["localized"] for entry in per_query),
        "median_rotation_error_deg": _median(e["rotation_error_deg"] for e in per_query),
        "median_translation_error": _median(e["translation_error"] for e in per_query),
        "queries_timed": len(per_query),
        "extrapolated": search.extrapolated,
        "images_matched": search.images_matched,
        "sharded": settings.sharded,
        "devices": search.devices,
        "shard_build_s": shard_build_s if settings.sharded else None,
        "shard_mb_per_device": search.shard_mb_per_device,
        "peak_rss_mb": max(build_peak_mb, _peak_rss_mb()),
        "query_peak_rss_mb": _rss_mb("VmHWM") if peak_reset else None,
        "rss_warm_mb": rss_warm_mb,
        "cache_mb": cache.nbytes / 1e6,
        "cache_build_s": cache_build_s,
        "map_build_s": map_build_s,
        "points_per_image": float(np.mean([len(image.point_ids) for image in
                                           city.localization_map.database])),
        "batch_size": settings.batch_size,
        "checkpoint": model_spec.get("checkpoint"),
        "load_avg_1min": os.getloadavg()[0],
        "per_query": per_query,
    }


def run_worker(settings: MapBenchSettings, model_spec: dict) -> dict:
    """`measure_map_size` in a fresh `python -m a2gnn_jax.bench_maps --worker` process."""
    spec = {"settings": dataclasses.asdict(settings), "model": model_spec}
    return cli.run_worker_process("a2gnn_jax.bench_maps", spec, RESULT_PREFIX,
                                  f"bench --map-sizes: the worker for D={settings.map_size}")


def format_result(result: dict) -> str:
    def figure(value, spec: str = ".3f") -> str:
        return "n/a" if value is None else format(value, spec)

    variant = (" (extrapolated)" if result["extrapolated"] else "") + (
        f" sharded over {result['devices']} device(s)" if result["sharded"] else "")
    if result["retrieval"] == "coarse":
        variant += (f" (first stage {figure(result['first_stage_ms'], '.1f')} ms, recall "
                    f"{figure(result['first_stage_recall'])} in its {result['coarse_shortlist']})")
        if result.get("second_round"):
            variant += (f" + second round ({figure(result['second_round_ms'], '.1f')} ms, "
                        f"kept for {result['second_rounds_kept']})")
    right = "" if result.get("right") is None else (
        f" ({result['right']} right, AUC@5px {result['auc_5px']:.1f})")
    return (f"map D={result['map_size']:>6} {result['retrieval']}{variant}: "
            f"{result['ms_per_query']:10.1f} ms/query (retrieval {result['retrieval_ms']:.1f}, "
            f"pose {result['pose_ms']:.1f}; {result['ms_per_matched_image']:.1f} ms per "
            f"matched image) recall {figure(result['shortlist_recall'])} (hit "
            f"{figure(result['shortlist_hit'])})  "
            f"localized {result['localized']}/{result['queries_timed']}{right}  "
            f"rss {result['peak_rss_mb']:.0f} MB (querying "
            f"{figure(result['query_peak_rss_mb'], '.0f')})  "
            f"cache {result['cache_mb']:.0f} MB  load {result['load_avg_1min']:.1f}")


def run_map_sizes(args: argparse.Namespace, model_spec: dict) -> int:
    """`bench --map-sizes`: one worker per map size, smallest first; `--json` gets
    {"map_results": [...]}; the last line is `bench: map_size=<largest> ms_per_query=<x>`."""
    results = []
    # A real-scene map without --map-sizes is its scenes once (map_size None).
    sizes = [None] if args.map_sizes is None else sorted(set(args.map_sizes))
    for map_size in sizes:
        settings = MapBenchSettings(map_size=map_size, queries=args.map_queries,
                                    shortlist=args.shortlist, retrieval=args.retrieval,
                                    coarse_shortlist=args.coarse_shortlist,
                                    second_round=args.second_round,
                                    max_matched=args.max_matched, seed=args.seed,
                                    batch_size=args.batch_size, sharded=args.sharded,
                                    real_scenes=None if args.real_scenes is None
                                    else str(args.real_scenes),
                                    queries_per_tile=args.queries_per_tile)
        results.append(run_worker(settings, model_spec))
        print(format_result(results[-1]), flush=True)
        if args.json is not None:      # after every size: a later failure keeps these
            args.json.write_text(json.dumps({"map_results": results}, indent=1))
    print(f"bench: map_size={results[-1]['map_size']} "
          f"ms_per_query={results[-1]['ms_per_query']:.1f}")
    return 0


@cli.tool
def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m a2gnn_jax.bench_maps",
                                     description="worker of `bench --map-sizes`")
    parser.add_argument("--worker", required=True, help="a JSON spec (run_worker)")
    args = parser.parse_args(argv)
    spec = json.loads(args.worker)
    result = measure_map_size(MapBenchSettings(**spec["settings"]), spec["model"])
    print(RESULT_PREFIX + json.dumps(result), flush=True)
    return 0
