"""Building blocks of A2-GNN / GoMatch in flax.linen, channels-last, with explicit masks.

Shapes: B samples, N point slots (valid first, then padding), k neighbours, C channels.
The reference's 1x1 convolutions over (B, C, N) are `PointConv` (a matmul on the last
axis). Its instance norms (no affine, eps 1e-5, biased variance) become
`masked_instance_norm`, whose statistics cover the valid entries of one sample only,
so a padded entry never changes a valid one; padded outputs are set to 0.

Parameter initialisation follows torch's Conv default (uniform in +-1/sqrt(fan_in) for
weights and biases), so that training from scratch starts where the reference starts.

Precision: every module's `dtype` is the dtype of its matmul inputs (`dense`, `product`).
float32 (the default) is the parity path. With bfloat16 the feature matmuls, edge
convolutions and attention products take bfloat16 inputs and accumulate in float32
(`preferred_element_type`); parameters, instance norms, softmax and everything outside
the matmuls stay float32, and so do the products on raw coordinates, colours and
angles (2-4 input channels: negligible work, and their inputs are the geometry).
"""
from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from a2gnn_jax.network import graph as graph_lib
from a2gnn_jax.config import ModelConfig

INSTANCE_NORM_EPS = 1e-5
LEAKY_SLOPE = 0.2
L2_NORMALIZE_EPS = 1e-12


def dense(x: jax.Array, kernel: jax.Array, dtype: Any = jnp.float32) -> jax.Array:
    """`x @ kernel` with inputs in `dtype`, accumulated and returned in float32."""
    return product("...i,io->...o", x, kernel, dtype)


def product(spec: str, a: jax.Array, b: jax.Array, dtype: Any = jnp.float32) -> jax.Array:
    """`jnp.einsum(spec, a, b)` with inputs in `dtype`, accumulated and returned in float32.

    float32 is the plain product (the parity path, bit-unchanged).
    """
    if jnp.dtype(dtype) == jnp.float32:
        return a @ b if spec == "...i,io->...o" else jnp.einsum(spec, a, b)
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype),
                      preferred_element_type=jnp.float32)


def masked_instance_norm(x: jax.Array, mask: jax.Array, eps: float = INSTANCE_NORM_EPS) -> jax.Array:
    """Instance norm per sample and channel over the valid entries of the middle axes.

    Args:
      x: (B, *S, C), e.g. (B, N, C) per point or (B, N, k, C) per edge.
      mask: (B, *S) bool, true at valid entries.
      eps: added to the (biased) variance.
    Returns:
      (B, *S, C), normalised at valid entries and 0 elsewhere.
    """
    mean, scale = instance_norm_statistics(x, mask, eps)
    return jnp.where(mask[..., None], x - mean, 0.0) * scale


def instance_norm_statistics(x: jax.Array, mask: jax.Array,
                             eps: float = INSTANCE_NORM_EPS) -> tuple[jax.Array, jax.Array]:
    """(mean, rsqrt(var + eps)) of `masked_instance_norm`, each (B, 1.., C) with the
    middle axes kept, so that `masked_instance_norm(x) = (x - mean) * scale` at valid
    entries."""
    valid = mask[..., None]
    axes = tuple(range(1, x.ndim - 1))
    # max(., 1) keeps an all-padding filler sample finite (its outputs are all 0 anyway).
    count = jnp.maximum(jnp.sum(valid, axis=axes, keepdims=True), 1).astype(x.dtype)
    mean = jnp.sum(jnp.where(valid, x, 0.0), axis=axes, keepdims=True) / count
    centred = jnp.where(valid, x - mean, 0.0)
    var = jnp.sum(centred * centred, axis=axes, keepdims=True) / count
    return mean, jax.lax.rsqrt(var + eps)


