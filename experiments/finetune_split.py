"""Fine-tuning on a map, judged on photos the map never held: k-fold splits of a scene.

    python experiments/finetune_split.py SCENE --out OUT [--folds 3] [--fold F ...]
        [--minutes 10] [--checkpoint weights/a2gnn] [--shared ../shared]

For each fold f of the scene's registered photos sorted by name (photo i is a query of
fold i % folds): the COLMAP model without the fold's queries becomes the map
(`map export`; the points only queries saw are dropped), `map finetune` trains on it for
`--minutes`, and `evaluate.py` scores the shipped weights, the fine-tuned ones (also with
the shipped ones as their fallback, as `localize --map` uses them), the oracle and SIFT
mutual NN on the fold's queries, each matched against the map's photos
only (a pairs file: the map photos ranked by the 3D points they share with the query in
the full model). With --folds 3 every photo is a query once against a map of the other
two thirds. Writes OUT/SCENE/fold{f}/{model,map,eval,results}; `experiments/kept_apart.py
OUT/SCENE/fold*/results` pools the folds.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import pycolmap

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax.map import finetune  # noqa: E402


def fold_queries(names: list[str], folds: int, fold: int) -> list[str]:
    return [name for index, name in enumerate(sorted(names)) if index % folds == fold]


def write_pairs(model_dir: pathlib.Path, queries: list[str], path: pathlib.Path) -> None:
    """Each query against the other (map) photos, most shared 3D points first."""
    model = pycolmap.Reconstruction(str(model_dir))
    seen = {image.name: {point.point3D_id for point in image.points2D if point.has_point3D()}
            for image in model.images.values()}
    lines = []
    for query in queries:
        ranked = sorted(((-len(seen[query] & points), name) for name, points in seen.items()
                         if name not in queries and seen[query] & points))
        lines += [f"{query} {name}\n" for _, name in ranked[:10]]
    path.write_text("".join(lines))


def run(command: list[str], log: pathlib.Path) -> float:
    started = time.monotonic()
    with open(log, "a") as stream:
        stream.write("$ " + " ".join(command) + "\n")
        stream.flush()
        code = subprocess.call(command, stdout=stream, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    if code != 0:
        raise SystemExit(f"exit {code}: {' '.join(command)} (log: {log})")
    return time.monotonic() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--folds", type=int, default=3)
    parser.add_argument("--fold", type=int, nargs="*", default=None)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--checkpoint", default="weights/a2gnn")
    parser.add_argument("--recipes", nargs="*", default=["default"])
    parser.add_argument("--preset", default="default", help="map finetune --preset")
    parser.add_argument("--shared", type=pathlib.Path,
                        default=pathlib.Path(os.environ.get("A2GNN_SHARED", "../shared")))
    args = parser.parse_args()
    scene_dir = (args.shared / "data" / args.scene).resolve()
    model_dir, images = scene_dir / "sparse" / "0", scene_dir / "images"
    names = [image.name for image in pycolmap.Reconstruction(str(model_dir)).images.values()]
    python = sys.executable
    for fold in args.fold if args.fold is not None else range(args.folds):
        base = (args.out / args.scene / f"fold{fold}").resolve()
        base.mkdir(parents=True, exist_ok=True)
        log = base / "log.txt"
        queries = fold_queries(names, args.folds, fold)
        (base / "queries.txt").write_text("".join(f"{name}\n" for name in queries))
        timing = {}
        if not (base / "map" / "map.npz").is_file():
            count = finetune.model_without_images(model_dir, set(queries), base / "model")
            run([python, "-m", "a2gnn_jax.map", "export", "--model", str(base / "model"),
                 "--images", str(images), "--out", str(base / "map"), "--no-progress"], log)
            print(f"{args.scene} fold {fold}: map of {count} photos, {len(queries)} queries")
        timing["finetune_s"] = run(
            [python, "-m", "a2gnn_jax.map", "finetune", str(base / "map"), "--model",
             str(base / "model"), "--images", str(images), "--checkpoint", args.checkpoint,
             "--minutes", str(args.minutes), "--preset", args.preset, "--no-progress"], log)
        if not (base / "eval" / "datasets.yml").is_file():
            write_pairs(model_dir, queries, base / "pairs.txt")
            run([python, "-m", "a2gnn_jax.prepare", "colmap", "--model", str(model_dir),
                 "--images", str(images), "--out", str(base / "eval"), "--scene", args.scene,
                 "--pairs", str(base / "pairs.txt"), "--split", "test"], log)
        checkpoints = ["--checkpoint", args.checkpoint]
        if (base / "map" / "finetuned").is_dir():
            # With the start weights as its fallback too: what `localize --map` does.
            checkpoints += ["--checkpoint", str(base / "map" / "finetuned"),
                            "--fallback-checkpoint", args.checkpoint]
        for recipe in args.recipes:
            out = base / f"results_{recipe}"
            run([python, "evaluate.py", "--data", str(base / "eval"), "--split", "test",
                 *checkpoints, "--recipe", recipe, "--topk", "1", "10", "--oracle", "--sift",
                 "--out", str(out), "--overwrite", "--no-progress"], log)
        (base / "timing.json").write_text(json.dumps(timing) + "\n")
        print(f"{args.scene} fold {fold}: done ({timing})")


if __name__ == "__main__":
    main()
