"""The whole network: padding invariance, input checks, finite gradients with padding.

Small widths keep compilation short; the full-size configurations are checked against
the reference in test_parity.py.
"""
import dataclasses

import chex
import jax
import numpy as np
import pytest

from a2gnn_jax.network import losses
from a2gnn_jax.network import model as model_lib

from helpers import (A2GNN_SMALL, CONFIGS, GOMATCH_SMALL, M_MAX, N_MAX, SIZES, compiled_forward,
                     make_sample, one_query_against_three, pad_batch, random_params)


def single_batch(sample):
    n2d, n3d = len(sample["pts2d"]), len(sample["pts3d"])
    return {**{k: v[None] for k, v in sample.items()},
            "mask2d": np.ones((1, n2d), bool), "mask3d": np.ones((1, n3d), bool)}


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def setup(request):
    config = CONFIGS[request.param]
    return config, random_params(config)


@pytest.fixture(scope="module")
def padded_run(setup):
    """One compiled forward + loss gradient on a padded batch (two samples and an
    all-padding filler, garbage in the padding), shared by the padding and gradient tests.

    Returns (config, params, samples, batch, outputs with intermediates, loss, pieces, grads).
    """
    config, params = setup
    rng = np.random.default_rng(0)
    samples = [make_sample(rng, *size) for size in SIZES]
    batch = gt_batch_extras(pad_batch(samples, M_MAX, N_MAX, filler=True), SIZES, rng)
    model_lib.check_batch(batch, config)
    net = model_lib.A2GNN(config)

    def loss_fn(p):
        outputs = net.apply({"params": p}, batch, return_intermediates=True)
        loss, pieces = losses.total_loss(outputs, batch, 0.01, config.loss_log_eps)
        return loss, (pieces, outputs)
    (loss, (pieces, outputs)), grads = jax.device_get(
        jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params))
    return config, params, samples, outputs, loss, pieces, grads


def dustbin_block(matrix, n3d, n2d):
    """The (n3d + 1, n2d + 1) block of a padded (N+1, M+1) matrix (dustbins last)."""
    rows = list(range(n3d)) + [matrix.shape[0] - 1]
    cols = list(range(n2d)) + [matrix.shape[1] - 1]
    return matrix[np.ix_(rows, cols)]


def test_padding_invariance(padded_run):
    config, params, samples, padded, *_ = padded_run
    net = model_lib.A2GNN(config)
    chex.assert_shape(padded["scores"], (len(SIZES) + 1, N_MAX + 1, M_MAX + 1))
    chex.assert_shape([padded["pair_i3d"], padded["pair_valid"], padded["pair_probs"]],
                      (len(SIZES) + 1, N_MAX + M_MAX))
    for key in ("scores", "log_scores", "match_probs", "desc2d", "desc3d", "pair_logits"):
        assert np.all(np.isfinite(padded[key])), key       # the filler sample included

    run_alone = jax.jit(lambda p, s: net.apply({"params": p}, s, return_intermediates=True))
    for b, sample in enumerate(samples):
        n2d, n3d = SIZES[b]
        alone = jax.device_get(run_alone(params, single_batch(sample)))
        for key, n in (("desc2d", n2d), ("desc3d", n3d), ("desc2d_enc", n2d), ("desc3d_att1", n3d)):
            np.testing.assert_allclose(padded[key][b, :n], alone[key][0], atol=1e-5, err_msg=key)
        for side, n in (("2d", n2d), ("3d", n3d)):
            np.testing.assert_array_equal(padded[f"knn_idx{side}"][b, :n], alone[f"knn_idx{side}"][0])
            np.testing.assert_array_equal(padded[f"knn_idx{side}"][b, n:], -1)
        scores = padded["scores"][b]
        np.testing.assert_allclose(dustbin_block(scores, n3d, n2d), alone["scores"][0], atol=1e-5)
        np.testing.assert_allclose(dustbin_block(padded["log_scores"][b], n3d, n2d),
                                   alone["log_scores"][0], atol=1e-4)
        outside = np.ones(scores.shape, bool)
        outside[np.ix_(list(range(n3d)) + [N_MAX], list(range(n2d)) + [M_MAX])] = False
        np.testing.assert_array_equal(scores[outside], 0.0)       # padded cells exactly 0
        np.testing.assert_array_equal(dustbin_block(padded["mutual_mask"][b], n3d, n2d),
                                      alone["mutual_mask"][0])
        np.testing.assert_allclose(dustbin_block(padded["match_probs"][b], n3d, n2d),
                                   alone["match_probs"][0], atol=1e-5)
        # Every cell outside the valid block is -1 in match_probs.
        assert np.sum(padded["match_probs"][b] != -1) == np.sum(alone["match_probs"][0] != -1)


