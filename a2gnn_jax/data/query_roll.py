"""Geometric augmentation of training samples: the query camera rolls about its axis.

A camera rolled about its optical axis is still a pinhole camera at the same place; it
sees every point at the bearing vector rotated by the roll angle, and its pose is the
old one followed by the roll. The ground-truth matches do not change, so a rolled
sample is a valid new training sample. The network is not invariant to it (its
geometric embeddings see the keypoints' layout in the image), and the real training
scenes are hand-held walks with the camera upright (median in-plane rotation between a
query and its database image 1-9 deg), so `QueryRollSource` draws, per training sample,
an angle uniform in [-max_deg, max_deg] and rolls the query side: bearing vectors,
pixels (through the same K) and the ground-truth pose together.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from a2gnn_jax.network import geometry
from a2gnn_jax.data.records import Sample


def roll_sample(sample: Sample, angle_deg: float) -> Sample:
    """The sample as the query camera rolled by `angle_deg` sees it (same matches)."""
    roll = geometry.roll_rotation(angle_deg)
    pts2d = geometry.roll_bearing_vectors(sample.pts2d.astype(np.float64), angle_deg)
    homogeneous = np.concatenate([pts2d, np.ones((len(pts2d), 1))], axis=1)
    pixels = homogeneous @ np.asarray(sample.K, np.float64).T
    return dataclasses.replace(
        sample, pts2d=pts2d.astype(np.float32), pts2d_pix=pixels[:, :2].astype(np.float32),
        R=(roll @ sample.R).astype(np.float32), t=(roll @ sample.t).astype(np.float32))


class QueryRollSource:
    """A source whose samples come with the query camera rolled by a random angle.

    Deterministic per (rng, index) like the source it wraps: the angle is drawn from the
    same generator after the sample is built.
    """

    def __init__(self, source, max_deg: float):
        if not max_deg > 0:
            raise ValueError(f"QueryRollSource: max_deg={max_deg} must be > 0")
        self.source = source
        self.max_deg = float(max_deg)

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index: int, rng: Optional[np.random.Generator] = None) -> Sample:
        rng = np.random.default_rng(index) if rng is None else rng
        sample = self.source.get(index, rng)
        return roll_sample(sample, rng.uniform(-self.max_deg, self.max_deg))
