"""experiments/pose_timing.py: one row per solver; at half inliers every solver finds the pose."""
from __future__ import annotations

import importlib.util

from conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location("pose_timing",
                                               REPO_ROOT / "experiments" / "pose_timing.py")
pose_timing = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pose_timing)


def test_every_solver_finds_the_pose_at_half_inliers(capsys):
    assert pose_timing.main(["--matches", "40", "--inlier-ratios", "0.5", "--scenes", "2"]) == 0
    rows = capsys.readouterr().out.strip().splitlines()[2:]
    assert [row.split("|")[3].strip() for row in rows] == list(pose_timing.SOLVERS)
    assert all(row.split("|")[5].strip() == "2 / 2" for row in rows)


def test_the_scenes_have_the_asked_inlier_count():
    import numpy as np
    bearings, world, R, t = pose_timing.random_scene(50, 0.2, np.random.default_rng(0))
    cam = world @ R.T + t
    exact = np.linalg.norm(bearings - cam[:, :2] / cam[:, 2:], axis=1) < 1e-9
    assert exact.sum() == 10
