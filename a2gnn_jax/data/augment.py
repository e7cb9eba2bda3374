"""Photometric augmentation of training samples: the query photo's colours change.

A2-GNN matches on colour as well as geometry. A 3D point's colour is the mean over the
images that saw it, while a query photo taken with another camera, exposure or light
sees it brighter, darker or tinted. Scenes shot with one camera at one time barely
show this (the median colour difference of a ground-truth pair is 0.02-0.03 in [0, 1]
units on the single-camera scenes of ../shared/data), internet photos do (0.11 on
british_museum, mostly a per-photo brightness and white balance: 0.04 is left after a
per-channel affine fit). A model trained on the former learns to trust colour too much;
`ColorJitter` draws, per training sample, the per-photo change that internet photos
show and applies it to the query side:

    c' = clip(brightness * gain_c * (mean + contrast * (c ** gamma - mean)) + noise, 0, 1)

with c the keypoint colour in [0, 1], `mean` the photo's mean of c ** gamma per channel,
log-uniform brightness / contrast / gamma, log-normal per-channel gains and Gaussian
per-keypoint noise.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from a2gnn_jax.config import ConfigError
from a2gnn_jax.data.records import Sample


@dataclasses.dataclass(frozen=True)
class ColorJitter:
    """Ranges of the per-sample colour change (all 0: off, the default).

    probability: share of training samples whose query colours change.
    brightness: the global gain is exp(u), u uniform in [-brightness, brightness].
    contrast: the stretch about the photo's mean colour is exp(u), u in [-contrast, contrast].
    gamma: the exponent is exp(u), u in [-gamma, gamma].
    channel_gain: standard deviation of each channel's log gain (white balance).
    noise: standard deviation of the per-keypoint noise, in [0, 1] colour units.
    """

    probability: float = 0.0
    brightness: float = 0.0
    contrast: float = 0.0
    gamma: float = 0.0
    channel_gain: float = 0.0
    noise: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.probability <= 1.0:
            raise ConfigError(f"data.color_jitter.probability={self.probability!r}: expected "
                              "0..1")
        for name in ("brightness", "contrast", "gamma", "channel_gain", "noise"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"data.color_jitter.{name}={value!r}: expected a finite "
                                  "value >= 0")

    @property
    def enabled(self) -> bool:
        return self.probability > 0 and any(
            getattr(self, name) > 0
            for name in ("brightness", "contrast", "gamma", "channel_gain", "noise"))


def jitter_colors(colors: np.ndarray, jitter: ColorJitter, rng: np.random.Generator
                  ) -> np.ndarray:
    """One photo's colours under one draw of `jitter`.

    Args:
      colors: (M, 3) float32 keypoint colours in [-1, 1] (`Sample.color2d`).
      rng: the draws; always the same number of them, applied or not, so a sample's
        other random choices do not depend on the jitter.
    Returns:
      (M, 3) float32 in [-1, 1]; `colors` itself when this draw leaves the photo as is.
    """
    colors = np.asarray(colors, np.float32)
    applied = rng.random() < jitter.probability
    log_brightness, log_contrast, log_gamma = rng.uniform(-1.0, 1.0, 3) * np.array(
        [jitter.brightness, jitter.contrast, jitter.gamma])
    log_gains = rng.normal(0.0, 1.0, 3) * jitter.channel_gain
    noise = rng.normal(0.0, 1.0, colors.shape) * jitter.noise
    if not applied or len(colors) == 0:
        return colors
    unit = np.clip((colors.astype(np.float64) + 1.0) / 2.0, 0.0, 1.0) ** np.exp(log_gamma)
    mean = unit.mean(axis=0)
    unit = mean + np.exp(log_contrast) * (unit - mean)
    unit = unit * np.exp(log_brightness + log_gains) + noise
    return (2.0 * np.clip(unit, 0.0, 1.0) - 1.0).astype(np.float32)


class ColorJitterSource:
    """A training source whose samples' query colours go through `jitter_colors`.

    Deterministic per (rng, index) like the source it wraps: the jitter draws from the
    same generator after the sample is built, so the sample's points are those the
    unjittered source gives.
    """

    def __init__(self, source, jitter: ColorJitter):
        self.source = source
        self.jitter = jitter

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        rng = np.random.default_rng(index) if rng is None else rng
        sample = self.source.get(index, rng)
        return dataclasses.replace(sample, color2d=jitter_colors(sample.color2d, self.jitter, rng))
