"""Writes a released-format data set with MegaDepth-like sizes (for memory / throughput
measurements of the input pipeline, not for training a useful model).

python experiments/make_megadepth_like.py OUT [--scenes 99] [--images 200] [--queries 100]
    [--points-per-image 2000] [--scene-points 20000] [--distinct 10]
    [--seed 0] [--store-out STORE [--no-released]]

Per scene: `--scene-points` 3D points in a ball, `--images` cameras on a ring around it
looking at its centre (1024 x 768 pixels), each observing the `--points-per-image` points
nearest its bearing (neighbouring cameras share most of them, as covisible MegaDepth
images do), with 1024 keypoints: ~60 % the projections of observed points (0.3 px noise),
the rest at random pixels; the first `--queries` images are queries retrieving their 10
nearest cameras. Written as the released files are: one data file and one
`scene_points3d/train.npy` (a {scene: {point_id: [x, y, z, r, g, b, error]}} pickle) for
the whole split, one `desc_cache/SIFT1024/<scene>.npy` per scene; the datasets.yml entry
is `megadepth_like`, split `train`. The two split-wide pickles are held in memory while
writing (their size is the format's, not this script's choice).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import time

import numpy as np
import yaml

from a2gnn_jax.data import scene_store

WIDTH, HEIGHT, FOCAL, KEYPOINTS, TOPK = 1024, 768, 800.0, 1024, 10


def _camera(azimuth: float, radius: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera on a ring looking at the origin."""
    centre = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def make_scene(rng: np.random.Generator, args) -> tuple[dict, dict, dict]:
    """(data entry {"ims", "qids"}, points {id: row}, features {image_id: {kpts, color}})."""
    count = args.scene_points
    direction = rng.normal(size=(count, 3))
    xyz = direction / np.linalg.norm(direction, axis=1, keepdims=True) * \
        10.0 * rng.uniform(0, 1, (count, 1)) ** (1 / 3)
    rgb = rng.integers(0, 256, (count, 3))
    error = rng.uniform(0.1, 2.0, count)
    point_ids = rng.permutation(np.arange(count) * 7 + 3)        # ids are not row numbers
    table = np.concatenate([xyz, rgb, error[:, None]], axis=1)
    points = dict(zip(point_ids.tolist(), table))     # one row array per point, as released
    point_azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])

    azimuths = np.sort(rng.uniform(-np.pi, np.pi, args.images))
    image_ids = rng.permutation(args.images) * 3 + 1
    ims, features = {}, {}
    for position, (image_id, azimuth) in enumerate(zip(image_ids.tolist(), azimuths)):
        R, t = _camera(azimuth, 30.0, rng.uniform(1.0, 4.0))
        gap = np.abs(np.angle(np.exp(1j * (point_azimuth - azimuth))))
        observed = np.argpartition(gap, args.points_per_image)[:args.points_per_image]
        cam = xyz[observed] @ R.T + t
        pixels = cam[:, :2] / cam[:, 2:] * FOCAL + [WIDTH / 2, HEIGHT / 2]
        inside = np.flatnonzero((cam[:, 2] > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < WIDTH)
                                & (pixels[:, 1] >= 0) & (pixels[:, 1] < HEIGHT))
        detected = rng.choice(inside, min(len(inside), int(0.6 * KEYPOINTS)), replace=False)
        keypoints = np.concatenate([
            pixels[detected] + rng.normal(0, 0.3, (len(detected), 2)),
            rng.uniform([0, 0], [WIDTH, HEIGHT], (KEYPOINTS - len(detected), 2))])
        colors = np.concatenate([rgb[observed][detected],
                                 rng.integers(0, 256, (KEYPOINTS - len(detected), 3))])
        features[image_id] = dict(kpts=keypoints.astype(np.float64),
                                  color=colors.astype(np.uint8))
        nearest = np.argsort(np.abs(np.angle(np.exp(1j * (azimuths - azimuth)))))[1:TOPK + 1]
        fields = dict(name=f"images/{image_id:06d}.jpg", K=K, R=R, t=t, w=WIDTH, h=HEIGHT,
                      pts3d=point_ids[observed].astype(np.int64))
        if position < args.queries:
            fields["topk"] = image_ids[nearest].astype(np.int64)
        ims[image_id] = argparse.Namespace(**fields)
        ims[image_id].detected = detected      # (dropped before writing the data file)
    qids = image_ids[:args.queries].tolist()
    return dict(ims=ims, qids=qids), points, features