def normalized_leaky_max(h: jax.Array, valid: jax.Array) -> jax.Array:
    """`masked_max(leaky_relu(masked_instance_norm(h, valid)), valid, axis=2)` for
    h (B, N, k, C) per edge: (B, N, C).

    The instance norm (a positive scale per channel) and the leaky ReLU are
    non-decreasing, and so is their float32 rounding, so they commute with the max:
    applying them to the (B, N, C) maximum gives the same numbers without
    normalising the (B, N, k, C) tensor.
    """
    mean, scale = instance_norm_statistics(h, valid)
    top = masked_max(h, valid, axis=2)
    out = nn.leaky_relu((top - mean[:, 0]) * scale[:, 0], LEAKY_SLOPE)
    return jnp.where(jnp.any(valid, axis=2)[..., None], out, 0.0)


def masked_max(x: jax.Array, mask: jax.Array, axis: int) -> jax.Array:
    """Max over `axis` of the entries where `mask` holds; 0 where none does.

    Args:
      x: (..., C); mask: x.shape[:-1] bool.
    """
    lowest = jnp.finfo(x.dtype).min
    reduced = sum_or_max_over_axis(jnp.where(mask[..., None], x, lowest), axis, jnp.maximum)
    return jnp.where(jnp.any(mask, axis=axis)[..., None], reduced, 0.0)


def sum_or_max_over_axis(x: jax.Array, axis: int, combine=jnp.add) -> jax.Array:
    """Reduces a short middle axis (neighbours, ring positions) by `combine` of its slices.

    XLA:CPU runs a reduction over a short non-minor axis several times slower than
    the same reduction written as elementwise ops over the slices, which it fuses
    into one loop. Slices are combined in order (for sums, the order of `jnp.sum`
    on CPU).
    """
    slices = [jax.lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
    result = slices[0]
    for part in slices[1:]:
        result = combine(result, part)
    return result


def l2_normalize(x: jax.Array, mask: jax.Array) -> jax.Array:
    """`x / max(|x|, 1e-12)` per point (torch's F.normalize); padded points 0. x: (B, N, C)."""
    norm = jnp.linalg.norm(x, axis=-1, keepdims=True)
    return jnp.where(mask[..., None], x / jnp.maximum(norm, L2_NORMALIZE_EPS), 0.0)


def torch_uniform_init(fan_in: int):
    """Initialiser drawing U(-1/sqrt(fan_in), 1/sqrt(fan_in)), torch's Conv default."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)
    return init


def _linear_params(module: nn.Module, fan_in: int, features: int, use_bias: bool,
                   zero_bias_init: bool) -> tuple[jax.Array, jax.Array | None]:
    """`kernel` (fan_in, features) and `bias` (features,) or None, in `module`'s scope."""
    kernel = module.param("kernel", torch_uniform_init(fan_in), (fan_in, features))
    if not use_bias:
        return kernel, None
    bias_init = nn.initializers.zeros if zero_bias_init else torch_uniform_init(fan_in)
    return kernel, module.param("bias", bias_init, (features,))


class PointConv(nn.Module):
    """Per-point linear layer on the last axis (the reference's kernel-1 convolution).

    Params: `kernel` (C_in, C_out), `bias` (C_out,) when `use_bias`.
    """
    features: int
    use_bias: bool = True
    zero_bias_init: bool = False   # the reference zeroes the bias of the cross MLP's last conv
    dtype: Any = jnp.float32       # of the matmul inputs (module docstring)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel, bias = _linear_params(self, x.shape[-1], self.features, self.use_bias,
                                      self.zero_bias_init)
        y = dense(x, kernel, self.dtype)
        return y if bias is None else y + bias


class PointConvWeights(nn.Module):
    """The parameters of a `PointConv` (same names, shapes and initialisation), returned
    instead of applied, for callers that compose linear maps before applying them."""
    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, fan_in: int) -> tuple[jax.Array, jax.Array | None]:
        return _linear_params(self, fan_in, self.features, self.use_bias, False)


