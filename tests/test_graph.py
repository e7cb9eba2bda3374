"""Masked kNN, gathers, angles and ring grouping vs numpy brute force and the fixtures."""
import chex
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import graph
from conftest import require_shared


def padded_points(rng, counts, num_slots, dim=2):
    """(B, N, dim) distinct random points with garbage in the padding, and the mask."""
    coords = rng.uniform(-1, 1, (len(counts), num_slots, dim)).astype(np.float32)
    mask = np.arange(num_slots)[None, :] < np.asarray(counts)[:, None]
    # Padding placed on top of valid points: it would be the nearest if it were eligible.
    coords[~mask] = coords[0, 0] + 1e-4
    return coords, mask


def brute_force_knn(coords, mask, k):
    """Per point: valid others sorted by float64 distance, first k; -1 beyond them."""
    batch, num_slots, _ = coords.shape
    out = -np.ones((batch, num_slots, k), np.int64)
    for b in range(batch):
        valid = np.flatnonzero(mask[b])
        for i in valid:
            others = valid[valid != i]
            d = np.sum((coords[b, others].astype(np.float64) - coords[b, i]) ** 2, axis=1)
            nearest = others[np.argsort(d, kind="stable")][:k]
            out[b, i, :len(nearest)] = nearest
    return out


@pytest.mark.parametrize("counts,num_slots,k", [
    ([12], 12, 9), ([10, 25], 32, 9), ([10, 17], 20, 10), ([40, 11, 30], 48, 10)])
def test_knn_matches_brute_force(counts, num_slots, k):
    rng = np.random.default_rng(num_slots)
    coords, mask = padded_points(rng, counts, num_slots)
    result = graph.knn_graph(jnp.asarray(coords), jnp.asarray(mask), k)
    chex.assert_shape([result.idx, result.valid], (len(counts), num_slots, k))
    expected = brute_force_knn(coords, mask, k)
    np.testing.assert_array_equal(np.asarray(graph.knn_indices_for_output(result)), expected)
    np.testing.assert_array_equal(np.asarray(result.valid), expected >= 0)
    # Invalid slots point at the point itself (safe gather), never at padding.
    idx = np.asarray(result.idx)
    self_idx = np.broadcast_to(np.arange(num_slots)[None, :, None], idx.shape)
    np.testing.assert_array_equal(idx[expected < 0], self_idx[expected < 0])


def test_knn_rejects_k_above_slots():
    with pytest.raises(ValueError, match="k=9"):
        graph.knn_graph(jnp.zeros((1, 5, 2)), jnp.ones((1, 5), bool), 9)


def test_squared_distances_are_clamped():
    coords = jnp.array([[[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]]])
    dist = np.asarray(graph.pairwise_squared_distances(coords))
    assert dist.min() == pytest.approx(graph.MIN_SQUARED_DISTANCE)
    np.testing.assert_allclose(dist[0, 0, 2], 0.5, rtol=1e-6)


@pytest.mark.parametrize("channels", [1, 5])
def test_gather_and_edge_features(channels):
    rng = np.random.default_rng(channels)
    x = rng.normal(size=(2, 7, channels)).astype(np.float32)
    idx = rng.integers(0, 7, (2, 7, 3))
    gathered = np.asarray(graph.gather_neighbors(jnp.asarray(x), jnp.asarray(idx)))
    edges = np.asarray(graph.edge_features(jnp.asarray(x), jnp.asarray(idx)))
    chex.assert_shape(edges, (2, 7, 3, 2 * channels))
    for b in range(2):
        for i in range(7):
            for s in range(3):
                j = idx[b, i, s]
                np.testing.assert_array_equal(gathered[b, i, s], x[b, j])
                np.testing.assert_allclose(edges[b, i, s], np.concatenate([x[b, i], x[b, j] - x[b, i]]))


def test_cosine_angles_brute_force_and_origin():
    rng = np.random.default_rng(0)
    coords = rng.uniform(-1, 1, (1, 12, 2)).astype(np.float32)
    coords[0, 3] = 0.0                    # a point at the origin: the reference gives NaN
    mask = np.ones((1, 12), bool)
    knn = graph.knn_graph(jnp.asarray(coords), jnp.asarray(mask), 9)
    angles = np.asarray(graph.cosine_angles(jnp.asarray(coords), knn))
    idx = np.asarray(knn.idx)
    assert np.all(np.isfinite(angles))
    for i in range(12):
        for s in range(9):
            a, b = coords[0, i].astype(np.float64), coords[0, idx[0, i, s]].astype(np.float64)
            norms = np.linalg.norm(a) * np.linalg.norm(b)
            expected = 0.0 if norms == 0 else a @ b / norms
            assert angles[0, i, s] == pytest.approx(expected, abs=1e-6)
    np.testing.assert_array_equal(angles[0, 3], 0.0)


def test_cosine_angles_zero_at_invalid_slots():
    rng = np.random.default_rng(1)
    coords, mask = padded_points(rng, [10], 14)
    knn = graph.knn_graph(jnp.asarray(coords), jnp.asarray(mask), 10)   # 9 real neighbours
    angles = np.asarray(graph.cosine_angles(jnp.asarray(coords), knn))
    np.testing.assert_array_equal(angles[~np.asarray(knn.valid)], 0.0)


@pytest.mark.parametrize("k,groups", [(9, 3), (8, 2), (6, 1)])
def test_group_rings_nearest_ring_first(k, groups):
    x = np.arange(2 * 3 * k * 2, dtype=np.float32).reshape(2, 3, k, 2)
    rings = np.asarray(graph.group_rings(jnp.asarray(x), groups))
    ring = k // groups
    chex.assert_shape(rings, (2, 3, groups, ring * 2))
    for g in range(groups):
        for t in range(ring):
            np.testing.assert_array_equal(rings[:, :, g, t * 2:(t + 1) * 2], x[:, :, g * ring + t])


@pytest.mark.parametrize("fixture", ["parity", "parity_gomatch"])
@pytest.mark.parametrize("case", ["10x12", "37x45"])
def test_knn_reproduces_fixture_graph(fixture, case):
    data = np.load(require_shared(fixture) / f"case_{case}.npz")
    k = 9 if fixture == "parity" else 10
    for side in ("2d", "3d"):
        pts = data[f"pts{side}_bvs"][None]
        result = graph.knn_graph(jnp.asarray(pts), jnp.ones(pts.shape[:2], bool), k)
        ours = np.asarray(graph.knn_indices_for_output(result))[0]
        reference = data[f"knn_idx{side}"]            # min(k, n - 1) columns
        np.testing.assert_array_equal(ours[:, :reference.shape[1]], reference)
        np.testing.assert_array_equal(ours[:, reference.shape[1]:], -1)
