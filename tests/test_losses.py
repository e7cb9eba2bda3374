"""Losses: against the reference fixtures' loss values and numpy brute forces
written here; padding, skipped samples and gradients.

Compilation dominates the run time, so the tests call module-level jitted
wrappers on a few shared padded shapes; padding the smaller cases also
exercises the masks.
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from a2gnn_jax.network import losses, matching, sinkhorn
from conftest import require_shared
from helpers import pad_dustbin_matrix

matching_nll = jax.jit(losses.matching_nll)
classifier_labels = jax.jit(losses.classifier_labels)
balanced_bce = jax.jit(losses.balanced_bce, static_argnames=("from_logits",))
classifier_stats = jax.jit(losses.classifier_stats)
total_loss = jax.jit(losses.total_loss)
run_sinkhorn = jax.jit(sinkhorn.sinkhorn, static_argnames=("iters", "eps"))
mutual_assignment = jax.jit(matching.mutual_assignment, static_argnames=("fallback_max",))

# Cases are named "<2D points>x<3D points>". The default ones are padded to the
# largest (257 3D x 300 2D points, which therefore runs unpadded) and their pairs
# to that size's N + M slots; the 1024x1024 case shows nothing the 300x257 one
# does not, at many times the cost.
FIXTURE_N3D, FIXTURE_N2D = 257, 300
CASES = ([("parity", c, 1e-6) for c in ["10x12", "37x45", "128x128", "300x257"]]
         + [pytest.param("parity", "1024x1024", 1e-6, marks=pytest.mark.slow)]
         + [("parity_gomatch", c, 0.0) for c in ["10x12", "37x45", "128x128", "300x257"]])


def load_case(fixture, case):
    return np.load(require_shared(fixture) / f"case_{case}.npz")


def rel(actual, expected):
    return abs(float(actual) - float(expected)) / max(abs(float(expected)), 1e-12)


def pad_rows(array, n_max, fill=0):
    out = np.full((n_max,) + array.shape[1:], fill, array.dtype)
    out[:len(array)] = array
    return out


def fixture_pairs(data, n3d_max, n2d_max):
    """The fixture's classifier pairs in n3d_max + n2d_max slots, their GT labels
    from points padded to n3d_max / n2d_max rows, and the slots' validity."""
    n_pairs, slots = len(data["cls_i3d"]), n3d_max + n2d_max
    valid = np.arange(slots)[None] < n_pairs
    i3d = pad_rows(data["cls_i3d"].astype(np.int32), slots)[None]
    i2d = pad_rows(data["cls_i2d"].astype(np.int32), slots)[None]
    labels = classifier_labels(
        jnp.asarray(pad_rows(data["pts2d_bvs"], n2d_max))[None],
        jnp.asarray(pad_rows(data["pts3d_world"], n3d_max))[None],
        jnp.asarray(data["R"])[None], jnp.asarray(data["t"])[None],
        jnp.asarray(i3d), jnp.asarray(i2d), 0.01)
    return labels, jnp.asarray(valid)


@pytest.mark.parametrize("fixture,case,log_eps", CASES)
def test_losses_reproduce_fixture(fixture, case, log_eps):
    data = load_case(fixture, case)
    n3d, n2d = data["ot_scores"].shape[0] - 1, data["ot_scores"].shape[1] - 1
    n3d_max, n2d_max = max(n3d, FIXTURE_N3D), max(n2d, FIXTURE_N2D)
    with np.errstate(divide="ignore"):
        log_scores = pad_dustbin_matrix(np.log(data["ot_scores"]), n3d_max, n2d_max,
                                        sinkhorn.LOG_ZERO)[None]
    matches_bin = jnp.asarray(pad_dustbin_matrix(data["matches_bin"], n3d_max, n2d_max,
                                                 False))[None]
    loss_log = matching_nll(jnp.asarray(log_scores), matches_bin, log_eps)
    chex.assert_shape(loss_log, (1,))
    assert rel(loss_log[0], data["loss_log"]) <= 1e-4

    # The same from our own Sinkhorn's log plan (no exp/log round trip).
    cost = pad_dustbin_matrix(data["ot_cost"], n3d_max, n2d_max, 7.0)[None]
    mask3d = jnp.asarray(np.arange(n3d_max)[None] < n3d)
    mask2d = jnp.asarray(np.arange(n2d_max)[None] < n2d)
    plan = run_sinkhorn(jnp.asarray(cost), mask3d, mask2d,
                        iters=int(data["sinkhorn_iters"]), eps=0.1)
    assert rel(matching_nll(plan.log_scores, matches_bin, log_eps)[0],
               data["loss_log"]) <= 1e-4

    labels, valid = fixture_pairs(data, n3d_max, n2d_max)
    slots = n3d_max + n2d_max
    # Padded slots hold extreme predictions: only pair_valid keeps them out.
    probs = jnp.asarray(pad_rows(data["cls_probs"], slots, fill=1.0))[None]
    logits = jnp.asarray(pad_rows(data["cls_logits"], slots, fill=30.0))[None]
    from_probs = balanced_bce(probs, labels, valid, from_logits=False)
    from_logits = balanced_bce(logits, labels, valid, from_logits=True)
    assert rel(from_probs[0], data["loss_cls"]) <= 1e-4
    assert rel(from_logits[0], data["loss_cls"]) <= 1e-4
    stats = classifier_stats(probs, labels, valid)
    assert rel(stats["precision"][0], data["cls_prec"]) <= 1e-4
    assert rel(stats["recall"][0], data["cls_recall"]) <= 1e-4


