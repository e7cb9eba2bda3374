"""The user's path on a scene: `map build` on two thirds of its photos, `map finetune`,
`localize --map` on the other third, poses judged in the scene's own COLMAP model.

    python experiments/user_path.py SCENE --out OUT [--minutes 10] [--checkpoint weights/a2gnn]
        [--shared ../shared]

Steps (commands logged in OUT/SCENE/log.txt):
1. `map build --images SCENE/images --out OUT/SCENE/map --query-every 3` (every third
   photo by name held out, listed in map/held_out.txt);
2. `localize --map MAP --queries <held out> --checkpoint CKPT` (the shipped weights);
3. `map finetune MAP --images SCENE/images --checkpoint CKPT --minutes M`;
4. `localize --map MAP --queries <held out>` (the map's fine-tuned weights);
5. each pose file aligned to SCENE/sparse/0 (`scripts/align_poses.py`'s similarity of
   the map photos' camera centres) and counted right within 5 deg and 5 % of the scene's
   camera spread (the median distance of its camera centres from their median).
Writes OUT/SCENE/user_path.json: per weights, queries, localised, right, and the
fine-tune's steps, minutes and validation AUCs.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import pycolmap

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "scripts"))
sys.path.insert(0, str(REPO_ROOT))

import align_poses  # noqa: E402
from a2gnn_jax import metrics  # noqa: E402
from a2gnn_jax.localize import read_poses, status_path  # noqa: E402

ROTATION_DEG, SPREAD_FRACTION = 5.0, 0.05


def run(command: list[str], log: pathlib.Path) -> float:
    started = time.monotonic()
    with open(log, "a") as stream:
        stream.write("$ " + " ".join(command) + "\n")
        stream.flush()
        code = subprocess.call(command, stdout=stream, stderr=subprocess.STDOUT, cwd=REPO_ROOT)
    if code not in (0, 1):      # localize exits 1 when no query was localised
        raise SystemExit(f"exit {code}: {' '.join(command)} (log: {log})")
    return time.monotonic() - started


def judge(map_dir: pathlib.Path, poses_path: pathlib.Path, reference_dir: pathlib.Path) -> dict:
    """Localised and right (5 deg, 5 % of the camera spread) among the status table's
    queries, in the reference model's frame."""
    ours = pycolmap.Reconstruction(str(map_dir / "sparse" / "0"))
    reference = pycolmap.Reconstruction(str(reference_dir))
    truth, mapped = align_poses.reference_poses(reference), align_poses.reference_poses(ours)
    common = sorted(set(truth) & set(mapped))
    centres = np.asarray([align_poses.centre(*truth[name]) for name in common])
    spread = float(np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1)))
    sim = pycolmap.align_reconstructions_via_proj_centers(ours, reference, 0.05 * spread)
    with open(status_path(poses_path), newline="") as stream:
        status = list(csv.DictReader(stream, delimiter="\t"))
    localized = read_poses(poses_path) if poses_path.is_file() else {}
    rows = []
    for row in status:
        name = pathlib.PurePosixPath(row["name"]).name
        entry = dict(name=name, intrinsics=row["intrinsics"], localised=row["name"] in localized)
        if entry["localised"] and sim is not None:
            R, t = align_poses.to_reference(sim, *localized[row["name"]])
            R_true, t_true = truth[name]
            entry["rotation_deg"] = float(metrics.rotation_error_deg(R_true, R))
            entry["position"] = float(np.linalg.norm(align_poses.centre(R, t)
                                                     - align_poses.centre(R_true, t_true)))
            entry["right"] = (entry["rotation_deg"] <= ROTATION_DEG
                              and entry["position"] <= SPREAD_FRACTION * spread)
        else:
            entry["right"] = False
        rows.append(entry)
    return dict(queries=len(rows), localised=sum(row["localised"] for row in rows),
                right=sum(row["right"] for row in rows), spread=spread, rows=rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--checkpoint", default="weights/a2gnn")
    parser.add_argument("--shared", type=pathlib.Path,
                        default=pathlib.Path(os.environ.get("A2GNN_SHARED", "../shared")))
    args = parser.parse_args()
    scene_dir = (args.shared / "data" / args.scene).resolve()
    images, reference = scene_dir / "images", scene_dir / "sparse" / "0"
    base = (args.out / args.scene).resolve()
    base.mkdir(parents=True, exist_ok=True)
    log, map_dir = base / "log.txt", base / "map"
    python = sys.executable
    result: dict = {}
    if not (map_dir / "map.npz").is_file():
        result["build_s"] = run([python, "-m", "a2gnn_jax.map", "build", "--images", str(images),
                                 "--out", str(map_dir), "--query-every", "3", "--no-progress"],
                                log)
    queries = [str(images / name) for name in (map_dir / "held_out.txt").read_text().split()]
    localize = [python, "-m", "a2gnn_jax.localize", "--map", str(map_dir), "--queries",
                *queries, "--overwrite"]
    run(localize + ["--checkpoint", args.checkpoint, "--out", str(base / "shipped.txt")], log)
    result["shipped"] = judge(map_dir, base / "shipped.txt", reference)
    result["finetune_s"] = run(
        [python, "-m", "a2gnn_jax.map", "finetune", str(map_dir), "--images", str(images),
         "--checkpoint", args.checkpoint, "--minutes", str(args.minutes), "--no-progress"], log)
    extra_path = map_dir / "finetuned" / "extra.json"
    if extra_path.is_file():
        result["finetune"] = json.loads(extra_path.read_text())
        run(localize + ["--out", str(base / "finetuned.txt")], log)
        result["finetuned"] = judge(map_dir, base / "finetuned.txt", reference)
    (base / "user_path.json").write_text(json.dumps(result, indent=1) + "\n")
    summary = {key: (value["localised"], value["right"], value["queries"])
               for key, value in result.items() if isinstance(value, dict) and "right" in value}
    print(f"{args.scene}: (localised, right, queries) {summary}; fine-tune "
          f"{result['finetune_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
