"""Camera geometry vs closed forms, per-point numpy loops and the parity fixtures."""
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import geometry
from conftest import require_shared


def random_camera(rng):
    K = np.array([[rng.uniform(400, 800), 0.0, rng.uniform(300, 340)],
                  [0.0, rng.uniform(400, 800), rng.uniform(220, 260)],
                  [0.0, 0.0, 1.0]])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, np.pi)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew   # Rodrigues
    t = rng.normal(size=3)
    return K, R, t


def points_in_front(rng, R, t, n):
    """World points whose camera depth is in [2, 10]."""
    cam = np.concatenate([rng.uniform(-1, 1, (n, 2)), rng.uniform(2, 10, (n, 1))], axis=1)
    return (cam - t) @ R    # X = R^T (x_cam - t)


@pytest.mark.parametrize("n", [1, 7, 64])
def test_bearing_vectors_from_pixels_vs_per_point_solve(n):
    rng = np.random.default_rng(n)
    K, _, _ = random_camera(rng)
    pix = rng.uniform(0, 640, (n, 2))
    expected = np.stack([np.linalg.solve(K, [u, v, 1.0])[:2] for u, v in pix])
    np.testing.assert_allclose(geometry.bearing_vectors_from_pixels(pix, K), expected, rtol=1e-12)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_round_trip_pixels_bearing_vectors_world(batch):
    rng = np.random.default_rng(len(batch))
    n = 11
    cams = [random_camera(rng) for _ in range(int(np.prod(batch)))]
    K = np.stack([c[0] for c in cams]).reshape(batch + (3, 3))
    R = np.stack([c[1] for c in cams]).reshape(batch + (3, 3))
    t = np.stack([c[2] for c in cams]).reshape(batch + (3,))
    xyz = np.stack([points_in_front(rng, c[1], c[2], n) for c in cams]).reshape(batch + (n, 3))

    pix = geometry.project_to_pixels(xyz, K, R, t)
    bv_from_pix = geometry.bearing_vectors_from_pixels(pix, K)
    bv, depth = geometry.bearing_vectors_of_world_points(xyz, R, t)
    assert bv.shape == batch + (n, 2) and depth.shape == batch + (n,)
    np.testing.assert_allclose(bv_from_pix, bv, atol=1e-12)
    assert np.all(depth >= 2 - 1e-9) and np.all(depth <= 10 + 1e-9)
    np.testing.assert_allclose(geometry.reprojection_errors_normalized(bv, xyz, R, t), 0, atol=1e-12)


def test_world_to_camera_per_point():
    rng = np.random.default_rng(3)
    _, R, t = random_camera(rng)
    xyz = rng.normal(size=(5, 3))
    expected = np.stack([R @ x + t for x in xyz])
    np.testing.assert_allclose(geometry.world_to_camera(xyz, R, t), expected, rtol=1e-12)


def test_reprojection_error_closed_form():
    R, t = np.eye(3), np.zeros(3)
    xyz = np.array([[0.0, 0.0, 2.0], [2.0, 4.0, 2.0]])     # project to (0, 0) and (1, 2)
    bv2d = np.array([[0.3, 0.4], [1.0, 2.0]])
    np.testing.assert_allclose(geometry.reprojection_errors_normalized(bv2d, xyz, R, t), [0.5, 0.0])


def test_numpy_in_numpy_out_and_jax_in_jax_out():
    rng = np.random.default_rng(4)
    K, R, t = random_camera(rng)
    xyz = points_in_front(rng, R, t, 6)
    out_np = geometry.project_to_pixels(xyz, K, R, t)
    out_jax = geometry.project_to_pixels(jnp.asarray(xyz, jnp.float32), jnp.asarray(K, jnp.float32),
                                         jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
    assert isinstance(out_np, np.ndarray) and out_np.dtype == np.float64
    assert not isinstance(out_jax, np.ndarray)
    np.testing.assert_allclose(np.asarray(out_jax), out_np, rtol=1e-4)


@pytest.mark.parametrize("fixture", ["parity", "parity_gomatch"])
def test_fixture_bearing_vectors(fixture):
    case = np.load(require_shared(fixture) / "case_37x45.npz")
    bv2d = geometry.bearing_vectors_from_pixels(case["pts2d_pix"].astype(np.float64),
                                                case["K"].astype(np.float64))
    np.testing.assert_allclose(bv2d, case["pts2d_bvs"], atol=1e-6)
    bv3d, depth = geometry.bearing_vectors_of_world_points(
        case["pts3d_world"].astype(np.float64), case["R_db"].astype(np.float64),
        case["t_db"].astype(np.float64))
    assert np.all(depth > 0)
    np.testing.assert_allclose(bv3d, case["pts3d_bvs"], atol=1e-5)