class EdgeConv(nn.Module):
    """Linear layer on the edge features `cat[x_i, x_j - x_i]`, optionally over rings.

    With `ring_size` r it is the reference's (1, r) convolution with stride r over the
    k sorted neighbours: output ring g sees neighbours g*r .. g*r + r - 1. r = 1 is the
    plain per-edge 1x1 convolution.

    Factorised so the 2C-channel edge tensor is never built: with kernel blocks
    (W_centre, W_diff) per ring position t,
    `y = x_i @ sum_t (W_centre_t - W_diff_t) + sum_t (x @ W_diff_t)[j(g*r + t)] + b`.

    Params: `kernel` (r * 2C, F) laid out as (position, [centre channels, diff
    channels]), `bias` (F,) when `use_bias`.
    """
    features: int
    ring_size: int = 1
    use_bias: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, idx: jax.Array) -> jax.Array:
        """x: (B, N, C); idx: (B, N, k) neighbour indices. Returns (B, N, k / r, F)."""
        batch, num_points, channels = x.shape
        num_neighbors = idx.shape[-1]
        if num_neighbors % self.ring_size:
            raise ValueError(f"EdgeConv: k={num_neighbors} not divisible by ring size {self.ring_size}")
        num_rings = num_neighbors // self.ring_size
        fan_in = self.ring_size * 2 * channels
        kernel = self.param("kernel", torch_uniform_init(fan_in), (fan_in, self.features))
        kernel = kernel.reshape(self.ring_size, 2, channels, self.features)
        w_centre, w_diff = kernel[:, 0], kernel[:, 1]

        centre = dense(x, jnp.sum(w_centre - w_diff, axis=0), self.dtype)     # (B, N, F)
        per_position = product("bnc,tcf->bntf", x, w_diff, self.dtype)         # (B, N, r, F)
        # Neighbour slot s = g*r + t reads row idx[s] of position t's projection.
        position = jnp.arange(num_neighbors, dtype=idx.dtype) % self.ring_size
        flat_idx = idx * self.ring_size + position
        gathered = graph_lib.gather_neighbors(
            per_position.reshape(batch, num_points * self.ring_size, self.features), flat_idx)
        rings = gathered.reshape(batch, num_points, num_rings, self.ring_size, self.features)
        y = centre[:, :, None, :] + sum_or_max_over_axis(rings, axis=3)
        if self.use_bias:
            y = y + self.param("bias", torch_uniform_init(fan_in), (self.features,))
        return y


class ResidualBlock(nn.Module):
    """`x + ReLU(IN(conv2(IN(conv1(preconv(x))))))` (the block's input is added).

    `preconv` and `conv1` compose linearly, and a per-channel constant before an
    instance norm cancels, so the block runs as `IN(x @ (W_pre W_conv1))` then
    `IN(. @ W_conv2)`: two matmuls instead of three, biases dropped (exact up to
    float32 round-off). With `raw_input` = (x0, W0), where `x = x0 @ W0 + b0` (a
    point-wise input layer), the first product runs on the narrow x0 instead.
    """
    features: int
    dtype: Any = jnp.float32       # of the feature matmuls; the raw-input product is float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array,
                 raw_input: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
        w_pre, _ = PointConvWeights(self.features, name="preconv")(x.shape[-1])
        w_conv1, _ = PointConvWeights(self.features, name="conv1")(self.features)
        w_conv2, _ = PointConvWeights(self.features, name="conv2")(self.features)
        first = w_pre @ w_conv1
        if raw_input is None:
            h = dense(x, first, self.dtype)
        else:
            raw_x, raw_kernel = raw_input
            h = raw_x @ (raw_kernel @ first)
        h = masked_instance_norm(h, mask)
        h = masked_instance_norm(dense(h, w_conv2, self.dtype), mask)
        return x + nn.relu(h)


class PointResNet(nn.Module):
    """`conv_in` then `num_blocks` residual blocks, per point. (B, N, C_in) -> (B, N, F)."""
    features: int
    num_blocks: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        w_in, b_in = PointConvWeights(self.features, name="conv_in")(x.shape[-1])
        h = x @ w_in + b_in
        for i in range(self.num_blocks):
            # conv_in is linear: the first block's first product runs on the raw input.
            raw_input = (x, w_in) if i == 0 else None
            h = ResidualBlock(self.features, self.dtype, name=f"block_{i}")(h, mask, raw_input)
        return jnp.where(mask[..., None], h, 0.0)


