"""Entropic optimal transport with dustbins, in the log domain, over padded batches.

The reference (gomatch/models/ot.py, used unchanged by A2-GNN) runs one sample at a
time. Here every function takes a batch padded to N 3D rows and M 2D columns plus
explicit masks; the dustbin row and column sit at the LAST index of the padded
axes (row N, column M), so score matrices have the layout of `matches_bin`.

A cell takes part in the transport iff its row and its column are valid, where the
valid rows are the valid 3D points plus the dustbin row, the valid columns the
valid 2D points plus the dustbin column. Padded cells never enter a logsumexp: the
plan is exactly 0 there and its log is `LOG_ZERO`.

Facts taken from the reference: marginals `mu = [1]*N + [M]` and `nu = [1]*M + [N]`,
both over `(M + N)` with the valid counts; `1e-8` is added to the marginals inside
the log; `u` is updated first, then `v` from the new `u`; `u = v = 0` initially;
the early stop compares the L2 norm of the change of `u` over one iteration with
the threshold (1e-6) after that iteration, at most 20 iterations.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Log of the plan at padded cells: finite so that sums and gradients stay finite,
# far below any real log-probability (float32 exp of it is exactly 0).
LOG_ZERO = -1e30

# Cost at padded cells inside the early-stopping iterations: `exp(-PADDED_COST / eps)`
# is exactly 0, and the value stays finite.
PADDED_COST = 1e30

# The reference adds it to the marginals before taking their log.
MARGINAL_LOG_OFFSET = 1e-8


class SinkhornResult(NamedTuple):
    """Output of `sinkhorn` / `sinkhorn_until_converged`.

    Attributes:
      log_scores: (B, N+1, M+1) log of the plan, `(-C + u_i + v_j) / eps` at valid
        cells, `LOG_ZERO` at padded cells.
      scores: (B, N+1, M+1) the plan `exp(log_scores)`, exactly 0 at padded cells.
      u: (B, N+1) row potentials, 0 at padded rows.
      v: (B, M+1) column potentials, 0 at padded columns.
    """

    log_scores: jax.Array
    scores: jax.Array
    u: jax.Array
    v: jax.Array


def _with_dustbin(mask: jax.Array) -> jax.Array:
    """(B, K) bool -> (B, K+1) bool with the dustbin entry (last) valid."""
    return jnp.concatenate([mask, jnp.ones_like(mask[:, :1])], axis=1)


def cell_mask(mask3d: jax.Array, mask2d: jax.Array) -> jax.Array:
    """(B, N) bool, (B, M) bool -> (B, N+1, M+1) bool: cells that take part in OT."""
    return _with_dustbin(mask3d)[:, :, None] & _with_dustbin(mask2d)[:, None, :]


def cost_with_dustbins(desc3d: jax.Array, desc2d: jax.Array, bin_score: jax.Array,
                       mask3d: jax.Array, mask2d: jax.Array) -> jax.Array:
    """Euclidean descriptor distances with a dustbin row and column.

    Args:
      desc3d: (B, N, D) L2-normalised 3D descriptors.
      desc2d: (B, M, D) L2-normalised 2D descriptors.
      bin_score: () the learned dustbin cost.
      mask3d: (B, N) bool valid 3D points.
      mask2d: (B, M) bool valid 2D points.
    Returns:
      (B, N+1, M+1): `[i, j] = sqrt(max(|a_i|^2 + |b_j|^2 - 2 a_i.b_j, 1e-30))` on the
      valid block, `bin_score` on the last row and column (corner included), 0 at
      padded cells.
    """
    sq3d = jnp.sum(desc3d * desc3d, axis=-1)
    sq2d = jnp.sum(desc2d * desc2d, axis=-1)
    dot = jnp.einsum("bnd,bmd->bnm", desc3d, desc2d)
    sqdist = sq3d[:, :, None] + sq2d[:, None, :] - 2.0 * dot
    dist = jnp.sqrt(jnp.maximum(sqdist, 1e-30))
    dist = jnp.where(mask3d[:, :, None] & mask2d[:, None, :], dist, 0.0)
    batch, n3d, n2d = dist.shape
    bins = jnp.asarray(bin_score, dist.dtype)
    cost = jnp.concatenate([dist, jnp.broadcast_to(bins, (batch, n3d, 1))], axis=2)
    return jnp.concatenate([cost, jnp.broadcast_to(bins, (batch, 1, n2d + 1))], axis=1)


def log_marginals(mask3d: jax.Array, mask2d: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Log of the reference's dustbin marginals, `log(mu + 1e-8)`, `log(nu + 1e-8)`.

    With n, m the valid counts of a sample: `mu = [1]*n + [m] / (m + n)` over the
    valid rows then the dustbin row, `nu = [1]*m + [n] / (m + n)`. An all-padding
    sample (n = m = 0) gets zero marginals (finite logs) instead of 0/0.

    Args:
      mask3d: (B, N) bool; mask2d: (B, M) bool.
    Returns:
      log_mu (B, N+1), log_nu (B, M+1), float32; `-inf` at padded entries.
    """
    n3d = jnp.sum(mask3d, axis=1).astype(jnp.float32)
    n2d = jnp.sum(mask2d, axis=1).astype(jnp.float32)
    total = jnp.maximum(n3d + n2d, 1.0)[:, None]
    mu = jnp.concatenate([jnp.ones(mask3d.shape, jnp.float32), n2d[:, None]], 1) / total
    nu = jnp.concatenate([jnp.ones(mask2d.shape, jnp.float32), n3d[:, None]], 1) / total
    log_mu = jnp.where(_with_dustbin(mask3d), jnp.log(mu + MARGINAL_LOG_OFFSET), -jnp.inf)
    log_nu = jnp.where(_with_dustbin(mask2d), jnp.log(nu + MARGINAL_LOG_OFFSET), -jnp.inf)
    return log_mu, log_nu