def gt_batch_extras(batch, sizes, rng):
    """Ground truth for the loss: the first half of each side matched i <-> i."""
    count, m_max = batch["pts2d"].shape[:2]
    n_max = batch["pts3d"].shape[1]
    matches = np.zeros((count, n_max + 1, m_max + 1), bool)
    for b, (n2d, n3d) in enumerate(sizes):
        pairs = min(n2d, n3d) // 2
        matches[b, np.arange(pairs), np.arange(pairs)] = True
        matches[b, np.arange(pairs, n3d), m_max] = True
        matches[b, n_max, np.arange(pairs, n2d)] = True
    world = np.concatenate([batch["pts3d"], np.full((count, n_max, 1), 1.0, np.float32)], -1)
    world[:, :, :2] += rng.normal(size=(count, n_max, 2)).astype(np.float32) * 0.003
    return {**batch, "matches_bin": matches, "pts3d_world": world,
            "R": np.tile(np.eye(3, dtype=np.float32), (count, 1, 1)),
            "t": np.zeros((count, 3), np.float32)}


def test_gradients_finite_with_padding(padded_run):
    *_, loss, pieces, grads = padded_run
    assert np.isfinite(loss) and loss > 0
    np.testing.assert_array_equal(np.asarray(pieces["finite"]), [True, True, False])
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    bad = [jax.tree_util.keystr(path) for path, g in leaves if not np.all(np.isfinite(g))]
    assert not bad, bad
    assert any(np.any(g != 0) for _, g in leaves)


def assert_same_outputs(got: dict, expected: dict) -> None:
    assert got.keys() == expected.keys()
    for key in expected:
        chex.assert_shape(got[key], expected[key].shape)
        np.testing.assert_allclose(got[key], expected[key], atol=1e-5, rtol=1e-5, err_msg=key)
    for key in ("mutual_mask", "pair_valid", "pair_i3d", "pair_i2d"):
        np.testing.assert_array_equal(got[key], expected[key], err_msg=key)


def test_shared_query_layout_equals_repeated_query(setup):
    """The 2D keys with batch 1 give the outputs of the plain batch that repeats the query."""
    config, params = setup
    repeated, shared = one_query_against_three(5, 14)
    model_lib.check_batch(shared, config)
    run = compiled_forward(config)
    plain, sharing = jax.device_get((run(params, repeated), run(params, shared)))
    assert_same_outputs(sharing, plain)


@pytest.mark.parametrize("samples_per_step", [1, 2, 4])
def test_match_shared_query_in_steps_equals_repeated_query(setup, samples_per_step):
    """The query's part once, the database images `samples_per_step` at a time
    (`lax.map`): the plain batch's outputs that repeat the query, filler included."""
    config, params = setup
    repeated, shared = one_query_against_three(6, 13)
    net = model_lib.A2GNN(config)
    plain = jax.device_get(compiled_forward(config)(params, repeated))
    stepped = jax.device_get(jax.jit(
        lambda p, b: model_lib.match_shared_query(net, {"params": p}, b, samples_per_step)
    )(params, shared))
    assert_same_outputs(stepped, plain)


def test_match_shared_query_skips_the_fillers_it_is_told_of(setup):
    """`sample_valid`: the real samples' outputs of the plain batch, zeros for the
    filler (its step not run)."""
    config, params = setup
    repeated, shared = one_query_against_three(6, 13)
    valid = np.asarray(repeated["sample_valid"], bool)
    assert valid.tolist() == [True, True, True, False]
    net = model_lib.A2GNN(config)
    plain = jax.device_get(compiled_forward(config)(params, repeated))
    skipped = jax.device_get(jax.jit(
        lambda p, b, v: model_lib.match_shared_query(net, {"params": p}, b, 1, sample_valid=v)
    )(params, shared, valid))
    assert_same_outputs({key: value[:3] for key, value in skipped.items()},
                        {key: value[:3] for key, value in plain.items()})
    for key, value in skipped.items():
        assert not np.any(value[3]), key


@pytest.mark.parametrize("with_state", [False, True])
def test_match_each_sample_is_each_sample_alone_and_skips_fillers(setup, with_state):
    """Independent samples one at a time: each real sample's outputs are `module.apply`
    on it alone (batch 1), with and without the database state; the filler's zeros."""
    config, params = setup
    rng = np.random.default_rng(11)
    batch = pad_batch([make_sample(rng, 12, 15), make_sample(rng, 16, 11),
                       make_sample(rng, 10, 13)], M_MAX, N_MAX, filler=True)
    valid = np.asarray(batch["sample_valid"], bool)
    assert valid.tolist() == [True, True, True, False]
    net = model_lib.A2GNN(config)
    state = (jax.jit(lambda p, b: net.apply({"params": p}, b, method="encode_database"))(
        params, database_keys(batch)) if with_state else None)
    each = jax.device_get(jax.jit(
        lambda p, b, s, v: model_lib.match_each_sample(net, {"params": p}, b, s, v)
    )(params, batch, state, valid))
    alone = compiled_forward(config)
    for b in range(3):
        expected = jax.device_get(alone(params, {key: value[b:b + 1]
                                                 for key, value in batch.items()}))
        assert_same_outputs({key: value[b:b + 1] for key, value in each.items()}, expected)
    for key, value in each.items():
        assert not np.any(value[3]), key
    routed = jax.device_get(jax.jit(lambda p, b, s: model_lib.apply_matcher(
        net, {"params": p}, b, s))(params, batch, state))    # the evaluation's path
    for key in each:
        np.testing.assert_array_equal(routed[key], each[key], err_msg=key)


