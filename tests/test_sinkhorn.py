"""Sinkhorn with dustbins: against the reference fixtures, a float64 numpy
Sinkhorn written here, the marginals in closed form, and padding invariance.

Compilation dominates the run time, so the tests call the module-level jitted
wrappers below on a few shared padded shapes (JAX shares compiled code between
wrappers of one function, across test modules too); padding the smaller cases
also exercises the masks.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import sinkhorn as sk
from conftest import require_shared
from helpers import pad_dustbin_matrix

cost_with_dustbins = jax.jit(sk.cost_with_dustbins)
sinkhorn = jax.jit(sk.sinkhorn, static_argnames=("iters", "eps", "inner_cost_range"))
# The two iteration paths of `sk.sinkhorn`: a logsumexp per cell (None), and
# matrix-vector products on the exponentiated inner block (costs in [0, 2]).
PATHS = pytest.mark.parametrize("inner_cost_range", [None, 2.0], ids=["logsumexp", "matvec"])
sinkhorn_until_converged = jax.jit(sk.sinkhorn_until_converged,
                                   static_argnames=("max_iters", "eps", "tol"))
log_marginals = jax.jit(sk.log_marginals)

# Cases are named "<2D points>x<3D points>". The default ones are padded to the
# largest (257 3D x 300 2D points, which therefore runs unpadded); the 1024x1024
# case shows nothing the 300x257 one does not, at many times the cost.
FIXTURE_N3D, FIXTURE_N2D = 257, 300
DEFAULT_CASES = ([("parity", c) for c in ["10x12", "37x45", "128x128", "300x257"]]
                 + [("parity_gomatch", c) for c in ["10x12", "37x45", "128x128", "300x257"]])
ALL_CASES = DEFAULT_CASES + [pytest.param("parity", "1024x1024", marks=pytest.mark.slow)]

# Shared shape of the synthetic fixed-iteration tests: (n3d, n2d) at most (30, 25).
SMALL_N3D, SMALL_N2D = 32, 27


def load_case(fixture: str, case: str):
    return np.load(require_shared(fixture) / f"case_{case}.npz")


def padded_size(n3d: int, n2d: int) -> tuple[int, int]:
    return max(n3d, FIXTURE_N3D), max(n2d, FIXTURE_N2D)


def unpad_dustbin_matrix(matrix: np.ndarray, n3d: int, n2d: int) -> np.ndarray:
    rows = list(range(n3d)) + [matrix.shape[0] - 1]
    cols = list(range(n2d)) + [matrix.shape[1] - 1]
    return matrix[np.ix_(rows, cols)]


def unpad_dustbin_vector(vector: np.ndarray, n: int) -> np.ndarray:
    return np.append(vector[:n], vector[-1])


def masks(sizes3d, sizes2d, n3d_max, n2d_max):
    mask3d = np.arange(n3d_max)[None, :] < np.asarray(sizes3d)[:, None]
    mask2d = np.arange(n2d_max)[None, :] < np.asarray(sizes2d)[:, None]
    return jnp.asarray(mask3d), jnp.asarray(mask2d)


def numpy_cells(mask3d, mask2d) -> np.ndarray:
    """(B, N+1, M+1) bool: valid rows (and the dustbin) times valid columns."""
    rows = np.concatenate([np.asarray(mask3d), np.ones((len(mask3d), 1), bool)], axis=1)
    cols = np.concatenate([np.asarray(mask2d), np.ones((len(mask2d), 1), bool)], axis=1)
    return rows[:, :, None] & cols[:, None, :]


def numpy_sinkhorn(cost: np.ndarray, iters: int, eps: float):
    """The reference iteration on one unpadded (n3d+1, n2d+1) cost, float64."""
    cost = cost.astype(np.float64)
    n3d, n2d = cost.shape[0] - 1, cost.shape[1] - 1
    mu = np.append(np.ones(n3d), n2d) / (n3d + n2d)
    nu = np.append(np.ones(n2d), n3d) / (n3d + n2d)
    u, v = np.zeros(n3d + 1), np.zeros(n2d + 1)

    def lse(x, axis):
        top = x.max(axis=axis, keepdims=True)
        return (top + np.log(np.exp(x - top).sum(axis=axis, keepdims=True))).squeeze(axis)

    for _ in range(iters):
        u = eps * (np.log(mu + 1e-8) - lse((-cost + u[:, None] + v[None, :]) / eps, 1)) + u
        v = eps * (np.log(nu + 1e-8) - lse((-cost + u[:, None] + v[None, :]) / eps, 0)) + v
    return u, v, np.exp((-cost + u[:, None] + v[None, :]) / eps)


def random_cost(rng, n3d, n2d, bin_score=1.0):
    cost = rng.uniform(0.0, 2.0, size=(n3d + 1, n2d + 1)).astype(np.float32)
    cost[-1, :] = bin_score
    cost[:, -1] = bin_score
    return cost


def unit_rows(rng, rows, dim):
    vectors = rng.normal(size=(rows, dim)).astype(np.float32)
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def rel_err(actual, expected):
    return float(np.max(np.abs(np.asarray(actual) - expected)) / np.max(np.abs(expected)))


@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_cost_with_dustbins_matches_fixture(fixture, case):
    data = load_case(fixture, case)
    n3d, n2d = len(data["desc3d_final"]), len(data["desc2d_final"])
    n3d_max, n2d_max = padded_size(n3d, n2d)
    # Padded rows are unit descriptors too: only the masks may zero their cells.
    rng = np.random.default_rng(0)
    desc3d = unit_rows(rng, n3d_max, data["desc3d_final"].shape[1])
    desc2d = unit_rows(rng, n2d_max, data["desc2d_final"].shape[1])
    desc3d[:n3d], desc2d[:n2d] = data["desc3d_final"], data["desc2d_final"]
    mask3d, mask2d = masks([n3d], [n2d], n3d_max, n2d_max)
    bin_score = data["ot_cost"][-1, -1]
    cost = cost_with_dustbins(jnp.asarray(desc3d)[None], jnp.asarray(desc2d)[None],
                              jnp.asarray(bin_score), mask3d, mask2d)
    chex.assert_shape(cost, (1, n3d_max + 1, n2d_max + 1))
    # Documented layout: the fixture's cost on the valid block and its dustbins,
    # bin_score along the whole last row and column, 0 at the other padded cells.
    expected = pad_dustbin_matrix(data["ot_cost"], n3d_max, n2d_max, 0.0)
    expected[-1, :] = bin_score
    expected[:, -1] = bin_score
    np.testing.assert_allclose(np.asarray(cost)[0], expected, rtol=0, atol=1e-5)


@PATHS
@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_sinkhorn_reproduces_fixture(fixture, case, inner_cost_range):
    data = load_case(fixture, case)
    n3d, n2d = data["ot_cost"].shape[0] - 1, data["ot_cost"].shape[1] - 1
    n3d_max, n2d_max = padded_size(n3d, n2d)
    cost = pad_dustbin_matrix(data["ot_cost"], n3d_max, n2d_max, 7.0)
    mask3d, mask2d = masks([n3d], [n2d], n3d_max, n2d_max)
    result = jax.device_get(sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d,
                                     iters=int(data["sinkhorn_iters"]), eps=0.1,
                                     inner_cost_range=inner_cost_range))
    assert rel_err(unpad_dustbin_vector(result.u[0], n3d), data["ot_u"]) <= 1e-4
    assert rel_err(unpad_dustbin_vector(result.v[0], n2d), data["ot_v"]) <= 1e-4
    scores = unpad_dustbin_matrix(result.scores[0], n3d, n2d)
    assert rel_err(scores, data["ot_scores"]) <= 1e-4
    np.testing.assert_allclose(np.exp(result.log_scores[0]), result.scores[0], rtol=1e-6)


@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_until_converged_reproduces_iteration_count(fixture, case):
    data = load_case(fixture, case)
    n3d, n2d = data["ot_cost"].shape[0] - 1, data["ot_cost"].shape[1] - 1
    n3d_max, n2d_max = padded_size(n3d, n2d)
    cost = pad_dustbin_matrix(data["ot_cost"], n3d_max, n2d_max, 7.0)
    mask3d, mask2d = masks([n3d], [n2d], n3d_max, n2d_max)
    # Op by op, as before: the stop value sits at float32 round-off here, and a
    # fused (jitted) program may round differently (see the batched test below).
    result, iterations = sk.sinkhorn_until_converged(jnp.asarray(cost)[None], mask3d, mask2d,
                                                     max_iters=20, eps=0.1, tol=1e-6)
    assert int(iterations[0]) == int(data["sinkhorn_iters"])
    scores = unpad_dustbin_matrix(np.asarray(result.scores)[0], n3d, n2d)
    assert rel_err(scores, data["ot_scores"]) <= 1e-4


def test_until_converged_runs_each_sample_as_alone():
    """The small fixture samples, padded into one jitted batch, keep their own stop
    iterations (8, 11, 13, 20)."""
    cases = [load_case(fixture, case) for fixture in ("parity", "parity_gomatch")
             for case in ("10x12", "37x45")]
    n3d_max, n2d_max = 45, 37
    sizes3d = [d["ot_cost"].shape[0] - 1 for d in cases]
    sizes2d = [d["ot_cost"].shape[1] - 1 for d in cases]
    costs = np.stack([pad_dustbin_matrix(d["ot_cost"], n3d_max, n2d_max, 7.0) for d in cases])
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    result, iterations = sinkhorn_until_converged(jnp.asarray(costs), mask3d, mask2d,
                                                  max_iters=20, eps=0.1, tol=1e-6)
    np.testing.assert_array_equal(iterations, [d["sinkhorn_iters"] for d in cases])
    all_scores = np.asarray(result.scores)
    for b, data in enumerate(cases):
        scores = unpad_dustbin_matrix(all_scores[b], sizes3d[b], sizes2d[b])
        assert rel_err(scores, data["ot_scores"]) <= 1e-4


@pytest.mark.parametrize("sizes3d,sizes2d", [([3, 5], [4, 2]), ([7, 0], [6, 0]), ([1, 9], [8, 8])])
def test_log_marginals_match_closed_form(sizes3d, sizes2d):
    n3d_max, n2d_max = 9, 8
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    log_mu, log_nu = log_marginals(mask3d, mask2d)
    chex.assert_shape(log_mu, (2, n3d_max + 1))
    chex.assert_shape(log_nu, (2, n2d_max + 1))
    for b, (n3d, n2d) in enumerate(zip(sizes3d, sizes2d)):
        total = max(n3d + n2d, 1)
        expected_mu = np.full(n3d_max + 1, -np.inf)
        expected_mu[:n3d] = np.log(1.0 / total + 1e-8)
        expected_mu[-1] = np.log(n2d / total + 1e-8)
        expected_nu = np.full(n2d_max + 1, -np.inf)
        expected_nu[:n2d] = np.log(1.0 / total + 1e-8)
        expected_nu[-1] = np.log(n3d / total + 1e-8)
        np.testing.assert_allclose(np.asarray(log_mu)[b], expected_mu, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(log_nu)[b], expected_nu, rtol=1e-6)


@PATHS
@pytest.mark.parametrize("n3d,n2d,iters", [(4, 6, 3), (11, 9, 20), (30, 25, 7)])
def test_sinkhorn_matches_numpy_float64(n3d, n2d, iters, inner_cost_range):
    rng = np.random.default_rng(n3d * 100 + n2d)
    cost = random_cost(rng, n3d, n2d, bin_score=0.8)
    u, v, plan = numpy_sinkhorn(cost, iters, eps=0.1)
    # Padded cells cost -5, far below any real one: a leak would dominate the plan.
    padded = pad_dustbin_matrix(cost, SMALL_N3D, SMALL_N2D, -5.0)
    mask3d, mask2d = masks([n3d], [n2d], SMALL_N3D, SMALL_N2D)
    result = jax.device_get(sinkhorn(jnp.asarray(padded)[None], mask3d, mask2d,
                                     iters=iters, eps=0.1, inner_cost_range=inner_cost_range))
    assert rel_err(unpad_dustbin_vector(result.u[0], n3d), u) <= 1e-4
    assert rel_err(unpad_dustbin_vector(result.v[0], n2d), v) <= 1e-4
    assert rel_err(unpad_dustbin_matrix(result.scores[0], n3d, n2d), plan) <= 1e-4


@PATHS
@pytest.mark.parametrize("sizes3d,sizes2d", [([5, 12], [7, 3]), ([12, 1], [9, 9])])
def test_padded_batch_equals_unpadded_samples(sizes3d, sizes2d, inner_cost_range):
    n3d_max, n2d_max = 14, 10
    rng = np.random.default_rng(sum(sizes3d) + 7 * sum(sizes2d))
    singles = [random_cost(rng, n3d, n2d) for n3d, n2d in zip(sizes3d, sizes2d)]
    # Padded cells hold large, varied values: they must not matter at all.
    padded = np.stack([pad_dustbin_matrix(c, n3d_max, n2d_max, 0.0) for c in singles])
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    cells = numpy_cells(mask3d, mask2d)
    padded = np.where(cells, padded, rng.uniform(-50, 50, padded.shape)).astype(np.float32)

    batched = jax.device_get(sinkhorn(jnp.asarray(padded), mask3d, mask2d, iters=20, eps=0.1,
                                      inner_cost_range=inner_cost_range))
    chex.assert_shape(batched.scores, (2, n3d_max + 1, n2d_max + 1))
    assert np.all(batched.scores[~cells] == 0.0)
    assert np.all(batched.log_scores[~cells] <= -1e29)
    assert np.all(np.isfinite(batched.log_scores))
    for b, (n3d, n2d) in enumerate(zip(sizes3d, sizes2d)):
        single = jax.device_get(sinkhorn(jnp.asarray(singles[b])[None],
                                         *masks([n3d], [n2d], n3d, n2d), iters=20, eps=0.1,
                                         inner_cost_range=inner_cost_range))
        scores = unpad_dustbin_matrix(batched.scores[b], n3d, n2d)
        np.testing.assert_allclose(scores, single.scores[0], rtol=1e-5, atol=1e-9)
        u = unpad_dustbin_vector(batched.u[b], n3d)
        np.testing.assert_allclose(u, single.u[0], rtol=1e-5, atol=1e-6)
        assert np.all(batched.u[b, n3d:n3d_max] == 0.0)
        assert np.all(batched.v[b, n2d:n2d_max] == 0.0)


@pytest.mark.parametrize("n3d,n2d", [(6, 9), (20, 13)])
def test_converged_plan_has_the_reference_marginals(n3d, n2d):
    rng = np.random.default_rng(n3d + n2d)
    n3d_max, n2d_max = 23, 15
    cost = pad_dustbin_matrix(random_cost(rng, n3d, n2d, bin_score=1.2), n3d_max, n2d_max, 0.0)
    mask3d, mask2d = masks([n3d], [n2d], n3d_max, n2d_max)
    result = sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d, iters=300, eps=0.1)
    plan = unpad_dustbin_matrix(np.asarray(result.scores, np.float64)[0], n3d, n2d)
    total = n3d + n2d
    mu = np.append(np.ones(n3d), n2d) / total
    nu = np.append(np.ones(n2d), n3d) / total
    np.testing.assert_allclose(plan.sum(axis=1), mu, rtol=1e-3)
    np.testing.assert_allclose(plan.sum(axis=0), nu, rtol=1e-3)


@PATHS
def test_gradients_are_finite_and_ignore_padding(inner_cost_range):
    rng = np.random.default_rng(3)
    n3d_max, n2d_max, dim = 8, 6, 16
    sizes3d, sizes2d = [5, 8, 0], [6, 2, 0]
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    desc3d = rng.normal(size=(3, n3d_max, dim)).astype(np.float32)
    desc2d = rng.normal(size=(3, n2d_max, dim)).astype(np.float32)
    desc3d /= np.linalg.norm(desc3d, axis=-1, keepdims=True)
    desc2d /= np.linalg.norm(desc2d, axis=-1, keepdims=True)
    desc2d[0, 1] = desc3d[0, 2]            # a zero distance: the 1e-30 clamp
    weights = jnp.asarray(rng.uniform(size=(3, n3d_max + 1, n2d_max + 1)), jnp.float32)
    cells = jnp.asarray(numpy_cells(mask3d, mask2d))

    def objective(d3, d2, bin_score):
        cost = sk.cost_with_dustbins(d3, d2, bin_score, mask3d, mask2d)
        result = sk.sinkhorn(cost, mask3d, mask2d, iters=20, eps=0.1,
                             inner_cost_range=inner_cost_range)
        return jnp.sum(jnp.where(cells, weights * result.log_scores, 0.0)) + \
            jnp.sum(result.scores)

    grads = jax.device_get(jax.jit(jax.grad(objective, argnums=(0, 1, 2)))(
        jnp.asarray(desc3d), jnp.asarray(desc2d), jnp.float32(1.0)))
    for grad in grads:
        assert np.all(np.isfinite(grad))
    assert np.all(grads[0][~np.asarray(mask3d)] == 0.0)
    assert np.all(grads[1][~np.asarray(mask2d)] == 0.0)
    assert float(grads[2]) != 0.0


@pytest.mark.parametrize("eps", [0.1, 0.04])
def test_matvec_path_equals_logsumexp_path_with_gradients(eps):
    """Costs of unit descriptors (inner range 2) with padding and an empty filler: the
    matrix-vector iterations give the logsumexp iterations' plan and gradients."""
    rng = np.random.default_rng(11)
    n3d_max, n2d_max, dim = 40, 33, 16
    sizes3d, sizes2d = [40, 17, 0], [25, 33, 0]
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    desc3d = np.stack([unit_rows(rng, n3d_max, dim) for _ in sizes3d])
    desc2d = np.stack([unit_rows(rng, n2d_max, dim) for _ in sizes2d])
    desc2d[0, 3] = desc3d[0, 5]            # a zero distance
    weights = jnp.asarray(rng.uniform(size=(3, n3d_max + 1, n2d_max + 1)), jnp.float32)
    cells = jnp.asarray(numpy_cells(mask3d, mask2d))

    def solve(d3, d2, bin_score, inner_cost_range):
        cost = sk.cost_with_dustbins(d3, d2, bin_score, mask3d, mask2d)
        return sk.sinkhorn(cost, mask3d, mask2d, iters=20, eps=eps,
                           inner_cost_range=inner_cost_range)

    def objective(d3, d2, bin_score, inner_cost_range):
        result = solve(d3, d2, bin_score, inner_cost_range)
        return jnp.sum(jnp.where(cells, weights * result.log_scores, 0.0)) + jnp.sum(result.scores)

    args = (jnp.asarray(desc3d), jnp.asarray(desc2d), jnp.float32(0.7))
    outputs, grads = {}, {}
    for path in (None, 2.0):
        outputs[path] = jax.device_get(jax.jit(solve, static_argnums=3)(*args, path))
        grads[path] = jax.device_get(jax.jit(jax.grad(objective, argnums=(0, 1, 2)),
                                             static_argnums=3)(*args, path))
    logsumexp, matvec = outputs[None], outputs[2.0]
    np.testing.assert_allclose(matvec.scores, logsumexp.scores, rtol=2e-5, atol=1e-9)
    np.testing.assert_allclose(matvec.u, logsumexp.u, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(matvec.v, logsumexp.v, rtol=1e-5, atol=1e-6)
    assert np.all(matvec.scores[~np.asarray(cells)] == 0.0)
    for reference, value in zip(grads[None], grads[2.0]):
        assert np.all(np.isfinite(value))
        np.testing.assert_allclose(value, reference, rtol=1e-4, atol=1e-5 * np.abs(reference).max())


def test_matvec_path_needs_the_range_bound():
    """A bound too wide for float32 (range / eps > 60) falls back to the logsumexp path:
    with costs far outside it the result stays the logsumexp one."""
    rng = np.random.default_rng(12)
    cost = random_cost(rng, 12, 9) * 20.0          # inner range 40, 400 at eps 0.1
    mask3d, mask2d = masks([12], [9], 12, 9)
    expected = jax.device_get(sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d, iters=20, eps=0.1))
    wide = jax.device_get(sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d, iters=20, eps=0.1,
                                   inner_cost_range=40.0))
    np.testing.assert_array_equal(wide.scores, expected.scores)
