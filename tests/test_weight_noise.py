"""experiments/weight_noise.py: the noise it adds is the asked fraction of each leaf's rms,
reproducible per seed, and its arguments are checked."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location("weight_noise",
                                               REPO_ROOT / "experiments" / "weight_noise.py")
weight_noise = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(weight_noise)


@pytest.mark.parametrize("noise", [0.02, 0.3])
def test_noise_is_the_fraction_of_each_leafs_rms(noise):
    rng = np.random.default_rng(7)
    params = {"big": {"kernel": (3.0 * rng.standard_normal((200, 100))).astype(np.float32)},
              "small": {"bias": np.full((50_000,), 0.01, np.float32)}}
    noisy = weight_noise.noisy_params(params, noise, seed=0)
    for path, before, after in [("big", params["big"]["kernel"], noisy["big"]["kernel"]),
                                ("small", params["small"]["bias"], noisy["small"]["bias"])]:
        assert after.dtype == before.dtype and after.shape == before.shape
        leaf_rms = np.sqrt(np.mean(before.astype(np.float64) ** 2))
        moved = np.sqrt(np.mean((after.astype(np.float64) - before) ** 2))
        assert moved / leaf_rms == pytest.approx(noise, rel=0.03), path
    again = weight_noise.noisy_params(params, noise, seed=0)
    other = weight_noise.noisy_params(params, noise, seed=1)
    np.testing.assert_array_equal(again["big"]["kernel"], noisy["big"]["kernel"])
    assert not np.array_equal(other["big"]["kernel"], noisy["big"]["kernel"])


@pytest.mark.parametrize("bad", [["--noise", "0"], ["--noise", "-0.1"], ["--seeds", "-1"],
                                 ["--retrieval-ranks", "0"], ["--noise", "nan"]])
def test_bad_arguments_are_refused(bad):
    with pytest.raises(SystemExit):
        weight_noise.parse_args(["--checkpoint", "weights/a2gnn", "--data", "d"] + bad)
