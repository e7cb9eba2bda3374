"""Peak memory and throughput of the training input pipeline against the number of scenes.

python experiments/pipeline_memory.py DATA_ROOT [--dataset megadepth_like] [--split train]
    [--scenes 10 50 99] [--batches 20] [--batch-size 16] [--threads 2] [--eager 10]
    [--store STORE]

DATA_ROOT: a released-format data root (experiments/make_megadepth_like.py writes one). Each
figure comes from a fresh process (peak RSS = its `ru_maxrss`):
- build: `scene_store.build_store` of the whole split (once; reused when it exists);
- pipeline, per `--scenes` count: a training source over the queries of the first n
  scenes of the store (`StoredReleasedSource`, training sampling at 1024 points) read by
  `TrainPipeline` for `--batches` batches: peak RSS, samples/s after the first batch,
  scenes mapped at the end;
- eager, per `--eager` count: the same through the scenes loaded whole
  (`gomatch_format.load_scenes` + `ReleasedSource`, what training did before).
Prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import time


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _dataset(args):
    from a2gnn_jax.data import gomatch_format
    return gomatch_format.read_dataset_config(args.root / "datasets.yml", args.dataset)


def _run_pipeline(source, args) -> dict:
    from a2gnn_jax.data.pipeline import TrainPipeline
    pipeline = TrainPipeline(source, args.batch_size, seed=0, buckets=(1024,), prefetch=4,
                             threads=args.threads)
    start, first = time.perf_counter(), None
    for count, batch in enumerate(pipeline, 1):
        if first is None:
            first = time.perf_counter()
        if count == args.batches:
            break
    elapsed = time.perf_counter() - first
    return dict(samples=len(source), samples_per_s=(args.batches - 1) * args.batch_size / elapsed,
                first_batch_s=first - start, skipped=pipeline.skipped.total)


def child(args) -> dict:
    from a2gnn_jax.data import gomatch_format, scene_store, sources
    dataset = None if args.store else _dataset(args)
    settings = dict(npts=(100, 1024), outlier_rate=(0.5, 0.5))
    if args.child == "build":
        start = time.perf_counter()
        folder = scene_store.build_store(args.root, dataset, args.split)
        return dict(folder=str(folder), seconds=time.perf_counter() - start, peak_mb=_peak_mb())
    if args.store:
        names = [scene["name"] for scene in json.loads(
            (args.store / scene_store.STORE_FILE).read_text())["scenes"]][:args.n]
    else:
        names = dataset.splits[args.split][:args.n]
    if args.child == "pipeline":
        store = scene_store.SceneStore(args.store or scene_store.build_store(
            args.root, dataset, args.split))
        queries = {scene.name: scene.query_ids for scene in store.scenes if scene.name in names}
        source = sources.StoredReleasedSource(store, "train", queries=queries, **settings)
        row = _run_pipeline(source, args)
        row.update(mapped=store.num_mapped)
    else:
        subset = gomatch_format.DatasetConfig(**{**dataset.__dict__,
                                                 "splits": {args.split: tuple(names)}})
        scenes = gomatch_format.load_scenes(args.root, subset, args.split, on_bad="skip")
        row = _run_pipeline(sources.ReleasedSource(scenes, "train", **settings), args)
    row.update(peak_mb=_peak_mb())
    return row


def _spawn(args, kind: str, n: int = 0) -> dict:
    command = [sys.executable, __file__, str(args.root), "--dataset", args.dataset, "--split",
               args.split, "--batches", str(args.batches), "--batch-size", str(args.batch_size),
               "--threads", str(args.threads), "--child", kind, "--n", str(n)]
    if args.store:
        command += ["--store", str(args.store)]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode:
        raise RuntimeError(f"{kind} n={n} failed:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=pathlib.Path)
    parser.add_argument("--dataset", default="megadepth_like")
    parser.add_argument("--split", default="train")
    parser.add_argument("--scenes", type=int, nargs="+", default=[10, 50, 99])
    parser.add_argument("--eager", type=int, nargs="*", default=[])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--store", type=pathlib.Path, default=None,
                        help="read this store folder (make_megadepth_like.py --store-out) "
                             "instead of building one from ROOT")
    parser.add_argument("--child", choices=["build", "pipeline", "eager"], help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return 0
    if not args.store:
        build = _spawn(args, "build")
        print(f"store {build['folder']}: built or found in {build['seconds']:.0f} s, "
              f"peak RSS {build['peak_mb']:.0f} MB", flush=True)
    print("| reader | scenes | queries | peak RSS MB | samples/s | first batch s | mapped |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for kind, counts in (("pipeline", args.scenes), ("eager", args.eager)):
        for n in counts:
            row = _spawn(args, kind, n)
            print(f"| {'store (lazy)' if kind == 'pipeline' else 'whole scenes'} | {n} | "
                  f"{row['samples']} | {row['peak_mb']:.0f} | {row['samples_per_s']:.1f} | "
                  f"{row['first_batch_s']:.1f} | {row.get('mapped', '-')} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