class RingAggregation(nn.Module):
    """Annular convolution: neighbours -> rings -> one vector per point.

    `ring_conv` (kernel k/g, stride k/g) -> IN -> ReLU -> `ring_merge` (kernel g over
    the g rings) -> IN -> ReLU. With `from_edges` the input is a (B, N, C) feature
    whose edge features feed `ring_conv` (A1, A2 of the paper); otherwise the input is
    a (B, N, k, C_in) per-neighbour value such as the cosine angle (G).
    """
    features: int
    num_groups: int
    from_edges: bool
    dtype: Any = jnp.float32       # the angle input's ring_conv stays float32

    @nn.compact
    def __call__(self, x: jax.Array, graph: graph_lib.KnnGraph, mask: jax.Array) -> jax.Array:
        batch, num_points, num_neighbors = graph.idx.shape
        ring_size = num_neighbors // self.num_groups
        if self.from_edges:
            h = EdgeConv(self.features, ring_size=ring_size, dtype=self.dtype,
                         name="ring_conv")(x, graph.idx)
        else:
            h = PointConv(self.features, name="ring_conv")(graph_lib.group_rings(x, self.num_groups))
        ring_mask = jnp.all(graph.valid.reshape(batch, num_points, self.num_groups, ring_size), axis=-1)
        h = nn.relu(masked_instance_norm(h, ring_mask))
        h = PointConv(self.features, dtype=self.dtype, name="ring_merge")(
            h.reshape(batch, num_points, -1))
        return nn.relu(masked_instance_norm(h, mask))


class SelfLayer(nn.Module):
    """Graph self layer: the angle-annular branch and/or the max-pool (DGCNN) branch.

    The output replaces the input (no residual). Both branches share the kNN graph,
    which depends only on the coordinates.
    """
    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array, coords: jax.Array, mask: jax.Array,
                 graph: graph_lib.KnnGraph) -> tuple[jax.Array, dict]:
        """x: (B, N, D); coords: (B, N, 2); mask: (B, N). Returns ((B, N, D), aux arrays)."""
        cfg = self.config
        dtype = jnp.dtype(cfg.compute_dtype)
        dim = x.shape[-1]
        aux = {}
        out = jnp.zeros_like(x)
        if cfg.use_annular_branch:
            a1 = RingAggregation(dim, cfg.num_groups, from_edges=True, dtype=dtype,
                                 name="annular1")(x, graph, mask)
            a2 = RingAggregation(dim, cfg.num_groups, from_edges=True, dtype=dtype,
                                 name="annular2")(a1, graph, mask)
            if cfg.use_angle_embedding:
                # The reference applies the same angle encoder in both rounds, on the same graph.
                angles = graph_lib.cosine_angles(coords, graph)[..., None]
                angle_code = RingAggregation(dim, cfg.num_groups, from_edges=False, dtype=dtype,
                                             name="angle_encoder")(angles, graph, mask)
                a1, a2 = a1 + angle_code, a2 + angle_code
            h = PointConv(dim, use_bias=False, dtype=dtype, name="annular_merge")(
                jnp.concatenate([x, a1, a2], -1))
            out = out + nn.leaky_relu(masked_instance_norm(h, mask), LEAKY_SLOPE)
        if cfg.use_maxpool_branch:
            h1 = EdgeConv(dim, use_bias=False, dtype=dtype, name="edge_conv1")(x, graph.idx)
            m1 = normalized_leaky_max(h1, graph.valid)
            h2 = EdgeConv(2 * dim, use_bias=False, dtype=dtype, name="edge_conv2")(m1, graph.idx)
            m2 = normalized_leaky_max(h2, graph.valid)
            h = PointConv(dim, use_bias=False, dtype=dtype, name="maxpool_merge")(
                jnp.concatenate([x, m1, m2], -1))
            out = out + nn.leaky_relu(masked_instance_norm(h, mask), LEAKY_SLOPE)
            aux = {"x1": m1, "x2": m2}
        return jnp.where(mask[..., None], out, 0.0), aux