@pytest.mark.parametrize("log_eps", [0.0, 1e-6, 0.5])
def test_matching_nll_adds_log_eps_after_the_log(log_eps):
    log_scores = jnp.asarray(np.log([[[0.25, 0.1], [0.5, 0.2]]]), jnp.float32)
    matches_bin = jnp.asarray([[[True, False], [True, False]]])
    expected = (np.log(4.0) + np.log(2.0)) / 2 + log_eps
    assert rel(matching_nll(log_scores, matches_bin, log_eps)[0], expected) <= 1e-6


def numpy_balanced_bce(probs, labels, valid):
    out = []
    for p, y, m in zip(probs.astype(np.float64), labels, valid):
        p, y = p[m], y[m].astype(np.float64)
        if y.sum() == 0:
            out.append(0.0)
            continue
        weight = np.where(y == 1, (1 - y).sum() / y.sum(), 1.0)
        with np.errstate(divide="ignore"):
            bce = -(y * np.maximum(np.log(p), -100) + (1 - y) * np.maximum(np.log(1 - p), -100))
        out.append(float(np.mean(weight * bce)))
    return np.array(out)


# One shared (batch, slots) shape: smaller cases sit in its top-left corner, the
# rest are not pairs (and hold extreme predictions that must not count).
BCE_BATCH, BCE_SLOTS = 5, 40


