"""Localise new images against a map with a trained matcher.

    python -m a2gnn_jax.localize --map MAP --queries IMG [IMG ...] [--checkpoint CKPT]
                                 --out poses.txt [--pairs FILE] [options]

The map is a descriptor-free map file (`map.npz`, or the map folder holding it, written
by `python -m a2gnn_jax.map build | export`), a COLMAP model directory, prepared in memory
as `prepare colmap` would (images from --map-images, or an `images` folder found beside
the model), or a prepared dataset (a folder holding datasets.yml + data_processed:
written by `prepare colmap`, or the released GoMatch files). Each database image keeps
the map's 3D points tied to its own keypoints, as the evaluation's samples do. The
weights are `--checkpoint`'s, or, without it, the map folder's fine-tuned ones
(MAP/finetuned, written by `map finetune` and keyed to the map file: `map.map_weights`).
With the fine-tuned weights, the weights they started from are the fallback: a photo
whose pose the fine-tuned weights cannot give (refused in step 5) is localised again
with them, and their pose is kept when it has more RANSAC inliers
(`--fallback-checkpoint CKPT` names other fallback weights, `--no-fallback` none; the
status table's `weights` column says whose pose it is).

Per query:
1. keypoints detected as the map's were (detector, pixel convention, undistortion; a
   prepared dataset records them beside its keypoints, released ones use the released
   recipe);
2. intrinsics, the first of (the status table's `intrinsics` column says which):
   a. "map": the map's camera of the image when it is one of the map's images (its
      camera only, never its pose; the image is then also left out of its own database);
   b. "--focal": a pinhole camera of that focal length;
   c. "exif (...)": a pinhole camera of the photo's EXIF focal length
      (`FocalLengthIn35mmFilm`, else `FocalLength` with `FocalPlaneXResolution`:
      `data.exif`);
   d. "map camera WxH (n images)": the map's camera of the photo's image size, when the
      map's cameras of that size agree on their focal length within 1 %
      (`inference.focal.map_camera_of_size`; off with `--no-map-camera-by-size`);
   e. "estimated (f=...)": the focal length estimated from the matches: the query is
      matched and solved with COLMAP's prior 1.2 * max(width, height), the focal and
      pose estimated from those matches (P4Pf LO-RANSAC, `inference.focal`), the
      query matched and solved again with that focal, and the focal estimated again
      from the pairs each new pose explains (guided matches within 4, 2 and 1 RANSAC
      thresholds, the query solved under each). When the estimate fails (or with
      `--no-estimate-focal`) the prior stays ("prior 1.2*max(w,h)", with the reason).
   Pinhole cameras (b, c, e) have their principal point at the image centre and no lens
   distortion;
3. database images from an hloc pairs file (`query db` per line, best first), by
   co-visibility with a pose prior (`--prior-poses`: the database images with the most
   tied points seen from the prior pose, `map.retrieval`), or, without either, the
   candidates matched and the `--topk` with the most accepted matches kept (the
   matcher's own score ranks them: no descriptor). The candidates are every database
   image (`--retrieval exhaustive`, maps of up to 200 images by default) or the
   `--coarse-shortlist` (10) a colour first stage scores best (`--retrieval coarse`,
   larger maps: `inference.coarse`, a histogram of point colours per image). After the
   coarse shortlist's pose (steps 4-6; accepted or not), a second round matches the
   `--topk` database images that pose sees best (the map points it projects next to a
   keypoint: `inference.second_round`) and solves again, keeping the second pose when
   it is accepted (`--no-second-round`: off);
4. each database image matched on its own, then the one solve path of evaluate.py
   (`inference.solve`) under the test-time recipe (`--recipe`, default `default`:
   `inference.recipe`): the accepted matches (classifier probability above the model's
   `match_threshold`) merged by 3D point id over the kept images, by default solved as
   several match sets, the pose with the most inliers kept (`--merge best`: the merged
   cells, their mutual best ones and each image's own; `mutual`: only the merged
   table's mutual best cells, one 3D point per keypoint and one keypoint per point;
   `after`: every accepted cell, the reference's evaluation), each by PnP-RANSAC
   (COLMAP's LO-RANSAC with 10000 trials as hloc localises; `--pose-solver ap3p` for
   the reference's OpenCV protocol);
5. the pose is accepted only with at least `--min-inliers` RANSAC inliers (10 with
   `--merge best`, the default, or `after` over several images, whose wrong poses gather
   up to 8: docs/results.md; 8 for one image or `--merge mutual`) making up at least
   `--min-inlier-ratio` (default 0: off) of the matches it was solved on; below that the query is reported as not localised (a few
   inliers fit a wrong pose as well);
6. an accepted pose is refined by guided matching (`refinement`: the retrieved images'
   3D points it projects next to a keypoint, solved again at a shrinking radius; on the
   validation scenes the poses reach the ground-truth matches' accuracy:
   docs/results.md); `--no-refine-pose` (or `--pose-solver ap3p`) keeps RANSAC's pose.
   `--recipe accurate` adds query rolls and pruning and 100000 RANSAC trials;
7. how well the pose's RANSAC inliers pin it down (`inference.uncertainty`: the
   standard errors of the camera centre, in map units along its worst direction, and of
   an estimated focal, from the covariance of the reprojection residuals): the status
   table's `centre_std` and `focal_std` columns, and a warning naming the poses whose
   centre is uncertain by more than 1 % of their distance to the scene (most often an
   estimated focal, which trades against that distance: docs/localize-your-photos.md);
   `--max-position-uncertainty F` refuses the poses uncertain by more than F instead.

Outputs: `--out` is in hloc's format, one `name qw qx qy qz tx ty tz` line per localised
image (world-to-camera, `x_cam = R X + t`, quaternion w first as in COLMAP) and nothing
else, so hloc's readers parse it. Beside it, `<out stem>_status.tsv` lists every query,
localised or not, with its number of RANSAC inliers and matches, the database images used,
where its intrinsics came from, for a query that could not be localised why, the
weights whose matches it was solved on, and for a localised one its centre's and
focal's standard errors (step 7; `focal_std` relative, 0.05 = 5 %, empty when the
focal was not estimated);
`<out stem>_recipe.json` holds the resolved recipe. The pose and status
files are rewritten (atomically) after every query, so a crash keeps the finished ones; a
query whose name the pose format cannot hold (white space) is recorded as failed without
being matched. Truncated or corrupt image files are refused (a strict decode) with the
reason in the status table.
`--viz DIR` draws each query's matches and the map from above with the localised queries
(`viz`).

The package is the whole photo-to-pose command, one module per step, read top-down in
the order a query goes (each module imports only those above it):
- `query`: its name, intrinsics and keypoints (steps 1 and 2; `prepare_query`);
- `matching`: the network's matches against database images (`Matcher`);
- `retrieval`: its database images (step 3; `first_stage`, `retrieve`);
- `localization`: one query from photo to pose (`localize_query`): the solve path's
  call (steps 4 to 6; `solve_query`) and the focal estimated from the matches (2e);
- `poses`: the pose, status and recipe files (Outputs above);
- `command`: the command line, the run over the queries and the `--viz` pictures.
The map's database side is `map.database`, the solving `inference.solve`.
"""
# The map's side of a query, as localize's users name it (`localize.LocalizationMap`).
from a2gnn_jax.map.database import (DatabaseImage, LocalizationMap, load_colmap_map,
                                    load_dataset_map, load_map_file)