def split_heads(x: jax.Array, num_heads: int) -> jax.Array:
    """(B, N, C) -> (B, N, C / heads, heads): channel c goes to head c % heads (interleaved)."""
    batch, num_points, channels = x.shape
    return x.reshape(batch, num_points, channels // num_heads, num_heads)


def merge_heads(x: jax.Array) -> jax.Array:
    """Inverse of `split_heads`: (B, N, C / heads, heads) -> (B, N, C)."""
    batch, num_points, head_dim, num_heads = x.shape
    return x.reshape(batch, num_points, head_dim * num_heads)


def masked_multihead_attention(query: jax.Array, key: jax.Array, value: jax.Array,
                               key_mask: jax.Array, dtype: Any = jnp.float32) -> jax.Array:
    """Scaled dot-product attention, softmax over the valid source points.

    Args:
      query: (B, N, d, H); key, value: (B, M, d, H) (heads split by `split_heads`).
      key_mask: (B, M) bool.
      dtype: of both products' inputs; the scores and the softmax are float32.
    Returns:
      (B, N, d, H).
    """
    head_dim = query.shape[2]
    # Head-major (B, H, N, d) operands make both products plain batched matmuls
    # (contracting the interleaved layout directly is several times slower on CPU).
    to_head_major = lambda x: jnp.transpose(x, (0, 3, 1, 2))
    query = to_head_major(query) / math.sqrt(head_dim)
    scores = product("bhnd,bhmd->bhnm", query, to_head_major(key), dtype)
    # A padded source gets the lowest float (weight exactly 0 after the max shift);
    # an all-padding filler sample stays finite.
    scores = jnp.where(key_mask[:, None, None, :], scores, jnp.finfo(scores.dtype).min)
    prob = jax.nn.softmax(scores, axis=-1)
    message = product("bhnm,bhmd->bhnd", prob, to_head_major(value), dtype)
    return jnp.transpose(message, (0, 2, 3, 1))


class CrossLayer(nn.Module):
    """SuperGlue attentional propagation from `source` to `x`; returns the update (add it).

    Params: `query`, `key`, `value`, `merge` (C -> C), `mlp_hidden` (2C -> 2C),
    `mlp_out` (2C -> C), all with bias.
    """
    num_heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, x_mask: jax.Array, source: jax.Array,
                 source_mask: jax.Array) -> jax.Array:
        """x: (B, N, C), source: (B, M, C), masks (B, N) / (B, M). Returns (B, N, C)."""
        dim, dtype = x.shape[-1], self.dtype
        query = split_heads(PointConv(dim, dtype=dtype, name="query")(x), self.num_heads)
        key = split_heads(PointConv(dim, dtype=dtype, name="key")(source), self.num_heads)
        value = split_heads(PointConv(dim, dtype=dtype, name="value")(source), self.num_heads)
        message = merge_heads(masked_multihead_attention(query, key, value, source_mask, dtype))
        message = PointConv(dim, dtype=dtype, name="merge")(message)
        h = PointConv(2 * dim, dtype=dtype, name="mlp_hidden")(
            jnp.concatenate([x, message], axis=-1))
        h = nn.relu(masked_instance_norm(h, x_mask))
        update = PointConv(dim, zero_bias_init=True, dtype=dtype, name="mlp_out")(h)
        return jnp.where(x_mask[..., None], update, 0.0)


class OutlierClassifier(nn.Module):
    """Inlier logit per selected pair: PointResNet over the set of pairs, then `conv_out`.

    Its instance norms take statistics over the valid pairs of a sample. The reference
    duplicates a lone pair (m = 1 -> 2); instance norm gives the same result either way.
    The residual blocks run in `config.compute_dtype`; the logits' product is float32.
    """
    config: ModelConfig

    @nn.compact
    def __call__(self, pair_inputs: jax.Array, pair_valid: jax.Array) -> jax.Array:
        """pair_inputs: (B, S, C_in); pair_valid: (B, S). Returns logits (B, S), 0 at invalid slots."""
        cfg = self.config
        h = PointResNet(cfg.feature_dim, cfg.classifier_blocks, jnp.dtype(cfg.compute_dtype),
                        name="encoder")(pair_inputs, pair_valid)
        logits = PointConv(1, name="conv_out")(h)[..., 0]
        return jnp.where(pair_valid, logits, 0.0)