def database_keys(batch: dict) -> dict:
    return {key: batch[key] for key in ("pts3d", "color3d", "mask3d")}


def test_database_state_equals_full_forward(setup):
    """`encode_database` once, then the forward from its state: the plain forward's
    outputs, per-sample queries (plain batch) and the shared-query layout in steps alike,
    the all-padding filler included."""
    config, params = setup
    repeated, shared = one_query_against_three(8, 12)
    net = model_lib.A2GNN(config)
    state = jax.jit(lambda p, b: net.apply({"params": p}, b, method="encode_database"))(
        params, database_keys(repeated))
    chex.assert_shape(state["desc3d"], (4, N_MAX, config.feature_dim))
    chex.assert_shape([state["knn_idx"], state["knn_valid"]], (4, N_MAX, config.num_neighbors))
    plain = jax.device_get(compiled_forward(config)(params, repeated))
    cached = jax.device_get(jax.jit(
        lambda p, b, s: net.apply({"params": p}, b, database_state=s))(params, repeated, state))
    assert_same_outputs(cached, plain)
    stepped = jax.device_get(jax.jit(
        lambda p, b, s: model_lib.match_shared_query(net, {"params": p}, b, 2, database_state=s)
    )(params, shared, state))
    assert_same_outputs(stepped, plain)


def test_match_shared_query_refuses_bad_steps(setup):
    config, params = setup
    rng = np.random.default_rng(7)
    batch = pad_batch([make_sample(rng, 12, 12)] * 3, M_MAX, N_MAX)
    shared = {**batch, **{key: batch[key][:1] for key in ("pts2d", "color2d", "mask2d")}}
    net = model_lib.A2GNN(config)
    with pytest.raises(ValueError, match="samples_per_step=2 must"):
        model_lib.match_shared_query(net, {"params": params}, shared, 2)
    with pytest.raises(ValueError, match="pts2d must have batch 1"):
        model_lib.match_shared_query(net, {"params": params}, batch, 1)


def test_check_batch_refuses_other_2d_batch_sizes():
    batch = pad_batch([make_sample(np.random.default_rng(0), 12, 12)] * 3, M_MAX, N_MAX)
    batch = {**batch, **{key: batch[key][:2] for key in ("pts2d", "color2d", "mask2d")}}
    with pytest.raises(ValueError, match="pts3d has 3 samples but pts2d 2"):
        model_lib.check_batch(batch, A2GNN_SMALL)


@pytest.mark.parametrize("config_name", sorted(CONFIGS))
def test_check_batch_names_sample_and_side(config_name):
    config = CONFIGS[config_name]
    rng = np.random.default_rng(2)
    batch = pad_batch([make_sample(rng, 12, 15), make_sample(rng, 14, 9)], 16, 16)
    with pytest.raises(ValueError, match=r"sample 1: 3d side has 9 valid points"):
        model_lib.check_batch(batch, config)
    batch["sample_valid"][1] = False     # a filler sample may be short
    model_lib.check_batch(batch, config)


def test_check_batch_rejects_bad_masks_and_keys():
    rng = np.random.default_rng(3)
    batch = pad_batch([make_sample(rng, 12, 12)], 14, 14)
    batch["mask2d"][0, [0, 13]] = batch["mask2d"][0, [13, 0]]
    with pytest.raises(ValueError, match="sample 0: mask2d must hold its valid entries first"):
        model_lib.check_batch(batch, A2GNN_SMALL)
    batch = pad_batch([make_sample(rng, 12, 12)], 14, 14)
    del batch["color3d"]
    with pytest.raises(ValueError, match=r"missing key\(s\) \['color3d'\]"):
        model_lib.check_batch(batch, A2GNN_SMALL)
    model_lib.check_batch(batch, GOMATCH_SMALL)          # GoMatch uses no colour


def test_ablation_switches_change_parameters():
    no_angle = dataclasses.replace(A2GNN_SMALL, use_angle_embedding=False)
    shapes = jax.eval_shape(lambda: model_lib.A2GNN(no_angle).init(
        jax.random.PRNGKey(0), model_lib.dummy_batch(no_angle))["params"])
    assert "angle_encoder" not in shapes["layer_0"] and "annular1" in shapes["layer_0"]
    gomatch = jax.eval_shape(lambda: model_lib.A2GNN(GOMATCH_SMALL).init(
        jax.random.PRNGKey(0), model_lib.dummy_batch(GOMATCH_SMALL))["params"])
    assert "color_encoder" not in gomatch
    assert set(gomatch["layer_0"]) == {"edge_conv1", "edge_conv2", "maxpool_merge"}
    assert gomatch["classifier"]["encoder"]["conv_in"]["kernel"].shape == (32, 16)