def as_scene(name: str, entry: dict, points: dict, features: dict):
    """The `records.Scene` the released reader would give, tying each image's detected
    points to their keypoints directly (the reader ties by mutual nearest neighbours,
    which here picks the same pairs but for rare near-duplicates): what
    `scene_store.write_scene` takes, for `--store-out`."""
    from a2gnn_jax.data.records import ImageRecord, Scene
    ids = np.fromiter(points, np.int64, len(points))
    table = np.stack(list(points.values()))
    images = {}
    for image_id, info in entry["ims"].items():
        feature = features[image_id]
        keypoints, first, inverse = np.unique(feature["kpts"], axis=0, return_index=True,
                                              return_inverse=True)
        detected = info.detected
        tied_keypoint = inverse.reshape(-1)[:len(detected)].astype(np.int64)
        images[image_id] = ImageRecord(
            image_id=image_id, name=info.name, K=info.K, R=info.R, t=info.t, width=info.w,
            height=info.h, keypoints=keypoints, colors=feature["color"][first],
            point_ids=info.pts3d[detected], point_keypoint_index=tied_keypoint,
            topk=getattr(info, "topk", None))
    return Scene(name=name, point_ids=ids, point_xyz=table[:, :3],
                 point_rgb=table[:, 3:6].astype(np.uint8), images=images,
                 query_ids=list(entry["qids"]))


def _copy_scene(entry: dict, points: dict, features: dict) -> tuple[dict, dict, dict]:
    """A scene with its own copy of every array (pickle would store shared ones once)."""
    copy = lambda value: np.array(value) if isinstance(value, np.ndarray) else value  # noqa: E731
    ims = {image_id: argparse.Namespace(**{k: copy(v) for k, v in vars(info).items()})
           for image_id, info in entry["ims"].items()}
    table = np.stack(list(points.values()))
    return (dict(ims=ims, qids=list(entry["qids"])), dict(zip(points, table)),
            {image_id: {k: copy(v) for k, v in feature.items()}
             for image_id, feature in features.items()})


def _save_pickle(path: pathlib.Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.name}.tmp")
    with staging.open("wb") as handle:
        np.save(handle, np.asarray(value, dtype=object), allow_pickle=True)
    staging.rename(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=pathlib.Path, help="data root to create (must not exist)")
    parser.add_argument("--scenes", type=int, default=99)
    parser.add_argument("--images", type=int, default=200)
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--points-per-image", type=int, default=2000)
    parser.add_argument("--scene-points", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--store-out", type=pathlib.Path, default=None,
                        help="also write the scene store (data.scene_store) here directly, "
                             "skipping the one-time validation pass over the released files")
    parser.add_argument("--no-released", action="store_true",
                        help="with --store-out: write only the store (scenes past --distinct "
                             "are file copies of the generated ones)")
    parser.add_argument("--distinct", type=int, default=10,
                        help="scene geometries generated; later scenes copy them (separate "
                             "arrays and files), as generating costs ~15 s a scene")
    args = parser.parse_args(argv)
    if args.out.exists():
        print(f"error: {args.out} exists; give a new folder", file=sys.stderr)
        return 2
    processed = args.out / "data_processed"
    data, all_points, names, distinct, stored = {}, {}, [], [], []
    start = time.perf_counter()
    for index in range(args.scenes):
        name = f"{index:04d}"
        if args.no_released and index >= args.distinct:
            # Only the store is wanted: copy a generated scene's folder (its own files).
            source = args.store_out / f"{index % args.distinct:05d}"
            shutil.copytree(source, args.store_out / f"{index:05d}")
            summary = json.loads((source / scene_store.SCENE_FILE).read_text())
            summary["name"] = name
            (args.store_out / f"{index:05d}" / scene_store.SCENE_FILE).write_text(
                json.dumps(summary))
            stored.append(dict(folder=f"{index:05d}", name=name,
                               num_queries=len(summary["query_ids"])))
            continue
        if index < args.distinct:
            distinct.append(make_scene(np.random.default_rng([args.seed, index]), args))
        entry, points, features = _copy_scene(*distinct[index % args.distinct])
        if args.store_out:
            summary = scene_store.write_scene(args.store_out / f"{index:05d}",
                                              as_scene(name, entry, points, features))
            stored.append(dict(folder=f"{index:05d}", name=name,
                               num_queries=len(summary["query_ids"])))
        for info in entry["ims"].values():
            del info.detected
        if not args.no_released:
            _save_pickle(processed / "desc_cache" / "SIFT1024" / f"{name}.npy", features)
        if not args.no_released:
            data[name], all_points[name] = entry, points
        names.append(name)
        print(f"scene {name}: {len(entry['ims'])} images, {len(points)} points "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    data_file = "megadepth_like_2d3d.npy"
    if not args.no_released:
        _save_pickle(processed / data_file, data)
        _save_pickle(processed / "scene_points3d" / "train.npy", all_points)
    if not args.no_released:
        (args.out / "datasets.yml").write_text(yaml.safe_dump({"megadepth_like": dict(
            data_dir=".", data_processed_dir="data_processed", data_file=data_file,
            splits={"train": names})}, sort_keys=False))
    if args.store_out:
        (args.store_out / scene_store.STORE_FILE).write_text(json.dumps(dict(
            format=scene_store.FORMAT_VERSION, dataset="megadepth_like", split="train",
            keypoints="SIFT1024", scenes=stored, skipped={}, skipped_text="")))
    print(f"wrote {args.out} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
