"""Sinkhorn with dustbins: against the reference fixtures, a float64 numpy
Sinkhorn written here, the marginals in closed form, and padding invariance."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax import sinkhorn as sk
from conftest import require_shared
from helpers import pad_dustbin_matrix

A2GNN_CASES = ["10x12", "37x45", "128x128", "300x257", "1024x1024"]
GOMATCH_CASES = ["10x12", "37x45", "128x128", "300x257"]
ALL_CASES = ([("parity", c) for c in A2GNN_CASES]
             + [("parity_gomatch", c) for c in GOMATCH_CASES])


def load_case(fixture: str, case: str):
    return np.load(require_shared(fixture) / f"case_{case}.npz")




def unpad_dustbin_matrix(matrix: np.ndarray, n3d: int, n2d: int) -> np.ndarray:
    rows = list(range(n3d)) + [matrix.shape[0] - 1]
    cols = list(range(n2d)) + [matrix.shape[1] - 1]
    return matrix[np.ix_(rows, cols)]


def masks(sizes3d, sizes2d, n3d_max, n2d_max):
    mask3d = np.arange(n3d_max)[None, :] < np.asarray(sizes3d)[:, None]
    mask2d = np.arange(n2d_max)[None, :] < np.asarray(sizes2d)[:, None]
    return jnp.asarray(mask3d), jnp.asarray(mask2d)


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


def rel_err(actual, expected):
    return float(np.max(np.abs(np.asarray(actual) - expected)) / np.max(np.abs(expected)))


@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_cost_with_dustbins_matches_fixture(fixture, case):
    data = load_case(fixture, case)
    n3d, n2d = len(data["desc3d_final"]), len(data["desc2d_final"])
    mask3d, mask2d = masks([n3d], [n2d], n3d, n2d)
    bin_score = data["ot_cost"][-1, -1]
    cost = sk.cost_with_dustbins(jnp.asarray(data["desc3d_final"])[None],
                                 jnp.asarray(data["desc2d_final"])[None],
                                 jnp.asarray(bin_score), mask3d, mask2d)
    chex.assert_shape(cost, (1, n3d + 1, n2d + 1))
    np.testing.assert_allclose(cost[0], data["ot_cost"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_sinkhorn_reproduces_fixture(fixture, case):
    data = load_case(fixture, case)
    cost = jnp.asarray(data["ot_cost"])[None]
    mask3d, mask2d = masks([cost.shape[1] - 1], [cost.shape[2] - 1],
                           cost.shape[1] - 1, cost.shape[2] - 1)
    result = sk.sinkhorn(cost, mask3d, mask2d, iters=int(data["sinkhorn_iters"]), eps=0.1)
    assert rel_err(result.u[0], data["ot_u"]) <= 1e-4
    assert rel_err(result.v[0], data["ot_v"]) <= 1e-4
    assert rel_err(result.scores[0], data["ot_scores"]) <= 1e-4
    np.testing.assert_allclose(np.exp(result.log_scores[0]), result.scores[0], rtol=1e-6)


@pytest.mark.parametrize("fixture,case", ALL_CASES)
def test_until_converged_reproduces_iteration_count(fixture, case):
    data = load_case(fixture, case)
    cost = jnp.asarray(data["ot_cost"])[None]
    mask3d, mask2d = masks([cost.shape[1] - 1], [cost.shape[2] - 1],
                           cost.shape[1] - 1, cost.shape[2] - 1)
    result, iterations = sk.sinkhorn_until_converged(cost, mask3d, mask2d, max_iters=20,
                                                     eps=0.1, tol=1e-6)
    assert int(iterations[0]) == int(data["sinkhorn_iters"])
    assert rel_err(result.scores[0], data["ot_scores"]) <= 1e-4


def test_until_converged_runs_each_sample_as_alone():
    """Two fixture samples padded into one batch keep their own stop iteration."""
    cases = [load_case("parity", "10x12"), load_case("parity", "37x45")]
    n3d_max, n2d_max = 45, 37
    costs = np.stack([pad_dustbin_matrix(d["ot_cost"], n3d_max, n2d_max, 7.0) for d in cases])
    mask3d, mask2d = masks([12, 45], [10, 37], n3d_max, n2d_max)
    converge = jax.jit(sk.sinkhorn_until_converged,
                       static_argnames=("max_iters", "eps", "tol"))
    result, iterations = converge(jnp.asarray(costs), mask3d, mask2d,
                                  max_iters=20, eps=0.1, tol=1e-6)
    np.testing.assert_array_equal(iterations, [d["sinkhorn_iters"] for d in cases])
    for b, data in enumerate(cases):
        n3d, n2d = data["ot_cost"].shape[0] - 1, data["ot_cost"].shape[1] - 1
        scores = unpad_dustbin_matrix(np.asarray(result.scores[b]), n3d, n2d)
        assert rel_err(scores, data["ot_scores"]) <= 1e-4


@pytest.mark.parametrize("sizes3d,sizes2d", [([3, 5], [4, 2]), ([7, 0], [6, 0]), ([1, 9], [8, 8])])
def test_log_marginals_match_closed_form(sizes3d, sizes2d):
    n3d_max, n2d_max = 9, 8
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    log_mu, log_nu = sk.log_marginals(mask3d, mask2d)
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
        np.testing.assert_allclose(log_mu[b], expected_mu, rtol=1e-6)
        np.testing.assert_allclose(log_nu[b], expected_nu, rtol=1e-6)


@pytest.mark.parametrize("n3d,n2d,iters", [(4, 6, 3), (11, 9, 20), (30, 25, 7)])
def test_sinkhorn_matches_numpy_float64(n3d, n2d, iters):
    rng = np.random.default_rng(n3d * 100 + n2d)
    cost = random_cost(rng, n3d, n2d, bin_score=0.8)
    u, v, plan = numpy_sinkhorn(cost, iters, eps=0.1)
    mask3d, mask2d = masks([n3d], [n2d], n3d, n2d)
    result = sk.sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d, iters=iters, eps=0.1)
    assert rel_err(result.u[0], u) <= 1e-4
    assert rel_err(result.v[0], v) <= 1e-4
    assert rel_err(result.scores[0], plan) <= 1e-4


@pytest.mark.parametrize("sizes3d,sizes2d", [([5, 12], [7, 3]), ([12, 1], [9, 9])])
def test_padded_batch_equals_unpadded_samples(sizes3d, sizes2d):
    n3d_max, n2d_max = 14, 10
    rng = np.random.default_rng(sum(sizes3d) + 7 * sum(sizes2d))
    singles = [random_cost(rng, n3d, n2d) for n3d, n2d in zip(sizes3d, sizes2d)]
    # Padded cells hold large, varied values: they must not matter at all.
    padded = np.stack([pad_dustbin_matrix(c, n3d_max, n2d_max, 0.0) for c in singles])
    mask3d, mask2d = masks(sizes3d, sizes2d, n3d_max, n2d_max)
    cells = np.asarray(sk.cell_mask(mask3d, mask2d))
    padded = np.where(cells, padded, rng.uniform(-50, 50, padded.shape)).astype(np.float32)

    batched = jax.jit(sk.sinkhorn, static_argnames=("iters", "eps"))(
        jnp.asarray(padded), mask3d, mask2d, iters=20, eps=0.1)
    chex.assert_shape(batched.scores, (2, n3d_max + 1, n2d_max + 1))
    assert np.all(np.asarray(batched.scores)[~cells] == 0.0)
    assert np.all(np.asarray(batched.log_scores)[~cells] <= -1e29)
    assert np.all(np.isfinite(batched.log_scores))
    for b, (n3d, n2d) in enumerate(zip(sizes3d, sizes2d)):
        single = sk.sinkhorn(jnp.asarray(singles[b])[None], *masks([n3d], [n2d], n3d, n2d),
                             iters=20, eps=0.1)
        scores = unpad_dustbin_matrix(np.asarray(batched.scores[b]), n3d, n2d)
        np.testing.assert_allclose(scores, single.scores[0], rtol=1e-5, atol=1e-9)
        u = np.append(np.asarray(batched.u[b])[:n3d], batched.u[b, -1])
        np.testing.assert_allclose(u, single.u[0], rtol=1e-5, atol=1e-6)
        assert np.all(np.asarray(batched.u[b])[n3d:n3d_max] == 0.0)
        assert np.all(np.asarray(batched.v[b])[n2d:n2d_max] == 0.0)


@pytest.mark.parametrize("n3d,n2d", [(6, 9), (20, 13)])
def test_converged_plan_has_the_reference_marginals(n3d, n2d):
    rng = np.random.default_rng(n3d + n2d)
    n3d_max, n2d_max = n3d + 3, n2d + 2
    cost = pad_dustbin_matrix(random_cost(rng, n3d, n2d, bin_score=1.2), n3d_max, n2d_max, 0.0)
    mask3d, mask2d = masks([n3d], [n2d], n3d_max, n2d_max)
    result = sk.sinkhorn(jnp.asarray(cost)[None], mask3d, mask2d, iters=300, eps=0.1)
    plan = unpad_dustbin_matrix(np.asarray(result.scores[0], np.float64), n3d, n2d)
    total = n3d + n2d
    mu = np.append(np.ones(n3d), n2d) / total
    nu = np.append(np.ones(n2d), n3d) / total
    np.testing.assert_allclose(plan.sum(axis=1), mu, rtol=1e-3)
    np.testing.assert_allclose(plan.sum(axis=0), nu, rtol=1e-3)


def test_gradients_are_finite_and_ignore_padding():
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
    cells = sk.cell_mask(mask3d, mask2d)

    def objective(d3, d2, bin_score):
        cost = sk.cost_with_dustbins(d3, d2, bin_score, mask3d, mask2d)
        result = sk.sinkhorn(cost, mask3d, mask2d, iters=20, eps=0.1)
        return jnp.sum(jnp.where(cells, weights * result.log_scores, 0.0)) + \
            jnp.sum(result.scores)

    grads = jax.jit(jax.grad(objective, argnums=(0, 1, 2)))(
        jnp.asarray(desc3d), jnp.asarray(desc2d), jnp.float32(1.0))
    for grad in grads:
        assert np.all(np.isfinite(grad))
    assert np.all(np.asarray(grads[0])[~np.asarray(mask3d)] == 0.0)
    assert np.all(np.asarray(grads[1])[~np.asarray(mask2d)] == 0.0)
    assert float(grads[2]) != 0.0
