"""experiments/validation_probe.py: each colour change against its closed form on padded
batches (padding untouched), the weight perturbation's size and seed, bad arguments."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from a2gnn_jax.data.augment import ColorJitter
from conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location("validation_probe",
                                               REPO_ROOT / "experiments" / "validation_probe.py")
validation_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(validation_probe)


def _batch(sizes2d, sizes3d, width=40, seed=0):
    """A padded batch of colours in [-0.6, 0.6] (valid points first, padding zero)."""
    rng = np.random.default_rng(seed)
    batch = {"color2d": np.zeros((len(sizes2d), width, 3), np.float32),
             "color3d": np.zeros((len(sizes3d), width, 3), np.float32),
             "mask2d": np.zeros((len(sizes2d), width), bool),
             "mask3d": np.zeros((len(sizes3d), width), bool)}
    for b, (m, n) in enumerate(zip(sizes2d, sizes3d)):
        batch["color2d"][b, :m] = rng.uniform(-0.6, 0.2, (m, 3))
        batch["color3d"][b, :n] = rng.uniform(-0.2, 0.6, (n, 3))
        batch["mask2d"][b, :m] = True
        batch["mask3d"][b, :n] = True
    return batch


@pytest.mark.parametrize("sizes2d,sizes3d", [([40], [40]), ([7, 33], [25, 12])])
@pytest.mark.parametrize("change", ["mean", "mean-std"])
def test_mean_changes_match_the_3d_side(sizes2d, sizes3d, change):
    batch = _batch(sizes2d, sizes3d)
    out = validation_probe.change_colours(batch, (change, 0.0), np.random.default_rng(0))
    for b, (m, n) in enumerate(zip(sizes2d, sizes3d)):
        query, points = out["color2d"][b, :m], batch["color3d"][b, :n]
        np.testing.assert_allclose(query.mean(axis=0), points.mean(axis=0), atol=1e-5)
        if change == "mean-std":
            np.testing.assert_allclose(query.std(axis=0), points.std(axis=0), rtol=1e-4)
        else:   # a shift: the spread is the query's own
            np.testing.assert_allclose(query.std(axis=0), batch["color2d"][b, :m].std(axis=0),
                                       rtol=1e-4)
        assert not out["color2d"][b, m:].any() and not out["color3d"][b, n:].any()
        np.testing.assert_array_equal(out["color3d"][b], batch["color3d"][b])


def test_zero_and_as_is():
    batch = _batch([30, 5], [10, 40])
    zero = validation_probe.change_colours(batch, ("zero", 0.0), np.random.default_rng(0))
    assert not zero["color2d"].any() and not zero["color3d"].any()
    same = validation_probe.change_colours(batch, ("as-is", 0.0), np.random.default_rng(0))
    for key in ("color2d", "color3d", "mask2d", "mask3d"):
        np.testing.assert_array_equal(same[key], batch[key])


def test_noise_has_the_asked_std_in_unit_colours():
    batch = _batch([4000], [10], width=4000)
    batch["color2d"][0] = 0.0                       # away from the clip at +-1
    out = validation_probe.change_colours(batch, ("noise", 0.05), np.random.default_rng(3))
    # 0.05 in [0, 1] units is 0.1 in the [-1, 1] units the batch holds.
    assert abs(out["color2d"][0].std() - 0.1) < 0.005
    np.testing.assert_array_equal(out["color3d"], batch["color3d"])


def test_jitter_changes_valid_keypoints_only_and_follows_the_seed():
    batch = _batch([12, 30], [5, 5])
    jitter = ColorJitter(probability=0.0, brightness=0.3, channel_gain=0.05)
    first = validation_probe.change_colours(batch, ("jitter", 0.0), np.random.default_rng(1),
                                            jitter)
    again = validation_probe.change_colours(batch, ("jitter", 0.0), np.random.default_rng(1),
                                            jitter)
    np.testing.assert_array_equal(first["color2d"], again["color2d"])
    # probability 0 in the config: the probe applies the jitter to every query anyway.
    assert not np.allclose(first["color2d"][0, :12], batch["color2d"][0, :12])
    assert not first["color2d"][0, 12:].any()
    with pytest.raises(ValueError, match="needs the ColorJitter"):
        validation_probe.change_colours(batch, ("jitter", 0.0), np.random.default_rng(1))


@pytest.mark.parametrize("scale", [0.02, 0.08])
def test_perturbation_size_and_seed(scale):
    rng = np.random.default_rng(0)
    params = {"a": {"kernel": rng.normal(size=(64, 64)).astype(np.float32)},
              "b": rng.normal(size=(500,)).astype(np.float32)}
    moved = validation_probe.perturb_weights(params, scale, seed=5)
    for before, after in ((params["a"]["kernel"], moved["a"]["kernel"]), (params["b"], moved["b"])):
        assert after.dtype == before.dtype
        ratio = after / before
        assert abs(ratio.std() - scale) < 0.15 * scale and abs(ratio.mean() - 1) < 0.2 * scale
    again = validation_probe.perturb_weights(params, scale, seed=5)
    np.testing.assert_array_equal(moved["b"], again["b"])
    other = validation_probe.perturb_weights(params, scale, seed=6)
    assert not np.array_equal(moved["b"], other["b"])


@pytest.mark.parametrize("text", ["noise", "noise:0", "noise:-1", "noise:x", "blue", "mean:2"])
def test_bad_colour_changes_are_refused(text):
    with pytest.raises(ValueError, match="--colours"):
        validation_probe.parse_colour_change(text)


def test_colour_change_parsing():
    assert validation_probe.parse_colour_change("noise:0.03") == ("noise", 0.03)
    assert validation_probe.parse_colour_change("mean-std") == ("mean-std", 0.0)