@pytest.mark.parametrize("batch,slots", [(3, 8), (5, 40)])
def test_balanced_bce_matches_numpy(batch, slots):
    rng = np.random.default_rng(batch * slots)
    logits = rng.normal(scale=4.0, size=(batch, slots)).astype(np.float32)
    probs = 1.0 / (1.0 + np.exp(-logits))
    labels = rng.uniform(size=(batch, slots)) < 0.3
    valid = rng.uniform(size=(batch, slots)) < 0.8
    labels[0] = False                      # no positive: exactly 0
    labels[1], valid[1] = True, True       # no negative: positives weigh 0
    expected = numpy_balanced_bce(probs, labels, valid)

    def embed(array, fill):
        out = np.full((BCE_BATCH, BCE_SLOTS), fill, array.dtype)
        out[:batch, :slots] = array
        return jnp.asarray(out)

    args = (embed(labels, True), embed(valid, False))
    from_probs = np.asarray(balanced_bce(embed(probs, 0.0), *args, from_logits=False))
    from_logits = np.asarray(balanced_bce(embed(logits, -30.0), *args, from_logits=True))
    np.testing.assert_allclose(from_probs[:batch], expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(from_logits[:batch], expected, rtol=1e-4, atol=1e-6)
    assert float(from_probs[0]) == 0.0
    assert np.all(from_probs[batch:] == 0.0) and np.all(from_logits[batch:] == 0.0)


def test_balanced_bce_saturated_probabilities_use_the_torch_floor():
    probs = jnp.asarray([[0.0, 1.0, 1.0, 0.5]])
    labels = jnp.asarray([[True, False, True, False]])
    valid = jnp.asarray([[True, True, True, False]])
    # Positives 0 and 2 weigh n_neg / n_pos = 1/2: -log 0 -> 100 (floor), -log 1 = 0;
    # negative 1: -log(1 - 1) -> 100; slot 3 is not a pair.
    expected = (0.5 * 100.0 + 100.0 + 0.5 * 0.0) / 3
    assert rel(balanced_bce(probs, labels, valid, from_logits=False)[0], expected) <= 1e-6
    grad = jax.jit(jax.grad(
        lambda p: losses.balanced_bce(p, labels, valid, from_logits=False)[0]))(probs)
    assert np.all(np.isfinite(grad))


def test_classifier_labels_and_stats_match_numpy():
    rng = np.random.default_rng(11)
    batch, n3d, n2d, slots = 2, 9, 7, 12
    pts3d = rng.normal(size=(batch, n3d, 3)) + np.array([0.0, 0.0, 6.0])
    angle = rng.uniform(-0.3, 0.3, size=batch)
    R = np.stack([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
                  for a in angle])
    t = rng.normal(scale=0.2, size=(batch, 3))
    i3d = rng.integers(0, n3d, size=(batch, slots))
    i2d = rng.integers(0, n2d, size=(batch, slots))
    pts2d = rng.normal(scale=0.3, size=(batch, n2d, 2))
    for b in range(batch):                 # half of the pairs exact up to small noise
        for s in range(0, slots, 2):
            cam = R[b] @ pts3d[b, i3d[b, s]] + t[b]
            pts2d[b, i2d[b, s]] = cam[:2] / cam[2] + rng.normal(scale=1e-3, size=2)
    expected = np.zeros((batch, slots), bool)
    for b in range(batch):
        for s in range(slots):
            cam = R[b] @ pts3d[b, i3d[b, s]] + t[b]
            expected[b, s] = np.linalg.norm(pts2d[b, i2d[b, s]] - cam[:2] / cam[2]) < 0.01
    as32 = lambda x: jnp.asarray(x, jnp.float32)
    labels = classifier_labels(as32(pts2d), as32(pts3d), as32(R), as32(t),
                               jnp.asarray(i3d, jnp.int32), jnp.asarray(i2d, jnp.int32),
                               0.01)
    chex.assert_shape(labels, (batch, slots))
    np.testing.assert_array_equal(np.asarray(labels), expected)
    assert 0 < expected.sum() < expected.size

    probs = rng.uniform(size=(batch, slots)).astype(np.float32)
    valid = rng.uniform(size=(batch, slots)) < 0.8
    stats = jax.device_get(classifier_stats(jnp.asarray(probs), labels,
                                             jnp.asarray(valid)))
    for b in range(batch):
        predicted, actual = (probs[b] > 0.5) & valid[b], expected[b] & valid[b]
        tp = np.sum(predicted & actual)
        assert rel(stats["recall"][b], tp / actual.sum() if actual.sum() else 0.0) <= 1e-6
        assert rel(stats["precision"][b], tp / predicted.sum() if predicted.sum() else 0.0) <= 1e-6


@functools.lru_cache(maxsize=None)
def _padded_fixture_batch(fixture, cases, fallback_max):
    """Model outputs and batch built from fixture samples, padded, plus a filler."""
    datas = [load_case(fixture, c) for c in cases]
    n3d_max = max(len(d["pts3d_bvs"]) for d in datas) + 2
    n2d_max = max(len(d["pts2d_bvs"]) for d in datas) + 3
    filler = dict(ot_scores=np.full((1, 1), 1.0, np.float32), matches_bin=np.zeros((1, 1), bool),
                  pts2d_bvs=np.zeros((0, 2), np.float32), pts3d_world=np.zeros((0, 3), np.float32),
                  R=np.eye(3, dtype=np.float32), t=np.zeros(3, np.float32))
    samples = datas + [filler]
    ot_scores = np.stack([pad_dustbin_matrix(d["ot_scores"], n3d_max, n2d_max, 0.0)
                          for d in samples])
    sizes3d = [len(d["pts3d_world"]) for d in samples]
    sizes2d = [len(d["pts2d_bvs"]) for d in samples]
    mask3d = np.arange(n3d_max)[None] < np.asarray(sizes3d)[:, None]
    mask2d = np.arange(n2d_max)[None] < np.asarray(sizes2d)[:, None]
    ones = np.ones((len(samples), 1), bool)
    cells = (np.concatenate([mask3d, ones], 1)[:, :, None]
             & np.concatenate([mask2d, ones], 1)[:, None, :])
    with np.errstate(divide="ignore"):
        log_scores = np.where(cells, np.log(ot_scores), sinkhorn.LOG_ZERO).astype(np.float32)
    assignment = jax.device_get(mutual_assignment(
        jnp.asarray(ot_scores), jnp.asarray(mask3d), jnp.asarray(mask2d),
        fallback_max=fallback_max))
    logits = np.zeros(assignment.pair_valid.shape, np.float32)
    for b, data in enumerate(datas):
        logit_of = dict(zip(zip(data["cls_i3d"].tolist(), data["cls_i2d"].tolist()),
                            data["cls_logits"].tolist()))
        for s in np.flatnonzero(assignment.pair_valid[b]):
            logits[b, s] = logit_of[(int(assignment.pair_i3d[b, s]),
                                     int(assignment.pair_i2d[b, s]))]
    outputs = dict(log_scores=log_scores, scores=ot_scores,
                   pair_i3d=assignment.pair_i3d, pair_i2d=assignment.pair_i2d,
                   pair_valid=assignment.pair_valid, pair_logits=logits,
                   pair_probs=1.0 / (1.0 + np.exp(-logits)))
    batch = dict(
        pts2d=np.stack([pad_rows(d["pts2d_bvs"], n2d_max) for d in samples]),
        pts3d_world=np.stack([pad_rows(d["pts3d_world"], n3d_max) for d in samples]),
        R=np.stack([d["R"] for d in samples]),
        t=np.stack([d["t"] for d in samples]),
        matches_bin=np.stack([pad_dustbin_matrix(d["matches_bin"], n3d_max, n2d_max, False)
                              for d in samples]),
        sample_valid=np.asarray([True] * len(datas) + [False]),
        mask3d=mask3d, mask2d=mask2d)
    return datas, outputs, batch


def padded_fixture_batch(fixture="parity", cases=("10x12", "37x45"), fallback_max=12):
    """Fresh dicts of device arrays (tests may change them) over the cached build."""
    datas, outputs, batch = _padded_fixture_batch(fixture, cases, fallback_max)
    return (datas, {k: jnp.asarray(v) for k, v in outputs.items()},
            {k: jnp.asarray(v) for k, v in batch.items()})


@pytest.mark.parametrize("fixture,cases,fallback_max,log_eps", [
    ("parity", ("10x12", "37x45"), 12, 1e-6),
    ("parity_gomatch", ("10x12", "37x45"), 4, 0.0),
])
def test_total_loss_on_padded_fixture_batch(fixture, cases, fallback_max, log_eps):
    datas, outputs, batch = padded_fixture_batch(fixture, cases, fallback_max)
    mean, pieces = jax.device_get(total_loss(outputs, batch, 0.01, log_eps))
    chex.assert_shape(mean, ())
    chex.assert_shape([pieces["loss"], pieces["loss_log"], pieces["loss_cls"],
                       pieces["finite"]], (3,))
    np.testing.assert_array_equal(pieces["finite"], [True, True, False])
    for b, data in enumerate(datas):
        assert rel(pieces["loss"][b], data["loss"]) <= 1e-4
        assert rel(pieces["loss_log"][b], data["loss_log"]) <= 1e-4
        assert rel(pieces["loss_cls"][b], data["loss_cls"]) <= 1e-4
        assert rel(pieces["cls_precision"][b], data["cls_prec"]) <= 1e-4
        assert rel(pieces["cls_recall"][b], data["cls_recall"]) <= 1e-4
        assert rel(pieces["matched_reproj_err"][b], data["matched_reproj_err"]) <= 1e-4
    assert rel(mean, np.mean([d["loss"] for d in datas])) <= 1e-4


def test_total_loss_skips_a_non_finite_sample():
    datas, outputs, batch = padded_fixture_batch()
    i, j = np.argwhere(np.asarray(batch["matches_bin"])[1])[0]
    log_scores = np.array(outputs["log_scores"])
    log_scores[1, i, j] = np.nan
    outputs["log_scores"] = jnp.asarray(log_scores)
    mean, pieces = total_loss(outputs, batch, 0.01, 1e-6)
    np.testing.assert_array_equal(pieces["finite"], [True, False, False])
    assert rel(mean, datas[0]["loss"]) <= 1e-4


def test_total_loss_names_a_missing_key():
    _, outputs, batch = padded_fixture_batch()
    del batch["sample_valid"]
    with pytest.raises(KeyError, match="sample_valid"):
        losses.total_loss(outputs, batch, 0.01, 1e-6)


def test_loss_gradients_are_finite_with_padding():
    """Gradient of the batch loss w.r.t. the cost (through Sinkhorn) and the logits."""
    datas, outputs, batch = padded_fixture_batch()
    rng = np.random.default_rng(5)
    mask3d, mask2d = batch["mask3d"], batch["mask2d"]
    cells = np.asarray(jax.jit(sinkhorn.cell_mask)(mask3d, mask2d))
    cost = np.where(cells, rng.uniform(0, 2, cells.shape), 1e3).astype(np.float32)
    cost[:, -1, :] = 1.0
    cost[:, :, -1] = 1.0

    def objective(cost, logits):
        plan = sinkhorn.sinkhorn(cost, mask3d, mask2d, iters=20, eps=0.1)
        model = dict(outputs, log_scores=plan.log_scores, scores=plan.scores,
                     pair_logits=logits, pair_probs=jax.nn.sigmoid(logits))
        return losses.total_loss(model, batch, 0.01, 1e-6)[0]

    grad_cost, grad_logits = jax.device_get(jax.jit(jax.grad(objective, argnums=(0, 1)))(
        jnp.asarray(cost), outputs["pair_logits"]))
    assert np.all(np.isfinite(grad_cost)) and np.all(np.isfinite(grad_logits))
    assert np.all(grad_cost[~cells] == 0.0)
    assert np.all(grad_logits[~np.asarray(outputs["pair_valid"])] == 0.0)
    assert np.any(grad_cost != 0.0) and np.any(grad_logits != 0.0)
