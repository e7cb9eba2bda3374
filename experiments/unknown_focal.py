"""Queries of unknown focal length, leave-one-out on real scenes: how much of the pose
survives when the focal is estimated from the matches instead of known.

    python experiments/unknown_focal.py --scenes british_museum sceaux_castle ... \
        --queries-per-scene 12 --checkpoint weights/a2gnn --out OUT.json [--shared ../shared]
        [--focal-min-inliers N] [--support-radius-factors [F ...]]

Each scene's COLMAP model is a map (`bench_maps.build_real_map` on the scene alone: the
map's photos prepared as `localize` prepares a COLMAP map); `--queries-per-scene` of its
photos, evenly spread over their names, are queries left out of their own search and
matched against the 10 map photos sharing most of their SfM points (`covisible_images`:
retrieval is not what is measured here). Each query is localised by `localize_query`
(the `default` recipe) twice:
- "known": with its camera from the model (pinhole of the model's focal, what a map
  photo or a photo of a map camera gets);
- "estimated": with COLMAP's prior focal 1.2 x max(w, h), so `localize_query` estimates
  the focal from the matches and matches again under it (what a photo without EXIF from
  a camera the map does not have gets).
- "map_prior" (only when asked): as "estimated", but the first matching under the median
  focal of the map's other cameras relative to their long side, times the query's long
  side, instead of COLMAP's 1.2 (photos like the map's; the query's own camera left out).
A pose is right within 5 degrees and 5 % of the scene's camera spread (the median
distance of its camera centres from their median, as experiments/user_path.py judges);
AUC@5px from the reprojection error of the query's ground-truth matches under the true
intrinsics. Writes OUT.json: per query and variant, the focal used, its error against
the model's, inliers, rotation and centre errors, right, and the pose's standard errors
(`centre_std`, `focal_std`, `relative_centre_std`: `Localization.uncertainty`); prints a
table per scene.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import tempfile
import time

import numpy as np
import pycolmap

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax import convert, metrics  # noqa: E402
from a2gnn_jax import localize  # noqa: E402
from a2gnn_jax.bench_maps import maps as bench_maps  # noqa: E402
from a2gnn_jax.inference import focal as focal_lib  # noqa: E402
from a2gnn_jax.inference.recipe import get_recipe  # noqa: E402
from a2gnn_jax.localize import localization  # noqa: E402

VARIANTS = ("known", "estimated", "map_prior")


def camera_spread(records_centres: np.ndarray) -> float:
    """Median distance of the camera centres from their median."""
    return float(np.median(np.linalg.norm(
        records_centres - np.median(records_centres, axis=0), axis=1)))


def prior_query(query: localize.QueryImage, factor: float = 1.2) -> localize.QueryImage:
    """The query under a prior focal of `factor` x its long side (COLMAP's 1.2), marked
    as a focal no source gave."""
    prior = query.with_focal(factor * max(query.image_size), f"prior {factor:.3f}*max(w,h)")
    return dataclasses.replace(prior, prior_focal=True)


def focal_factors(model_dir: pathlib.Path) -> dict[str, float]:
    """Image name -> its camera's f / max(w, h), from a COLMAP model."""
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    factors = {}
    for image in reconstruction.images.values():
        camera = reconstruction.cameras[image.camera_id]
        factors[image.name] = (float(camera.calibration_matrix()[0, 0])
                               / max(camera.width, camera.height))
    return factors


def map_focal_factor(factors: dict[str, float], exclude: str) -> float:
    """Median f / max(w, h) of the map's cameras but the image `exclude`'s."""
    return float(np.median([value for name, value in factors.items() if name != exclude]))


def judge(result, bench_query, K_true: np.ndarray, tolerance: float) -> dict:
    row = dict(intrinsics=result.intrinsics, localized=bool(result.success),
               inliers=int(result.num_inliers or 0), reason=result.reason,
               focal=float(result.K[0, 0]) if result.K is not None else None)
    row["focal_error"] = (row["focal"] / float(K_true[0, 0]) - 1.0
                          if row["focal"] is not None else None)
    if result.success:
        rotation = float(metrics.rotation_error_deg(bench_query.R, result.R))
        centre = float(np.linalg.norm(bench_query.R.T @ bench_query.t
                                      - result.R.T @ result.t))
        row.update(rotation_deg=rotation, centre_error=centre,
                   right=bool(rotation <= 5.0 and centre <= tolerance),
                   reprojection_px=float(metrics.mean_reprojection_error_px(
                       bench_query.truth_pixels, bench_query.truth_xyz, K_true, result.R,
                       result.t)))
        spread = result.uncertainty
        row.update(centre_std=spread.centre_std, focal_std=spread.focal_std,
                   relative_centre_std=spread.relative_centre_std)
    else:
        row.update(right=False, reprojection_px=float("inf"))
    return row


def auc5(errors) -> float:
    errors = np.asarray(errors, np.float64)
    return float(metrics.reprojection_auc(errors, (5.0,))[0]) if len(errors) else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", required=True)
    parser.add_argument("--queries-per-scene", type=int, default=12)
    parser.add_argument("--checkpoint", default="weights/a2gnn")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--focal-min-inliers", type=int, default=None,
                        help="FocalEstimation.min_inliers of the estimate (default: its own)")
    parser.add_argument("--support-radius-factors", type=float, nargs="*", default=None,
                        help="FocalEstimation.support_radius_factors (default: its own; "
                             "none given: the focal from the matches only)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--shared", type=pathlib.Path,
                        default=pathlib.Path(os.environ.get("A2GNN_SHARED", "../shared")))
    args = parser.parse_args()
    recipe = get_recipe("default")
    estimation = focal_lib.FocalEstimation()
    if args.focal_min_inliers is not None:
        estimation = dataclasses.replace(estimation, min_inliers=args.focal_min_inliers)
    if args.support_radius_factors is not None:
        estimation = dataclasses.replace(estimation,
                                         support_radius_factors=tuple(args.support_radius_factors))
    params, config = convert.load_any_checkpoint(args.checkpoint)
    matcher = localize.Matcher(params, config, recipe, 8)
    prepared: dict[str, localize.QueryImage] = {}
    # localize_query prepares its query from an image file; here it is given prepared.
    localization.prepare_query = lambda path, *rest, **kw: prepared[str(path)]
    rows = []
    for scene in args.scenes:
        with tempfile.TemporaryDirectory() as root:
            os.symlink((args.shared / "data" / scene).resolve(), pathlib.Path(root) / scene)
            city = bench_maps.build_real_map(root, args.queries_per_scene,
                                             recipe.max_points)
        lmap = city.localization_map
        factors = focal_factors(args.shared / "data" / scene / "sparse" / "0")
        centres = np.stack([-R.T @ t for R, t in
                            (lmap.poses or {}).values()]) if lmap.poses else None
        if centres is None:
            centres = np.stack([-q.R.T @ q.t for q in city.queries])
        tolerance = 0.05 * camera_spread(centres)
        names = [image.name for image in lmap.database]
        started = time.monotonic()
        for bench_query in city.queries:
            query = bench_query.query
            others = [name for name in names if name != query.map_name]
            covisible = bench_maps.covisible_images(
                bench_query.observed, others, [city.observed[name] for name in others],
                bench_query.overlap_range, recipe.topk)
            if not covisible:
                continue
            row = dict(scene=scene, query=query.name, tolerance=tolerance)
            for variant in args.variants:
                if variant == "known":
                    prepared[query.name] = query
                elif variant == "estimated":
                    prepared[query.name] = prior_query(query)
                else:
                    own = query.name.split("/", 1)[1]
                    prepared[query.name] = prior_query(query, map_focal_factor(factors, own))
                result = localize.localize_query(query.name, lmap, matcher, recipe,
                                                 pairs={query.name: covisible},
                                                 focal_estimation=estimation)
                row[variant] = judge(result, bench_query, query.K, tolerance)
            rows.append(row)
            print(scene, query.name, {v: (row[v]["right"], round(row[v]["focal_error"] or 0, 3),
                                          row[v]["inliers"]) for v in args.variants},
                  flush=True)
        print(f"{scene}: {time.monotonic() - started:.0f} s", flush=True)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")
    print("| scene | queries | " + " | ".join(f"{v} right | {v} AUC@5px" for v in args.variants)
          + f" | median abs focal error ({args.variants[-1]}) |")
    for scene in args.scenes + ["pooled"]:
        picked = [row for row in rows if scene == "pooled" or row["scene"] == scene]
        cells = []
        for variant in args.variants:
            cells.append(f"{sum(r[variant]['right'] for r in picked)}")
            cells.append(f"{auc5([r[variant]['reprojection_px'] for r in picked]):.1f}")
        last = args.variants[-1]
        errors = [abs(r[last]["focal_error"]) for r in picked
                  if r[last]["focal_error"] is not None
                  and r[last]["intrinsics"].startswith("estimated")]
        print(f"| {scene} | {len(picked)} | " + " | ".join(cells)
              + f" | {np.median(errors):.3f} ({len(errors)} estimated) |" if errors
              else f"| {scene} | {len(picked)} | " + " | ".join(cells) + " | - |")


if __name__ == "__main__":
    main()