def _log_kernel(cost: jax.Array, cells: jax.Array, eps: float) -> jax.Array:
    """(B, N+1, M+1) `-C / eps` at the transport cells, `LOG_ZERO` elsewhere.

    Built once per solve, so the masks never enter the iterations: a padded cell's
    `exp` is exactly 0 beside any valid cell of its row or column, and a padded row
    or column (all `LOG_ZERO`) gets a finite value and gradient that the potentials'
    mask then discards (every valid row and column holds its dustbin cell).
    """
    return jnp.where(cells, -cost / eps, LOG_ZERO)


def _sinkhorn_step(kernel, kernel_t, log_mu, log_nu, rows, cols, u, v):
    """One reference iteration in potentials scaled by 1/eps: u from v, then v from u.

    The reference's `u += eps * (log_mu - lse_j((-C + u_i + v_j) / eps))` is
    `u / eps = log_mu - lse_j(-C_ij / eps + v_j / eps)` (u_i leaves the logsumexp).
    Both logsumexps run over the last axis: `kernel_t` is the transposed kernel,
    (B, M+1, N+1), as XLA:CPU reduces a long minor axis fastest.
    """
    u = jnp.where(rows, log_mu - jax.nn.logsumexp(kernel + v[:, None, :], axis=2), 0.0)
    v = jnp.where(cols, log_nu - jax.nn.logsumexp(kernel_t + u[:, None, :], axis=2), 0.0)
    return u, v


# Largest exponent range of the inner block for the matrix-vector iterations: every
# exp(kernel - max) stays above float32's smallest normal (about e^-87) with room.
MATVEC_MAX_EXPONENT_RANGE = 60.0


class _ScaledInner(NamedTuple):
    """The inner (3D point x 2D point) block as `exp(kernel - kernel_max)`, for
    logsumexps as matrix-vector products; the dustbin row and column stay logs."""
    scaled: jax.Array       # (B, N, M), exp(kernel_ij - kernel_max), 0 at padded cells
    kernel_max: jax.Array   # (B,) max of the kernel over the valid inner cells
    bin_col: jax.Array      # (B, N) kernel of the dustbin column
    bin_row: jax.Array      # (B, M+1) kernel of the dustbin row (corner last)


