"""query_roll: a rolled query sample against an independent projection of its 3D points
through the rolled pose (closed-form rotation, matches unchanged), the wrapper's angle
range and determinism, and the config's validation and wiring (training only)."""
from __future__ import annotations

import numpy as np
import pytest

from a2gnn_jax.network import geometry
from a2gnn_jax.config import ConfigError
from a2gnn_jax.data import sources
from a2gnn_jax.data.query_roll import QueryRollSource, roll_sample
from a2gnn_jax.data.records import Sample
from a2gnn_jax.experiment import load_experiment
from conftest import REPO_ROOT


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _sample(seed: int, num: int = 12) -> Sample:
    """A query seeing `num` world points 4-9 m in front of it, all of them matched."""
    rng = np.random.default_rng(seed)
    R, t = _rotation(rng), rng.normal(size=3)
    in_camera = np.concatenate([rng.uniform(-2, 2, (num, 2)), rng.uniform(4, 9, (num, 1))], 1)
    world = (in_camera - t) @ R           # R^T (x - t)
    K = np.array([[900.0, 0, 512], [0, 880.0, 384], [0, 0, 1]])
    pixels = geometry.project_to_pixels(world, K, R, t)
    matches = np.zeros((num + 1, num + 1), bool)
    matches[np.arange(num), rng.permutation(num)] = True
    colors = rng.uniform(-1, 1, (num, 3)).astype(np.float32)
    return Sample(name="s/q", pts2d=geometry.bearing_vectors_from_pixels(pixels, K).astype(np.float32),
                  pts2d_pix=pixels.astype(np.float32), color2d=colors,
                  pts3d=np.zeros((num, 2), np.float32), pts3d_world=world.astype(np.float32),
                  color3d=colors, matches_bin=matches, K=K.astype(np.float32),
                  R=R.astype(np.float32), t=t.astype(np.float32),
                  db_index=np.zeros(num, np.int32), point_ids=np.arange(num))


def test_roll_rotation_closed_form():
    np.testing.assert_allclose(geometry.roll_rotation(90.0) @ [1.0, 0.0, 2.0], [0.0, 1.0, 2.0],
                               atol=1e-12)
    np.testing.assert_allclose(geometry.roll_bearing_vectors(np.array([[0.0, 1.0]]), 90.0),
                               [[-1.0, 0.0]], atol=1e-12)
    rotation = geometry.roll_rotation(-37.0)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("seed, angle", [(0, 12.0), (1, -30.0), (2, 90.0), (3, 0.0)])
def test_rolled_sample_is_what_the_rolled_camera_sees(seed, angle):
    plain = _sample(seed)
    rolled = roll_sample(plain, angle)
    world = plain.pts3d_world.astype(np.float64)
    np.testing.assert_allclose(
        rolled.pts2d, geometry.bearing_vectors_of_world_points(world, rolled.R.astype(np.float64),
                                                               rolled.t.astype(np.float64))[0],
        atol=2e-5)
    np.testing.assert_allclose(
        rolled.pts2d_pix, geometry.project_to_pixels(world, plain.K.astype(np.float64),
                                                     rolled.R.astype(np.float64),
                                                     rolled.t.astype(np.float64)), atol=2e-2)
    # The camera centre does not move, the matches and colours do not change.
    centre = lambda s: -s.R.astype(np.float64).T @ s.t
    np.testing.assert_allclose(centre(rolled), centre(plain), atol=1e-5)
    np.testing.assert_array_equal(rolled.matches_bin, plain.matches_bin)
    np.testing.assert_array_equal(rolled.color2d, plain.color2d)
    np.testing.assert_array_equal(rolled.pts3d, plain.pts3d)


class _Fixed:
    def __len__(self):
        return 5

    def get(self, index, rng=None):
        return _sample(index)


def _angle_between(plain: Sample, rolled: Sample) -> float:
    a, b = plain.pts2d[0].astype(np.float64), rolled.pts2d[0].astype(np.float64)
    return float(np.degrees(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))


@pytest.mark.parametrize("max_deg", [5.0, 20.0])
def test_wrapper_draws_angles_in_range_deterministically(max_deg):
    source = QueryRollSource(_Fixed(), max_deg)
    angles = [_angle_between(_sample(i), source.get(i, np.random.default_rng(100 + i)))
              for i in range(5)]
    assert all(abs(angle) <= max_deg + 1e-3 for angle in angles)
    assert len({round(angle, 3) for angle in angles}) == 5
    again = source.get(3, np.random.default_rng(103))
    np.testing.assert_array_equal(again.pts2d, source.get(3, np.random.default_rng(103)).pts2d)
    assert len(source) == 5


def test_bad_angle_is_refused():
    with pytest.raises(ValueError, match="max_deg"):
        QueryRollSource(_Fixed(), 0.0)
    # Refused where the setting is read: the config, before any source is built.
    with pytest.raises(ConfigError, match="data.query_roll_deg=-3"):
        load_experiment(REPO_ROOT / "configs" / "synthetic_quick.yaml",
                        ["data.query_roll_deg=-3"])


def test_config_turns_it_on_for_training_only():
    config = load_experiment(REPO_ROOT / "configs" / "synthetic_quick.yaml",
                             ["data.query_roll_deg=15"])
    train = sources.build_source(config.data.train, config.data, "train", seed=0)
    val = sources.build_source(config.data.val, config.data, "eval", seed=0)
    assert isinstance(train, QueryRollSource) and train.max_deg == 15.0
    assert not isinstance(val, QueryRollSource)