# The modules' public names, re-exported (`localize.retrieve`, `localize.Matcher`, ...).
# A re-export is a second reference: to monkeypatch a name, patch the module that reads
# it (`localize.command.load_map`), not this package.
from a2gnn_jax.localize.query import (PRIOR_INTRINSICS, QueryFailure, QueryImage, image_size,
                                      prepare_query, query_camera, query_name,
                                      unwritable_name_reason)
from a2gnn_jax.localize.matching import DEFAULT_BATCH_SIZE, Matcher, pad_inputs
from a2gnn_jax.localize.retrieval import (coarse_candidates, coarse_index_of, first_stage,
                                          retrieve, second_round_index)
from a2gnn_jax.localize.localization import (DEFAULT_POSE_THREADS, LOCALIZE_MERGES,
                                             Localization, fall_back, focal_of_matches,
                                             localize_query, second_round, solve_query)
from a2gnn_jax.data.pose_file import read_poses, rotation_to_quaternion
from a2gnn_jax.localize.poses import (STATUS_COLUMNS, pose_lines, recipe_path, status_path,
                                      write_recipe, write_results)
from a2gnn_jax.localize.command import (DEFAULT_RECIPE, build_parser, load_map, main,
                                        open_database_cache, parse_args, run, viz_name,
                                        write_pictures)