def _scaled_inner(kernel: jax.Array, cells: jax.Array) -> _ScaledInner:
    inner, inner_cells = kernel[:, :-1, :-1], cells[:, :-1, :-1]
    masked = jnp.where(inner_cells, inner, -jnp.inf)
    kernel_max = jnp.max(masked, axis=(1, 2))
    kernel_max = jnp.where(jnp.isfinite(kernel_max), kernel_max, 0.0)   # no valid cell
    scaled = jnp.where(inner_cells, jnp.exp(inner - kernel_max[:, None, None]), 0.0)
    return _ScaledInner(scaled, kernel_max, kernel[:, :-1, -1], kernel[:, -1, :])


def _masked_exp_shift(x: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(exp(x - max) at valid entries, 0 elsewhere; max) over the last axis of (B, K);
    max = 0 where no entry is valid."""
    top = jnp.max(jnp.where(valid, x, -jnp.inf), axis=-1)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    return jnp.where(valid, jnp.exp(x - top[:, None]), 0.0), top


def _log_of_products(products: jax.Array, valid: jax.Array, shift: jax.Array) -> jax.Array:
    """`log(products) + shift` at valid entries (products > 0 there), 0 elsewhere;
    the guard keeps `log` and its gradient finite at padded entries."""
    return jnp.where(valid, jnp.log(jnp.where(valid, products, 1.0)) + shift[:, None], 0.0)


def _sinkhorn_step_matvec(inner: _ScaledInner, log_mu, log_nu, rows, cols, u, v):
    """`_sinkhorn_step` with the inner block's logsumexps as matrix-vector products.

    `lse_j(K_ij + v_j) = log(sum_j exp(K_ij - K_max) exp(v_j - v_max)) + K_max + v_max`
    over the 2D points, combined with the dustbin column's term by `logaddexp`. With
    the inner exponents in a range of at most `MATVEC_MAX_EXPONENT_RANGE`, the largest
    product of a row is at least e^-60, so whatever underflows to 0 is below float32
    round-off of the sum: the same iteration, with no exp per cell and iteration.
    """
    rows_in, cols_in = rows[:, :-1], cols[:, :-1]
    exp_v, v_max = _masked_exp_shift(v[:, :-1], cols_in)
    row_sums = jnp.einsum("bnm,bm->bn", inner.scaled, exp_v)
    row_lse = jnp.logaddexp(_log_of_products(row_sums, rows_in, inner.kernel_max + v_max),
                            inner.bin_col + v[:, -1:])
    bin_row_lse = jax.nn.logsumexp(jnp.where(cols, inner.bin_row + v, -jnp.inf), axis=-1)
    u = jnp.where(rows, log_mu - jnp.concatenate([row_lse, bin_row_lse[:, None]], 1), 0.0)

    exp_u, u_max = _masked_exp_shift(u[:, :-1], rows_in)
    col_sums = jnp.einsum("bnm,bn->bm", inner.scaled, exp_u)
    col_lse = jnp.logaddexp(_log_of_products(col_sums, cols_in, inner.kernel_max + u_max),
                            inner.bin_row[:, :-1] + u[:, -1:])
    bin_col_with_corner = jnp.concatenate([inner.bin_col, inner.bin_row[:, -1:]], 1)
    bin_col_lse = jax.nn.logsumexp(jnp.where(rows, bin_col_with_corner + u, -jnp.inf), axis=-1)
    v = jnp.where(cols, log_nu - jnp.concatenate([col_lse, bin_col_lse[:, None]], 1), 0.0)
    return u, v


def _reference_step(masked_cost, masked_cost_t, log_mu, log_nu, rows, cols, u, v, eps):
    """One iteration in the reference's own arithmetic, unscaled potentials.

    The early stop compares the change of u with 1e-6, which is at float32 round-off
    for these potentials; only the reference's operations in its order reproduce the
    iteration at which it stops. `masked_cost` is the cost with `PADDED_COST` at
    padded cells (their `exp` is exactly 0 beside the valid cells, as the
    reference's absent cells).
    """
    plan_rows = (-masked_cost + u[:, :, None] + v[:, None, :]) / eps
    u = jnp.where(rows, eps * (log_mu - jax.nn.logsumexp(plan_rows, axis=2)) + u, 0.0)
    plan_cols = (-masked_cost_t + v[:, :, None] + u[:, None, :]) / eps
    v = jnp.where(cols, eps * (log_nu - jax.nn.logsumexp(plan_cols, axis=2)) + v, 0.0)
    return u, v


def _result(kernel, cells, u, v, eps) -> SinkhornResult:
    """The plan from scaled potentials; `u`, `v` returned in the reference's scale."""
    log_scores = jnp.where(cells, kernel + u[:, :, None] + v[:, None, :], LOG_ZERO)
    scores = jnp.where(cells, jnp.exp(log_scores), 0.0)
    return SinkhornResult(log_scores=log_scores, scores=scores, u=eps * u, v=eps * v)


class _Problem(NamedTuple):
    """What the iterations read, computed once per solve."""
    cells: jax.Array      # (B, N+1, M+1) bool
    rows: jax.Array       # (B, N+1) bool
    cols: jax.Array       # (B, M+1) bool
    log_mu: jax.Array     # (B, N+1), 0 at padded rows
    log_nu: jax.Array     # (B, M+1), 0 at padded columns
    kernel: jax.Array     # (B, N+1, M+1)
    kernel_t: jax.Array   # (B, M+1, N+1)


def _problem(cost, mask3d, mask2d, eps) -> _Problem:
    _check_shapes(cost, mask3d, mask2d)
    cells = cell_mask(mask3d, mask2d)
    rows, cols = _with_dustbin(mask3d), _with_dustbin(mask2d)
    log_mu, log_nu = log_marginals(mask3d, mask2d)
    kernel = _log_kernel(cost, cells, eps)
    # The marginals' -inf at padded entries is never used (those potentials are 0).
    return _Problem(cells, rows, cols, jnp.where(rows, log_mu, 0.0).astype(cost.dtype),
                    jnp.where(cols, log_nu, 0.0).astype(cost.dtype), kernel,
                    jnp.swapaxes(kernel, 1, 2))


def _check_shapes(cost, mask3d, mask2d):
    batch, rows, cols = cost.shape
    if mask3d.shape != (batch, rows - 1) or mask2d.shape != (batch, cols - 1):
        raise ValueError(
            f"sinkhorn: cost has shape {cost.shape} (B, N+1, M+1) but mask3d is "
            f"{mask3d.shape} and mask2d {mask2d.shape}; expected "
            f"{(batch, rows - 1)} and {(batch, cols - 1)}")


def sinkhorn(cost: jax.Array, mask3d: jax.Array, mask2d: jax.Array, iters: int,
             eps: float, sample_iters: jax.Array | None = None,
             inner_cost_range: float | None = None) -> SinkhornResult:
    """Log-domain Sinkhorn with a fixed number of iterations (`lax.scan`).

    The training port (DESIGN.md): the reference's early stop is data dependent;
    a fixed count keeps the graph static and differentiable by `scan`. Run with the
    iteration count the reference took, it reproduces the reference's potentials.

    With `inner_cost_range` (a bound on max - min of the cost over the valid
    non-dustbin cells: 2 for distances of unit descriptors) and
    `inner_cost_range / eps <= MATVEC_MAX_EXPONENT_RANGE`, the iterations run as
    matrix-vector products on the exponentiated inner block (`_sinkhorn_step_matvec`),
    equal up to float32 round-off; else one logsumexp per cell and iteration.

    Args:
      cost: (B, N+1, M+1) cost with dustbins (see `cost_with_dustbins`).
      mask3d: (B, N) bool; mask2d: (B, M) bool.
      iters: number of iterations (static).
      eps: entropic regularisation (0.1 in the reference).
      sample_iters: optional (B,) int, sample b stops after `min(iters,
        sample_iters[b])` iterations (samples with different counts in one program).
    Returns:
      SinkhornResult.
    """
    problem = _problem(cost, mask3d, mask2d, eps)
    if inner_cost_range is not None and inner_cost_range / eps <= MATVEC_MAX_EXPONENT_RANGE:
        inner = _scaled_inner(problem.kernel, problem.cells)
        update = lambda u, v: _sinkhorn_step_matvec(inner, problem.log_mu, problem.log_nu,
                                                    problem.rows, problem.cols, u, v)
    else:
        update = lambda u, v: _sinkhorn_step(problem.kernel, problem.kernel_t, problem.log_mu,
                                             problem.log_nu, problem.rows, problem.cols, u, v)

    # Rematerialised: the backward pass recomputes each iteration's intermediates
    # instead of storing them for all iterations (the logsumexp path's are
    # (B, N+1, M+1): at B = 16, N = M = 1024 about 2.9 GB of gradient scratch).
    @jax.checkpoint
    def step(carry, count):
        u, v = carry
        new_u, new_v = update(u, v)
        if sample_iters is not None:
            going = (count < sample_iters)[:, None]
            new_u, new_v = jnp.where(going, new_u, u), jnp.where(going, new_v, v)
        return (new_u, new_v), None

    init = (jnp.zeros(problem.rows.shape, cost.dtype), jnp.zeros(problem.cols.shape, cost.dtype))
    (u, v), _ = jax.lax.scan(step, init, jnp.arange(iters))
    return _result(problem.kernel, problem.cells, u, v, eps)


def sinkhorn_until_converged(cost: jax.Array, mask3d: jax.Array, mask2d: jax.Array,
                             max_iters: int = 20, eps: float = 0.1,
                             tol: float = 1e-6) -> tuple[SinkhornResult, jax.Array]:
    """The reference's Sinkhorn with early stop, per sample (`lax.while_loop`).

    After each iteration a sample stops when the L2 norm of the change of its `u`
    is below `tol`; a stopped sample keeps its potentials while the others go on,
    so every sample of a batch gets exactly what the reference computes for it
    alone. For inference only (no reverse-mode gradient through a while loop).

    Args:
      cost: (B, N+1, M+1); mask3d: (B, N) bool; mask2d: (B, M) bool.
      max_iters: at most this many iterations (20 in the reference).
      eps: entropic regularisation; tol: stop threshold on |u_new - u|_2.
    Returns:
      (SinkhornResult, iterations (B,) int32 run per sample).
    """
    problem = _problem(cost, mask3d, mask2d, eps)
    masked_cost = jnp.where(problem.cells, cost, PADDED_COST)
    masked_cost_t = jnp.swapaxes(masked_cost, 1, 2)
    batch = cost.shape[0]

    def keep_going(state):
        count, _, _, _, active = state
        return (count < max_iters) & jnp.any(active)

    def body(state):
        count, iterations, u, v, active = state
        new_u, new_v = _reference_step(masked_cost, masked_cost_t, problem.log_mu,
                                       problem.log_nu, problem.rows, problem.cols, u, v, eps)
        change = jnp.sqrt(jnp.sum(jnp.square(new_u - u), axis=1))
        u = jnp.where(active[:, None], new_u, u)
        v = jnp.where(active[:, None], new_v, v)
        iterations = iterations + active.astype(jnp.int32)
        active = active & ~(change < tol)
        return count + 1, iterations, u, v, active

    init = (jnp.int32(0), jnp.zeros((batch,), jnp.int32),
            jnp.zeros(problem.rows.shape, cost.dtype), jnp.zeros(problem.cols.shape, cost.dtype),
            jnp.ones((batch,), bool))
    _, iterations, u, v, _ = jax.lax.while_loop(keep_going, body, init)
    return _result(problem.kernel, problem.cells, u / eps, v / eps, eps), iterations
