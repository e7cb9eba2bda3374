"""augment: each part of the colour change against its closed form (one part switched on
at a time), the output range, determinism, the wrapper leaving the geometry as built,
and the config's validation and wiring (training only)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from a2gnn_jax.config import ConfigError
from a2gnn_jax.data import sources
from a2gnn_jax.data.augment import ColorJitter, ColorJitterSource, jitter_colors
from a2gnn_jax.experiment import DataConfig, SourceConfig, load_experiment
from conftest import REPO_ROOT


def _colors(num: int, seed: int = 0) -> np.ndarray:
    """(num, 3) colours in [-1, 1] away from the clip range (0.2..0.6 in [0, 1])."""
    unit = np.random.default_rng(seed).uniform(0.2, 0.6, (num, 3))
    return (2.0 * unit - 1.0).astype(np.float32)


def _unit(colors: np.ndarray) -> np.ndarray:
    return (colors.astype(np.float64) + 1.0) / 2.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_brightness_is_one_gain_within_its_range(seed):
    colors = _colors(50)
    out = jitter_colors(colors, ColorJitter(probability=1.0, brightness=0.3),
                        np.random.default_rng(seed))
    ratio = _unit(out) / _unit(colors)
    np.testing.assert_allclose(ratio, ratio[0, 0], rtol=1e-5)
    assert np.exp(-0.3) - 1e-6 <= ratio[0, 0] <= np.exp(0.3) + 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_channel_gains_are_per_channel(seed):
    colors = _colors(50)
    out = jitter_colors(colors, ColorJitter(probability=1.0, channel_gain=0.2),
                        np.random.default_rng(seed))
    ratio = _unit(out) / _unit(colors)
    np.testing.assert_allclose(ratio, np.broadcast_to(ratio[:1], ratio.shape), rtol=1e-5)
    assert np.ptp(ratio[0]) > 1e-4        # three different gains


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gamma_is_one_exponent_within_its_range(seed):
    colors = _colors(50)
    out = jitter_colors(colors, ColorJitter(probability=1.0, gamma=0.4),
                        np.random.default_rng(seed))
    exponent = np.log(_unit(out)) / np.log(_unit(colors))
    np.testing.assert_allclose(exponent, exponent[0, 0], rtol=1e-4)
    assert np.exp(-0.4) - 1e-6 <= exponent[0, 0] <= np.exp(0.4) + 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contrast_stretches_about_the_mean(seed):
    colors = _colors(50)
    out = jitter_colors(colors, ColorJitter(probability=1.0, contrast=0.3),
                        np.random.default_rng(seed))
    before, after = _unit(colors), _unit(out)
    np.testing.assert_allclose(after.mean(0), before.mean(0), atol=1e-6)
    stretch = (after - after.mean(0)) / (before - before.mean(0))
    np.testing.assert_allclose(stretch, stretch[0, 0], rtol=1e-3)
    assert np.exp(-0.3) - 1e-6 <= stretch[0, 0] <= np.exp(0.3) + 1e-6


def test_noise_has_the_asked_spread():
    colors = _colors(20000)
    out = jitter_colors(colors, ColorJitter(probability=1.0, noise=0.02),
                        np.random.default_rng(0))
    difference = _unit(out) - _unit(colors)
    assert abs(difference.std() - 0.02) < 0.001 and abs(difference.mean()) < 0.001


def test_output_stays_in_range_and_is_deterministic():
    jitter = ColorJitter(probability=1.0, brightness=2.0, contrast=1.0, gamma=1.0,
                         channel_gain=1.0, noise=0.5)
    colors = np.random.default_rng(3).uniform(-1, 1, (200, 3)).astype(np.float32)
    first = jitter_colors(colors, jitter, np.random.default_rng(9))
    assert first.dtype == np.float32 and first.shape == colors.shape
    assert first.min() >= -1.0 and first.max() <= 1.0
    np.testing.assert_array_equal(first, jitter_colors(colors, jitter, np.random.default_rng(9)))


@pytest.mark.parametrize("probability", [0.0, 0.5, 1.0])
def test_probability_is_the_share_of_changed_photos(probability):
    jitter = ColorJitter(probability=probability, brightness=0.3)
    colors = _colors(10)
    changed = [not np.array_equal(jitter_colors(colors, jitter, np.random.default_rng(seed)),
                                  colors) for seed in range(400)]
    assert abs(np.mean(changed) - probability) < 0.08


class _FixedSource:
    """Builds a sample whose geometry depends on the generator's first draws."""

    def __len__(self):
        return 4

    def get(self, index, rng=None):
        values = rng.normal(size=(6, 3)).astype(np.float32)
        return _Sample(pts2d=values[:, :2], color2d=np.clip(values, -1, 1) * 0.5)


@dataclasses.dataclass
class _Sample:
    pts2d: np.ndarray
    color2d: np.ndarray


def test_wrapper_changes_only_the_query_colours():
    jitter = ColorJitter(probability=1.0, brightness=0.3, noise=0.01)
    plain = _FixedSource().get(2, np.random.default_rng(5))
    wrapped = ColorJitterSource(_FixedSource(), jitter).get(2, np.random.default_rng(5))
    np.testing.assert_array_equal(wrapped.pts2d, plain.pts2d)
    assert not np.allclose(wrapped.color2d, plain.color2d)
    assert len(ColorJitterSource(_FixedSource(), jitter)) == 4


@pytest.mark.parametrize("field, value", [("probability", 1.5), ("brightness", -0.1),
                                          ("noise", float("nan"))])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"color_jitter.{field}"):
        ColorJitter(**{field: value})


def test_config_turns_it_on_for_training_only():
    config = load_experiment(REPO_ROOT / "configs" / "synthetic_quick.yaml",
                             ["data.color_jitter.probability=0.5",
                              "data.color_jitter.brightness=0.2"])
    assert config.data.color_jitter.enabled
    train = sources.build_source(config.data.train, config.data, "train", seed=0)
    val = sources.build_source(config.data.val, config.data, "eval", seed=0)
    assert isinstance(train, ColorJitterSource) and not isinstance(val, ColorJitterSource)
    off = DataConfig(train=(SourceConfig(num_samples=4),))
    assert not isinstance(sources.build_source(off.train, off, "train", seed=0),
                          ColorJitterSource)
