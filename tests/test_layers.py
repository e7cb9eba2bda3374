"""Layers vs numpy brute force: masked instance norm, factorised edge convs, heads, attention."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import graph, layers


def numpy_instance_norm(x, mask, eps=1e-5):
    """Per sample and channel over the valid entries; biased variance; 0 elsewhere."""
    out = np.zeros_like(x, dtype=np.float64)
    for b in range(x.shape[0]):
        values = x[b][mask[b]].astype(np.float64)          # (n_valid, C)
        if len(values) == 0:
            continue
        mean, var = values.mean(0), values.var(0)
        out[b][mask[b]] = (values - mean) / np.sqrt(var + eps)
    return out


@pytest.mark.parametrize("shape,counts", [
    ((2, 9, 4), [9, 5]), ((3, 6, 3, 2), [6, 1, 4]), ((1, 5, 7), [5])])
def test_masked_instance_norm_vs_numpy(shape, counts):
    rng = np.random.default_rng(len(shape))
    x = rng.normal(size=shape).astype(np.float32) * 3 + 1
    mask = np.arange(shape[1])[None, :] < np.asarray(counts)[:, None]
    if len(shape) == 4:   # edge tensor: also drop some neighbour slots
        mask = mask[:, :, None] & (rng.uniform(size=shape[:3]) > 0.3)
    ours = np.asarray(layers.masked_instance_norm(jnp.asarray(x), jnp.asarray(mask)))
    np.testing.assert_allclose(ours, numpy_instance_norm(x, mask), atol=2e-5)
    # Padded entries do not reach the statistics.
    for filler in (1e6, np.inf, np.nan):
        x_changed = np.where(mask[..., None], x, filler).astype(np.float32)
        changed = np.asarray(layers.masked_instance_norm(jnp.asarray(x_changed), jnp.asarray(mask)))
        np.testing.assert_array_equal(changed, ours)


def test_masked_instance_norm_all_padding_is_finite():
    out = layers.masked_instance_norm(jnp.ones((1, 4, 3)), jnp.zeros((1, 4), bool))
    np.testing.assert_array_equal(np.asarray(out), 0.0)


def test_masked_max_vs_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 4, 3)).astype(np.float32)
    mask = rng.uniform(size=(2, 5, 4)) > 0.4
    mask[0, 0] = False
    ours = np.asarray(layers.masked_max(jnp.asarray(x), jnp.asarray(mask), axis=2))
    for b in range(2):
        for i in range(5):
            expected = x[b, i][mask[b, i]].max(0) if mask[b, i].any() else np.zeros(3)
            np.testing.assert_array_equal(ours[b, i], expected)


@pytest.mark.parametrize("ring_size,k,use_bias", [(1, 9, False), (3, 9, True), (2, 8, True), (1, 10, True)])
def test_edge_conv_equals_dense_on_edge_features(ring_size, k, use_bias):
    rng = np.random.default_rng(k + ring_size)
    x = jnp.asarray(rng.normal(size=(2, 13, 6)).astype(np.float32))
    idx = jnp.asarray(rng.integers(0, 13, (2, 13, k)).astype(np.int32))
    conv = layers.EdgeConv(5, ring_size=ring_size, use_bias=use_bias)
    params = conv.init(jax.random.PRNGKey(0), x, idx)["params"]
    ours = np.asarray(conv.apply({"params": params}, x, idx))
    chex.assert_shape(ours, (2, 13, k // ring_size, 5))
    # Reference: the (1, r) stride-r convolution over the explicit edge tensor.
    edges = np.asarray(graph.edge_features(x, idx), np.float64)
    windows = edges.reshape(2, 13, k // ring_size, ring_size * 12)
    expected = windows @ np.asarray(params["kernel"], np.float64)
    if use_bias:
        expected = expected + np.asarray(params["bias"])
    np.testing.assert_allclose(ours, expected, atol=1e-5)


@pytest.mark.parametrize("channels,heads", [(8, 4), (12, 3), (6, 1)])
def test_split_heads_is_interleaved(channels, heads):
    x = np.arange(2 * 3 * channels, dtype=np.float32).reshape(2, 3, channels)
    split = np.asarray(layers.split_heads(jnp.asarray(x), heads))
    chex.assert_shape(split, (2, 3, channels // heads, heads))
    for c in range(channels):
        np.testing.assert_array_equal(split[:, :, c // heads, c % heads], x[:, :, c])
    np.testing.assert_array_equal(np.asarray(layers.merge_heads(jnp.asarray(split))), x)


def test_masked_attention_vs_numpy():
    rng = np.random.default_rng(5)
    q = rng.normal(size=(2, 4, 3, 2)).astype(np.float32)
    kv = rng.normal(size=(2, 2, 6, 3, 2)).astype(np.float32)
    key_mask = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0]], bool)
    ours = np.asarray(layers.masked_multihead_attention(
        jnp.asarray(q), jnp.asarray(kv[0]), jnp.asarray(kv[1]), jnp.asarray(key_mask)))
    for b in range(2):
        valid = np.flatnonzero(key_mask[b])
        for h in range(2):
            scores = q[b, :, :, h] @ kv[0, b][valid][:, :, h].T / np.sqrt(3)
            prob = np.exp(scores - scores.max(1, keepdims=True))
            prob /= prob.sum(1, keepdims=True)
            np.testing.assert_allclose(ours[b, :, :, h], prob @ kv[1, b][valid][:, :, h], atol=1e-5)


def test_residual_block_vs_numpy():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2, 7, 8)).astype(np.float32)
    mask = np.arange(7)[None, :] < np.array([[7], [4]])
    block = layers.ResidualBlock(8)
    params = block.init(jax.random.PRNGKey(1), jnp.asarray(x), jnp.asarray(mask))["params"]
    ours = np.asarray(block.apply({"params": params}, jnp.asarray(x), jnp.asarray(mask)))

    def conv(name, h):
        return h @ np.asarray(params[name]["kernel"]) + np.asarray(params[name]["bias"])
    h = conv("preconv", x.astype(np.float64))
    h = numpy_instance_norm(conv("conv1", h), mask)
    h = numpy_instance_norm(conv("conv2", h), mask)
    expected = x + np.maximum(h, 0)
    np.testing.assert_allclose(ours[mask], expected[mask], atol=1e-5)


@pytest.mark.parametrize("fan_in,blocks", [(2, 1), (3, 3), (4, 2)])
def test_point_resnet_vs_numpy(fan_in, blocks):
    """conv_in then the residual blocks, each conv applied in turn with its bias, in
    float64 (the module composes conv_in, preconv and conv1 and drops the biases
    before instance norms)."""
    rng = np.random.default_rng(fan_in + 10 * blocks)
    x = rng.normal(size=(2, 9, fan_in)).astype(np.float32)
    mask = np.arange(9)[None, :] < np.array([[9], [5]])
    net = layers.PointResNet(16, blocks)
    params = net.init(jax.random.PRNGKey(2), jnp.asarray(x), jnp.asarray(mask))["params"]
    assert sorted(params) == sorted(["conv_in"] + [f"block_{i}" for i in range(blocks)])
    for i in range(blocks):
        assert {name: sorted(params[f"block_{i}"][name]) for name in params[f"block_{i}"]} == {
            name: ["bias", "kernel"] for name in ("preconv", "conv1", "conv2")}
    ours = np.asarray(net.apply({"params": params}, jnp.asarray(x), jnp.asarray(mask)))

    def conv(tree, h):
        return h @ np.asarray(tree["kernel"], np.float64) + np.asarray(tree["bias"], np.float64)
    h = conv(params["conv_in"], x.astype(np.float64))
    for i in range(blocks):
        block = params[f"block_{i}"]
        r = conv(block["preconv"], h)
        r = numpy_instance_norm(conv(block["conv1"], r), mask)
        r = numpy_instance_norm(conv(block["conv2"], r), mask)
        h = h + np.maximum(r, 0)
    np.testing.assert_allclose(ours[mask], h[mask], atol=1e-5)
    assert np.all(ours[~mask] == 0)


def test_point_conv_init_is_torch_uniform():
    conv = layers.PointConv(300)
    params = conv.init(jax.random.PRNGKey(0), jnp.ones((1, 1, 64)))["params"]
    bound = 1 / np.sqrt(64)
    for name in ("kernel", "bias"):
        values = np.asarray(params[name])
        assert values.min() >= -bound and values.max() <= bound
        assert values.max() > 0.9 * bound and values.min() < -0.9 * bound


@pytest.mark.parametrize("shape", [(2, 7, 4, 5), (1, 30, 9, 16)])
def test_normalized_leaky_max_equals_norm_then_max(shape):
    """Max first, then the (monotone) instance norm and leaky ReLU: the same float32
    numbers as normalising every edge first, with padded edges and an isolated point."""
    rng = np.random.default_rng(shape[1])
    h = jnp.asarray(rng.normal(size=shape).astype(np.float32) * 3.0 + 1.0)
    valid = rng.uniform(size=shape[:3]) < 0.7
    valid[0, 0] = False                              # a point with no valid neighbour
    valid = jnp.asarray(valid)
    expected = layers.masked_max(
        jax.nn.leaky_relu(layers.masked_instance_norm(h, valid), layers.LEAKY_SLOPE), valid, axis=2)
    ours = layers.normalized_leaky_max(h, valid)
    chex.assert_shape(ours, shape[:2] + shape[3:])
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(expected))
    assert np.all(np.asarray(ours)[0, 0] == 0)
