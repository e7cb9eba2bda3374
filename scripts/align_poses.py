"""Errors of poses localised against your own map, in a reference model's frame.

    python scripts/align_poses.py --map MAP --poses poses.txt --reference REF/sparse/0

Your map (MAP/sparse/0) and the reference model share the map's photos but not their
coordinate frame: pycolmap's similarity alignment of the camera centres of the photos both
registered (`align_reconstructions_via_proj_centers`, LO-RANSAC, inlier threshold 5 % of
the reference cameras' spread) maps one onto the other. Each localised pose (hloc file,
world-to-camera in the map's frame) is moved into the reference frame and compared with the
reference pose of the same image name. Prints, over every query of the reference model
named in the pose file's status table (failed ones count as failures): the alignment's
residual on the map photos, median camera-position error (centre distance) and rotation
error, the benchmark's world-to-camera translation error and its recall thresholds
(`metrics.RECALL_THRESHOLDS`, in reference units).
"""
from __future__ import annotations

import argparse
import csv
import pathlib
import sys

import numpy as np
import pycolmap

from a2gnn_jax import metrics
from a2gnn_jax.localize import read_poses, status_path


def centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def reference_poses(model: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    poses = {}
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        pose = image.cam_from_world()
        poses[image.name] = (np.asarray(pose.rotation.matrix()), np.asarray(pose.translation))
    return poses


def to_reference(sim: pycolmap.Sim3d, R: np.ndarray, t: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A world-to-camera pose in the map's frame -> in the reference frame
    (`X_ref = s Q X_map + u`): R' = R Q^T, c' = s Q c + u, t' = -R' c'."""
    matrix = np.asarray(sim.matrix())
    scale = float(sim.scale)
    Q, u = matrix[:, :3] / scale, matrix[:, 3]
    R_ref = R @ Q.T
    c_ref = scale * Q @ centre(R, t) + u
    return R_ref, -R_ref @ c_ref


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", required=True, type=pathlib.Path, help="map folder (sparse/0)")
    parser.add_argument("--poses", required=True, type=pathlib.Path, help="localize --out")
    parser.add_argument("--reference", required=True, type=pathlib.Path,
                        help="reference COLMAP model holding the query images")
    args = parser.parse_args(argv)
    ours = pycolmap.Reconstruction(str(args.map / "sparse/0"))
    reference = pycolmap.Reconstruction(str(args.reference))
    truth = reference_poses(reference)
    mapped = reference_poses(ours)
    common = sorted(set(truth) & set(mapped))
    centres = np.asarray([centre(*truth[name]) for name in common])
    spread = float(np.median(np.linalg.norm(centres - np.median(centres, axis=0), axis=1)))
    sim = pycolmap.align_reconstructions_via_proj_centers(ours, reference, 0.05 * spread)
    if sim is None:
        print("error: the map and the reference could not be aligned", file=sys.stderr)
        return 1
    residual = [np.linalg.norm(centre(*to_reference(sim, *mapped[name])) - centre(*truth[name]))
                for name in common]

    with open(status_path(args.poses), newline="") as stream:
        status = list(csv.DictReader(stream, delimiter="\t"))
    localized = read_poses(args.poses)
    rotation, translation, position, names = [], [], [], []
    for row in status:
        name = pathlib.PurePosixPath(row["name"]).name
        if name not in truth:
            continue
        names.append(name)
        if row["name"] not in localized:
            rotation.append(np.inf), translation.append(np.inf), position.append(np.inf)
            continue
        R, t = to_reference(sim, *localized[row["name"]])
        R_true, t_true = truth[name]
        rotation.append(float(metrics.rotation_error_deg(R_true, R)))
        translation.append(float(metrics.translation_error(t_true, t)))
        position.append(float(np.linalg.norm(centre(R, t) - centre(R_true, t_true))))
    print(f"alignment: {len(common)} map photos in both models, scale {sim.scale:.4f}, camera "
          f"centre residual median {np.median(residual):.4f} (reference units; camera spread "
          f"{spread:.3f})")
    print(f"{len(names)} queries, {int(np.isfinite(rotation).sum())} localised")
    print("| query | rotation error deg | position error | t error |")
    print("|---|---|---|---|")
    for name, r, p, t in zip(names, rotation, position, translation):
        print(f"| {name} | {r:.3f} | {p:.4f} | {t:.4f} |")
    recall = metrics.localization_recall(rotation, translation)
    print(f"median rotation error {np.median(rotation):.3f} deg, position error "
          f"{np.median(position):.4f}, t error {np.median(translation):.4f}; recall "
          + " / ".join(f"{key} {value:.1f}" for key, value in recall.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
