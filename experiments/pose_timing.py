"""Time and success of the PnP-RANSAC solvers on matches with a known pose.

    python experiments/pose_timing.py [--matches 60 200] [--inlier-ratios 0.08 0.15 0.5]
        [--scenes 20] [--seed 0]

For each number of matches and inlier ratio, `--scenes` random cameras see random points;
the outliers' bearings are moved far beyond the threshold. Every solver of
`pose.RansacSettings` that every install has (the protocol's AP3P at 1000 and 10000
iterations, COLMAP's LO-RANSAC at 10000 trials) solves each scene once on one thread.
Prints, per solver, the median wall time per estimate and the share of scenes whose pose
is within 0.1 degree of the truth.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from a2gnn_jax import metrics  # noqa: E402
from a2gnn_jax.inference.pose import LO_RANSAC, PROTOCOL_RANSAC, RansacSettings, estimate_pose  # noqa: E402

SOLVERS = {
    "ap3p 1000 (protocol)": PROTOCOL_RANSAC,
    "ap3p 10000": RansacSettings.for_method("ap3p", 10000),
    "colmap 10000 (LO)": LO_RANSAC,
}


def random_scene(num_matches: int, inlier_ratio: float, rng: np.random.Generator):
    """(bearings (n, 2), world points (n, 3), R, t): points 3-8 units in front of a random
    camera, all but round(inlier_ratio * n) bearings moved by 0.05-0.3 normalised units."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.1, 2.5)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
    t = rng.normal(size=3)
    cam = np.column_stack([rng.uniform(-2, 2, num_matches), rng.uniform(-1.5, 1.5, num_matches),
                           rng.uniform(3, 8, num_matches)])
    world = (cam - t) @ R
    bearings = cam[:, :2] / cam[:, 2:]
    outliers = rng.permutation(num_matches) >= round(inlier_ratio * num_matches)
    shift = rng.uniform(0.05, 0.3, (num_matches, 1)) * rng.choice([-1.0, 1.0], (num_matches, 2))
    bearings[outliers] += shift[outliers]
    return bearings, world, R, t


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matches", type=int, nargs="+", default=[60, 200])
    parser.add_argument("--inlier-ratios", type=float, nargs="+", default=[0.08, 0.15, 0.5])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print("| matches | inlier ratio | solver | median ms per estimate | poses within 0.1 deg |")
    print("|---|---|---|---|---|")
    for num_matches in args.matches:
        for ratio in args.inlier_ratios:
            rng = np.random.default_rng(args.seed)
            scenes = [random_scene(num_matches, ratio, rng) for _ in range(args.scenes)]
            for label, settings in SOLVERS.items():
                times, found = [], 0
                for bearings, world, R, t in scenes:
                    start = time.perf_counter()
                    estimate = estimate_pose(bearings, world, **settings.options())
                    times.append(1000.0 * (time.perf_counter() - start))
                    found += bool(estimate.success
                                  and metrics.rotation_error_deg(R, estimate.R) < 0.1)
                print(f"| {num_matches} | {ratio:g} | {label} | {np.median(times):.1f} | "
                      f"{found} / {len(scenes)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
